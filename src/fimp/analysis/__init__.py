"""Model analysis beyond the metrics: what the future interaction selects and what it changes.

* :mod:`fimp.analysis.topk`: top-k hit rates of the future-partner selection (affinity top-k vs
  nearest-k vs random) against the agents that are nearest in the ground truth.
* :mod:`fimp.analysis.compare`: a scene-by-scene comparison of two models (prediction change,
  focal minFDE, overlap of the most probable world, paired statistics).
* :mod:`fimp.analysis.mapuse`: how a model uses the map (lane sets, lane attention by forward hooks,
  lane-embedding sensitivity, inference ablations); used by ``benchmarks/map_use.py``.
* :mod:`fimp.analysis.offroad`: where and why the most probable endpoint leaves the map (per-agent
  records of the ``offroad_rate`` metric and their breakdown by category); used by
  ``benchmarks/offroad.py``.
* :func:`analyse_models` / :func:`hit_rates_of_models`: both over an iterable of batches.
* :func:`scene_size_stats`: agents per scene and the share of scenes where top-k has a choice.

Used by the ablation benchmark (``benchmarks/ablations.py``); every function takes models or
outputs, not files, so it works on any checkpoint :class:`fimp.predict.Predictor` loads.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import torch

from fimp.analysis.compare import compare_batch, new_travel, paired_stats, summarise_comparison
from fimp.analysis.topk import add_stats, hit_rate_means, hit_rates, selection_mask, topk_hit_stats
from fimp.data.features import Batch

__all__ = [
    "AnalysisError",
    "analyse_models",
    "scene_size_stats",
    "batch_scene_sizes",
    "hit_rates_of_models",
    "topk_hit_stats",
    "add_stats",
    "hit_rates",
    "hit_rate_means",
    "selection_mask",
    "compare_batch",
    "paired_stats",
    "summarise_comparison",
]


class AnalysisError(ValueError):
    """The model cannot be analysed (e.g. it has no future top-k selection)."""


def scene_size_stats(agents_per_scene: Iterable[int], k: int) -> dict[str, float]:
    """How many agents the scenes hold, and in how many the top-k selection has a choice.

    Args:
        agents_per_scene: agents entering the model per scene (``batch.agent_mask.sum(1)``).
        k: the top-k of the future matching; with at most k + 1 agents every other agent is
            selected, so learned affinity, nearest-k and radius matching cannot differ there.
    Returns:
        ``mean``, ``p50`` (median) and ``share_scenes_with_more_than_k_plus_1``.
    Raises:
        AnalysisError: no scenes.
    """
    aps = np.asarray(list(agents_per_scene), float)
    if aps.size == 0:
        raise AnalysisError("no scenes to count agents in")
    return {"mean": float(aps.mean()), "p50": float(np.median(aps)),
            "share_scenes_with_more_than_k_plus_1": float((aps > k + 1).mean())}


def batch_scene_sizes(batches: Iterable[Batch], k: int) -> dict[str, float]:
    """:func:`scene_size_stats` of every scene of ``batches``."""
    counts: list[int] = []
    for batch in batches:
        counts += batch.agent_mask.sum(1).tolist()
    return scene_size_stats(counts, k)


def analyse_models(model: torch.nn.Module, before: torch.nn.Module | None, batches: Iterable[Batch], k: int,
                   figures: int = 3) -> dict[str, Any]:
    """Top-k hit rates of ``model`` and, when ``before`` is given, the scene comparison of the
    two (:func:`summarise_comparison`); both models in eval mode, no gradients.

    Returns:
        ``hit_rate`` (:func:`hit_rates`), ``agents_per_scene`` (mean, median, share of scenes
        with more than k + 1 agents, where top-k has to choose) and the comparison keys.
    Raises:
        AnalysisError: ``model`` makes no future top-k selection.
    """
    total: dict[str, Any] = {}
    per_scene: list[dict[str, Any]] = []
    agents: list[int] = []
    travel = new_travel()
    with torch.no_grad():
        for batch in batches:
            out = model(batch)
            if out.topk_index is None:
                raise AnalysisError("the model has no top-k future selection (topk_index is None)")
            total = add_stats(total, topk_hit_stats(batch, out, k))
            agents += batch.agent_mask.sum(1).tolist()
            if before is not None:
                per_scene += compare_batch(batch, out, before(batch), travel)
    res: dict[str, Any] = {"hit_rate": hit_rates(total, k), "agents_per_scene": scene_size_stats(agents, k)}
    res.update(summarise_comparison(per_scene, travel, k, figures))
    return res


def hit_rates_of_models(models: dict[str, torch.nn.Module], batches: Iterable[Batch], k: int) -> dict[str, Any]:
    """:func:`hit_rate_means` of each model over the same batches (``batches`` is iterated once
    per model, so pass a re-iterable such as a DataLoader)."""
    out: dict[str, Any] = {}
    for name, model in models.items():
        total: dict[str, Any] = {}
        with torch.no_grad():
            for batch in batches:
                total = add_stats(total, topk_hit_stats(batch, model(batch), k))
        out[name] = hit_rate_means(total)
    return out
