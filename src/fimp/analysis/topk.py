"""Top-k hit rates: are the future partners a model selects the agents that are near in the future?

For every predicted agent i, zone z and the zone's last step t_z (:func:`fimp.model.config.
zone_end_steps`), with C = the other agents whose ground truth is valid at t_z and G = the k
agents of C nearest to i in the ground truth at t_z, the hit rate of a selection S is
|S & C & G| / |S & C|. Agents with |C| <= k are left out (any selection would hit everything).
Selections compared: the affinity top-k of i's most probable mode (and the mean over all modes),
the k nearest by current distance (the ``nearest`` matching of Table II) and k random candidates
(expected value |G| / |C|). ``recall3`` asks instead whether the selection contains the 3 agents
nearest in the ground truth.

:func:`topk_hit_stats` returns per-zone *sums* for one batch, so batches are added with
:func:`add_stats` and turned into rates at the end with :func:`hit_rates` / :func:`hit_rate_means`.
"""

from __future__ import annotations

from typing import Any

import torch

from fimp.data.features import Batch

__all__ = ["selection_mask", "topk_hit_stats", "add_stats", "hit_rates", "hit_rate_means", "STAT_KEYS"]

#: keys of :func:`topk_hit_stats` (per-zone float64 sums; ``agents`` / ``focal_agents`` are the counts)
STAT_KEYS = (
    "affinity_best", "affinity_all_modes", "nearest_now", "random", "affinity_vs_nearest_overlap", "agents",
    "affinity_best_recall3", "nearest_now_recall3", "random_recall3",
    "focal_affinity_best", "focal_nearest_now", "focal_agents",
)


def selection_mask(index: torch.Tensor, n: int) -> torch.Tensor:
    """Selected indices [..., k] (-1 = none) -> bool membership mask [..., n]."""
    ok = index >= 0
    m = torch.zeros(*index.shape[:-1], n + 1, dtype=torch.bool, device=index.device)
    m.scatter_(-1, torch.where(ok, index, torch.full_like(index, n)), True)
    return m[..., :n]


def topk_hit_stats(batch: Batch, out: Any, k: int) -> dict[str, torch.Tensor]:
    """Per-zone sums of the hit rates of one batch (definitions in the module docstring).

    Args:
        batch: the scenes.
        out: a model output with ``topk_index`` long [B, M, Z, N, kk] (the affinity selection,
            -1 = none) and ``prob`` [B, N, M].
        k: the size of the ground-truth neighbour set G (the model's top-k).
    Returns:
        :data:`STAT_KEYS` -> float64 [Z] sums; ``agents`` counts the judged (agent, zone) pairs.
    """
    from fimp.model.config import zone_end_steps
    from fimp.model.matching import candidate_mask, select_topk

    topk = out.topk_index
    b, m, z, n, _ = topk.shape
    gt = batch.agent_to_world(batch.fut)  # [B, N, T, 2] float64
    allowed = candidate_mask(batch.agent_mask)
    cur = torch.cdist(batch.pos.double(), batch.pos.double())
    near_now, _ = select_topk(-cur, allowed, k)  # [B, N, N]
    best = out.prob.argmax(-1)  # [B, N]
    sums = {key: torch.zeros(z, dtype=torch.float64) for key in STAT_KEYS}
    focal = torch.zeros_like(batch.agent_mask)
    focal[torch.arange(b), batch.focal_index] = True
    for zi, tz in enumerate(zone_end_steps(batch.fut.shape[2], z)):
        valid = batch.fut_mask[:, :, tz] & batch.agent_mask
        c = allowed & valid[:, None, :]
        d = torch.cdist(gt[:, :, tz], gt[:, :, tz])
        g, _ = select_topk(-d, c, k)  # [B, N, N]
        csize = c.sum(-1)
        rows = batch.predict_mask & valid & (csize > k)
        if not rows.any():
            continue

        def hit(sel: torch.Tensor, c: torch.Tensor = c, g: torch.Tensor = g) -> torch.Tensor:
            judged = (sel & c).sum(-1).double()
            return torch.where(judged > 0, (sel & c & g).sum(-1).double() / judged.clamp_min(1), torch.nan)

        aff_modes = selection_mask(topk[:, :, zi], n)  # [B, M, N, N]
        aff_best = torch.gather(aff_modes, 1, best[:, None, :, None].expand(b, 1, n, n)).squeeze(1)
        h_best, h_near = hit(aff_best), hit(near_now)
        h_all = torch.stack([hit(aff_modes[:, mi]) for mi in range(m)], 1).nanmean(1)
        rnd = g.sum(-1).double() / csize.clamp_min(1).double()
        ov = (aff_best & near_now).sum(-1).double() / near_now.sum(-1).clamp_min(1).double()
        ok = rows & torch.isfinite(h_best) & torch.isfinite(h_near)
        sums["affinity_best"][zi] += h_best[ok].sum()
        sums["affinity_all_modes"][zi] += h_all[ok].nan_to_num().sum()
        sums["nearest_now"][zi] += h_near[ok].sum()
        sums["random"][zi] += rnd[ok].sum()
        sums["affinity_vs_nearest_overlap"][zi] += ov[ok].sum()
        sums["agents"][zi] += ok.sum()
        fo = ok & focal
        sums["focal_affinity_best"][zi] += h_best[fo].sum()
        sums["focal_nearest_now"][zi] += h_near[fo].sum()
        sums["focal_agents"][zi] += fo.sum()
        # recall of the 3 agents nearest in the ground truth: does the selection contain them?
        g3, _ = select_topk(-d, c, 3)
        n3 = g3.sum(-1).double().clamp_min(1)
        sums["affinity_best_recall3"][zi] += ((aff_best & g3).sum(-1).double() / n3)[ok].sum()
        sums["nearest_now_recall3"][zi] += ((near_now & g3).sum(-1).double() / n3)[ok].sum()
        sums["random_recall3"][zi] += (float(k) / csize.clamp_min(1).double())[ok].sum()
    return sums


def add_stats(total: dict[str, torch.Tensor], stats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``total + stats`` key by key (``total`` may be empty)."""
    return {key: total.get(key, 0) + v for key, v in stats.items()}


def _rate(total: dict[str, torch.Tensor], key: str, cnt: str) -> dict[str, Any]:
    per_zone = (total[key] / total[cnt].clamp_min(1)).tolist()
    return {"mean": float(total[key].sum() / total[cnt].sum().clamp_min(1)), "per_zone": [round(x, 4) for x in per_zone]}


def hit_rates(total: dict[str, torch.Tensor], k: int) -> dict[str, Any]:
    """The hit-rate table (mean over judged (agent, zone) pairs and per zone) of summed stats;
    a ``note`` instead when no agent could be judged."""
    ag = total.get("agents")
    if ag is None or float(ag.sum()) == 0:
        return {"note": f"no agent has more than k = {k} other agents with ground truth: the hit rate is undefined"}
    return {
        "k": k,
        "agents_judged": int(ag.sum()),
        "affinity_topk_best_mode": _rate(total, "affinity_best", "agents"),
        "affinity_topk_all_modes": _rate(total, "affinity_all_modes", "agents"),
        "nearest_k_current_distance": _rate(total, "nearest_now", "agents"),
        "random_k": _rate(total, "random", "agents"),
        "affinity_overlap_with_nearest_k": _rate(total, "affinity_vs_nearest_overlap", "agents"),
        "recall3_affinity_topk_best_mode": _rate(total, "affinity_best_recall3", "agents"),
        "recall3_nearest_k_current_distance": _rate(total, "nearest_now_recall3", "agents"),
        "recall3_random_k": _rate(total, "random_recall3", "agents"),
        "focal_agents_judged": int(total["focal_agents"].sum()),
        "focal_affinity_topk_best_mode": _rate(total, "focal_affinity_best", "focal_agents"),
        "focal_nearest_k_current_distance": _rate(total, "focal_nearest_now", "focal_agents"),
    }


def hit_rate_means(total: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The overall means only (one line per model in a comparison of many models)."""

    def r(key: str) -> float:
        return float(total[key].sum() / total["agents"].sum().clamp_min(1))

    return {"agents_judged": int(total["agents"].sum()), "affinity_topk_best_mode": r("affinity_best"),
            "nearest_k_current_distance": r("nearest_now"), "random_k": r("random"),
            "recall3_affinity_topk_best_mode": r("affinity_best_recall3"),
            "recall3_nearest_k_current_distance": r("nearest_now_recall3"),
            "affinity_overlap_with_nearest_k": r("affinity_vs_nearest_overlap")}
