"""Evaluation: FIMP and the constant-velocity baseline on the same scenes, same metrics.

JSON layout (``fimp eval --json``, also ``outputs/demo/metrics.json``)::

    {"models": {"fimp": {"minADE_6": ..., "minFDE_6": ..., ...},
                "constant_velocity": {...}},
     "num_scenes": n, "data": "...", "checkpoint": "..."}

Each model's entry holds every key fimp.metrics.MetricAccumulator.compute() returns
(minADE_k, minFDE_k, MR_k, brierFDE_k, all_minADE_k, all_minFDE_k, world_minFDE_k, overlap_rate,
...) and every key of fimp.metrics.ProtocolMetricAccumulator (sepminADE_k / all_sepminADE_k,
the ETH/UCY best-of-K ADE with the ADE and FDE minima taken separately; collision_rate and
gt_collision_rate at 0.2 m; offroad_rate and gt_offroad_rate at 2.5 m, null without lanes;
turning_minADE_k / turning_minFDE_k and num_turning), for every k in ``ks`` = 1, 6 and the
model's number of modes M (so an M = 20 model reports minADE_20, minFDE_20, all_minADE_20,
all_minFDE_20, all_sepminADE_20). The baseline predicts one trajectory (K = 1), so its K = 6 / 20
numbers equal its K = 1 numbers; ``constant_velocity_sampled`` (M samples of constant velocity
with a perturbed heading, fimp.baselines.sampled_constant_velocity) is the fair best-of-M
reference, added by default for models with M > 6. ``thresholds`` records the collision, offroad,
turn and miss thresholds used.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["evaluate", "markdown_table", "write_results", "TABLE_ROWS", "table_rows"]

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


def table_rows(ks: tuple[int, ...]) -> tuple[tuple[str, str], ...]:
    """(key, label) rows of the markdown table for the K values ``ks`` (TABLE_ROWS for ks = (1, 6))."""
    rows = list(TABLE_ROWS)
    for k in ks:
        if k in (1, 6):
            continue
        rows += [(f"minADE_{k}", f"focal minADE (K={k}) [m]"), (f"minFDE_{k}", f"focal minFDE (K={k}) [m]"),
                 (f"all_minADE_{k}", f"all scored agents minADE (K={k}) [m]"),
                 (f"all_minFDE_{k}", f"all scored agents minFDE (K={k}) [m]")]
    for k in ks:
        if k != 1:
            rows.append((f"all_sepminADE_{k}", f"all scored agents best-of-{k} ADE, separate minima (ETH/UCY) [m]"))
    rows += [("collision_rate", "collision rate of scored agents, top world"), ("gt_collision_rate", "ground-truth collision rate"),
             ("offroad_rate", "offroad rate, most probable endpoint"), ("gt_offroad_rate", "ground-truth offroad rate")]
    k6 = 6 if 6 in ks else max(ks)
    rows += [(f"turning_minFDE_{k6}", f"turning focal agents minFDE (K={k6}) [m]"), ("num_turning", "turning focal agents")]
    return tuple(rows)


def evaluate(predictor: Any, data: str | Path, limit: int | None = None, batch_size: int = 32,
             num_workers: int = 0, progress: bool = True, checkpoint: str | None = None,
             sampled_cv: bool | None = None, spread: bool = False) -> dict:
    """Run FIMP and the constant-velocity baseline(s) over a cache; returns the JSON object above.

    Args:
        limit: evaluate only this many scenes: the first ones, or with ``spread`` evenly spaced
            over the cache (a SUMO cache's first scenes are one network's consecutive windows).
        sampled_cv: also evaluate ``constant_velocity_sampled`` with M samples (None: when the model
            has more than 6 modes, the pedestrian best-of-20 setting).
    """
    from fimp.baselines import constant_velocity, sampled_constant_velocity
    from fimp.metrics import (
        COLLISION_THRESHOLD,
        OFFROAD_THRESHOLD,
        TURN_THRESHOLD_DEG,
        MetricAccumulator,
        ProtocolMetricAccumulator,
        metric_ks,
    )

    num_modes = int(getattr(predictor, "meta", {}).get("model_config", {}).get("num_modes", 6))
    ks = metric_ks(num_modes)
    if sampled_cv is None:
        sampled_cv = num_modes > 6
    names = ["fimp", "constant_velocity"] + (["constant_velocity_sampled"] if sampled_cv else [])
    accs = {nm: (MetricAccumulator(ks=ks), ProtocolMetricAccumulator(ks=ks)) for nm in names}
    n = 0
    for batch, out, _ in predictor.iter_cache(data, batch_size=batch_size, limit=limit, num_workers=num_workers,
                                              progress=progress, desc="eval", spread=spread):
        if not bool(batch.fut_mask.any()):
            raise ValueError(f"{data} has no ground-truth future (a test split?): it cannot be evaluated")
        outputs = {"fimp": (out.loc, out.prob), "constant_velocity": constant_velocity(batch)}
        if sampled_cv:
            outputs["constant_velocity_sampled"] = sampled_constant_velocity(batch, num_samples=num_modes, seed=n)
        for nm, (loc, prob) in outputs.items():
            accs[nm][0].update_batch(batch, loc, prob)
            accs[nm][1].update_batch(batch, loc, prob)
        n += batch.num_scenes
    if n == 0:
        raise ValueError(f"{data} holds no scenes")
    models = {name: {k: _plain(v) for k, v in {**a.compute(), **p.compute()}.items()} for name, (a, p) in accs.items()}
    result: dict[str, Any] = {
        "models": models, "num_scenes": n, "data": str(data), "ks": list(ks), "num_modes": num_modes,
        "thresholds": {"collision_m": COLLISION_THRESHOLD, "offroad_m": OFFROAD_THRESHOLD,
                       "turn_deg": TURN_THRESHOLD_DEG, "miss_m": 2.0},
    }
    if checkpoint:
        result["checkpoint"] = str(checkpoint)
    if limit is not None:
        result["subset"] = "spread" if spread else "first"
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
    labels = dict(table_rows(tuple(result.get("ks", (1, 6)))))
    for key in labels:  # the JSON holds every other key of the accumulator
        if not any(m.get(key) is not None for m in models.values()):  # absent, or not defined (no lanes)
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
