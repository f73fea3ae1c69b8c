"""Scene-by-scene comparison of two models on the same scenes (e.g. full FIMP vs no future
interaction): how much the predictions change, focal minFDE and overlap of each, paired statistics.

* **Change** of a scene: the symmetric Chamfer distance between the two models' predicted
  endpoint *sets* (mean over the K endpoints of each model of the distance to the nearest
  endpoint of the other, averaged both ways), mean over the predicted agents; independent of
  mode order and probabilities.
* **Overlap** of a scene: its most probable joint world (:func:`fimp.metrics.world_ranking`, the
  world ``overlap_rate`` uses) puts two predicted agents closer than 1 m at the same step.
* **Travel**: how far each model's most probable mode moves the agents with a full ground truth,
  and the spread of the K endpoints around their mean (a model can avoid overlaps just by
  predicting slower motion).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fimp.data.features import Batch

__all__ = ["new_travel", "compare_batch", "paired_stats", "summarise_comparison"]

_TRAVEL_KEYS = ("fimp", "before", "gt", "fimp_spread", "before_spread")


def new_travel() -> dict[str, float]:
    """Empty travel sums for :func:`compare_batch`."""
    return {**{k: 0.0 for k in _TRAVEL_KEYS}, "agents": 0}


def compare_batch(batch: Batch, out: Any, before: Any, travel: dict[str, float]) -> list[dict[str, Any]]:
    """Per-scene comparison rows of one batch (keys ``scene_id, change_m, fimp_minFDE_6,
    before_minFDE_6, fimp_overlap, before_overlap, agents``); adds to ``travel`` in place.

    Args:
        out, before: the two models' outputs (``loc`` [B, N, K, T, 2] in the agent frame,
            ``prob`` [B, N, K]); "fimp" names ``out``, "before" names ``before``.
    """
    from fimp.metrics import agent_metrics, world_overlaps, world_ranking

    wf, wb = batch.agent_to_world(out.loc.double()), batch.agent_to_world(before.loc.double())
    pm_t = batch.predict_mask & batch.agent_mask
    pm = pm_t.numpy()
    full = batch.fut_mask[:, :, -1] & pm_t
    rows_b, rows_n = full.nonzero(as_tuple=True)
    for key, o in (("fimp", out), ("before", before)):
        top = o.prob.argmax(-1)[rows_b, rows_n]
        travel[key] += float(o.loc[rows_b, rows_n, top, -1].norm(dim=-1).sum())
        ends = o.loc[rows_b, rows_n, :, -1]
        travel[key + "_spread"] += float((ends - ends.mean(1, keepdim=True)).norm(dim=-1).mean(1).sum())
    travel["gt"] += float(batch.fut[rows_b, rows_n, -1].norm(dim=-1).sum())
    travel["agents"] += int(full.sum())
    d = torch.cdist(wf[:, :, :, -1], wb[:, :, :, -1])  # [B, N, K, K]
    chamfer = 0.5 * (d.min(-1).values.mean(-1) + d.min(-2).values.mean(-1))
    change = (chamfer.numpy() * pm).sum(1) / np.maximum(pm.sum(1), 1)
    gt = batch.agent_to_world(batch.fut.double()).numpy()
    gm = batch.fut_mask.numpy()
    fi = batch.focal_index.numpy()
    rows = np.arange(batch.num_scenes)
    scored = (batch.scored_mask & pm_t).numpy()
    res = {}
    for key, w, o in (("fimp", wf, out), ("before", wb, before)):
        w, prob = w.numpy(), o.prob.double().numpy()
        am = agent_metrics(w[rows, fi], prob[rows, fi], gt[rows, fi], gm[rows, fi], k=6)
        world = world_ranking(prob, scored, pm, gm)[:, 0]
        res[key] = (am.min_fde, world_overlaps(w[rows, :, world][:, :, None], pm)[:, 0])
    return [{
        "scene_id": batch.scene_id[i], "change_m": float(change[i]),
        "fimp_minFDE_6": float(res["fimp"][0][i]), "before_minFDE_6": float(res["before"][0][i]),
        "fimp_overlap": bool(res["fimp"][1][i]), "before_overlap": bool(res["before"][1][i]),
        "agents": int(pm[i].sum()),
    } for i in range(batch.num_scenes)]


def paired_stats(per_scene: list[dict[str, Any]], k: int) -> dict[str, Any]:
    """Scene-paired comparison on the same scenes: the mean focal minFDE difference (before -
    FIMP, > 0 = FIMP better) with its standard error, the share of scenes where FIMP is better,
    both overlap rates; for all scenes and split by the number of predicted agents (with <= k + 1
    agents the top-k selects every other agent)."""

    def block(rows: list[dict[str, Any]]) -> dict[str, Any]:
        f = np.asarray([r["fimp_minFDE_6"] for r in rows], float)
        b = np.asarray([r["before_minFDE_6"] for r in rows], float)
        ok = np.isfinite(f) & np.isfinite(b)
        f, b = f[ok], b[ok]
        d = b - f
        n = len(d)
        return {
            "scenes": n,
            "fimp_minFDE_6": float(f.mean()) if n else None,
            "before_minFDE_6": float(b.mean()) if n else None,
            "diff_mean": float(d.mean()) if n else None,
            "diff_se": float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
            "share_fimp_better": float((d > 0).mean()) if n else None,
            "fimp_overlap_rate": float(np.mean([r["fimp_overlap"] for r in rows])) if rows else None,
            "before_overlap_rate": float(np.mean([r["before_overlap"] for r in rows])) if rows else None,
        }

    bins = {f"<= {k + 1} agents": [r for r in per_scene if r["agents"] <= k + 1],
            f"{k + 2}-{2 * k + 1} agents": [r for r in per_scene if k + 1 < r["agents"] <= 2 * k + 1],
            f"> {2 * k + 1} agents": [r for r in per_scene if r["agents"] > 2 * k + 1]}
    return {"all": block(per_scene), "by_agents": {name: block(rows) for name, rows in bins.items()}}


def summarise_comparison(per_scene: list[dict[str, Any]], travel: dict[str, float], k: int,
                         figures: int = 3, min_agents: int = 4) -> dict[str, Any]:
    """The comparison part of an analysis: the ``figures`` most changed scenes with at least
    ``min_agents`` predicted agents (pictures of interaction need partners), the change
    distribution, overlap flips (before overlapped and FIMP not = removed, and the reverse),
    :func:`paired_stats` and the mean travel; {} without scenes."""
    if not per_scene:
        return {}
    ranked = sorted(per_scene, key=lambda r: -r["change_m"])
    ch = np.asarray([r["change_m"] for r in ranked])
    both = [(r["fimp_overlap"], r["before_overlap"]) for r in ranked]
    na = max(1, travel["agents"])
    return {
        "most_changed": [r for r in ranked if r["agents"] >= min_agents][:figures],
        "change_m": {"mean": float(ch.mean()), "p50": float(np.median(ch)), "max": float(ch.max())},
        "overlap_flips": {"removed": sum(1 for f, b in both if b and not f), "added": sum(1 for f, b in both if f and not b)},
        "paired": paired_stats(ranked, k),
        "travel_3s_m": {"agents": travel["agents"], "gt": travel["gt"] / na,
                        "fimp_top_mode": travel["fimp"] / na, "before_top_mode": travel["before"] / na,
                        "fimp_mode_spread": travel["fimp_spread"] / na, "before_mode_spread": travel["before_spread"] / na},
    }
