"""Evaluation: FIMP and the constant-velocity baseline on the same scenes, same metrics.

JSON layout (``fimp eval --json``, also ``outputs/demo/metrics.json``)::

    {"models": {"fimp": {"minADE_6": ..., "minFDE_6": ..., ...},
                "constant_velocity": {...}},
     "num_scenes": n, "data": "...", "checkpoint": "..."}

Each model's entry holds every key fimp.metrics.MetricAccumulator.compute() returns
(minADE_6, minFDE_6, MR_6, brierFDE_6, minADE_1, minFDE_1, MR_1, all_minADE_6, all_minFDE_6,
world_minFDE_6, overlap_rate, ...). The baseline predicts one trajectory (K = 1), so its K = 6
numbers equal its K = 1 numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["evaluate", "markdown_table", "write_results", "TABLE_ROWS"]

#: (key, label) rows of the markdown table, in order
TABLE_ROWS = (
    ("minADE_6", "focal minADE (K=6) [m]"),
    ("minFDE_6", "focal minFDE (K=6) [m]"),
    ("MR_6", "focal miss rate (K=6)"),
    ("brierFDE_6", "focal brier-minFDE (K=6)"),
    ("minADE_1", "focal minADE (K=1) [m]"),
    ("minFDE_1", "focal minFDE (K=1) [m]"),
    ("MR_1", "focal miss rate (K=1)"),
    ("all_minADE_6", "all scored agents minADE (K=6) [m]"),
    ("all_minFDE_6", "all scored agents minFDE (K=6) [m]"),
    ("world_minADE_6", "world minADE (K=6) [m]"),
    ("world_minFDE_6", "world minFDE (K=6) [m]"),
    ("world_MR_6", "world miss rate (K=6)"),
    ("overlap_rate", "overlap rate"),
)


def _plain(v: Any) -> Any:
    try:
        import torch

        if isinstance(v, torch.Tensor):
            v = v.item() if v.numel() == 1 else v.tolist()
    except ImportError:  # pragma: no cover
        pass
    if hasattr(v, "item") and not isinstance(v, (list, dict)):
        try:
            v = v.item()
        except (ValueError, AttributeError):
            pass
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def evaluate(predictor: Any, data: str | Path, limit: int | None = None, batch_size: int = 32,
             num_workers: int = 0, progress: bool = True, checkpoint: str | None = None) -> dict:
    """Run FIMP and the constant-velocity baseline over a cache; returns the JSON object above."""
    from fimp.baselines import constant_velocity
    from fimp.metrics import MetricAccumulator

    accs = {"fimp": MetricAccumulator(), "constant_velocity": MetricAccumulator()}
    n = 0
    for batch, out, _ in predictor.iter_cache(data, batch_size=batch_size, limit=limit, num_workers=num_workers,
                                              progress=progress, desc="eval"):
        if not bool(batch.fut_mask.any()):
            raise ValueError(f"{data} has no ground-truth future (a test split?): it cannot be evaluated")
        accs["fimp"].update_batch(batch, out.loc, out.prob)
        cv, cv_prob = constant_velocity(batch)
        accs["constant_velocity"].update_batch(batch, cv, cv_prob)
        n += batch.num_scenes
    if n == 0:
        raise ValueError(f"{data} holds no scenes")
    models = {name: {k: _plain(v) for k, v in acc.compute().items()} for name, acc in accs.items()}
    result: dict[str, Any] = {"models": models, "num_scenes": n, "data": str(data)}
    if checkpoint:
        result["checkpoint"] = str(checkpoint)
    return result


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def markdown_table(result: dict) -> str:
    """The metric table as markdown: one column per model, plus the relative change of FIMP."""
    models = result["models"]
    names = list(models)
    header = "| metric | " + " | ".join(names) + (" | FIMP vs CV |" if {"fimp", "constant_velocity"} <= set(names) else "")
    sep = "|---|" + "---|" * len(names) + ("---|" if header.endswith("CV |") else "")
    lines = [f"Evaluated on {result['num_scenes']} scenes of `{result.get('data', '?')}`.", "", header, sep]
    labels = dict(TABLE_ROWS)
    for key in labels:  # the JSON holds every other key of the accumulator
        if not any(key in m for m in models.values()):
            continue
        row = f"| {labels.get(key, key)} | " + " | ".join(_fmt(models[nm].get(key)) for nm in names) + " |"
        if header.endswith("CV |"):
            f, c = models["fimp"].get(key), models["constant_velocity"].get(key)
            rel = f"{100.0 * (f - c) / c:+.1f}%" if isinstance(f, (int, float)) and isinstance(c, (int, float)) and c else "n/a"
            row += f" {rel} |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def write_results(result: dict, json_path: str | Path | None = None, markdown_path: str | Path | None = None) -> None:
    """Write the result object as JSON and/or markdown (parent folders are created)."""
    if json_path:
        p = Path(json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(result, indent=2) + "\n")
    if markdown_path:
        p = Path(markdown_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(markdown_table(result))
