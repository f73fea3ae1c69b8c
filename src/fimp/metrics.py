"""Motion forecasting metrics: Argoverse single-agent, multi-agent "world" and overlap rate.

Everything is vectorised numpy (torch tensors are accepted and converted, so the training and
evaluation loops can pass model outputs directly). Shapes use B scenes, N agents, K predicted
modes, T future steps.

**Single-agent protocol** (Argoverse 1 leaderboard, AV2 single-agent; data-formats.md 3.2/5.2).
For each agent and each K in ``ks``: take the top-K forecasts *by probability* (stable, so
equal probabilities keep the given order; with ``prob=None`` the first K with uniform
probability, as the AV1 server does), renormalise their probabilities over those K, pick the
forecast with the lowest FDE; ``minFDE`` is its FDE, ``minADE`` its ADE (not the lowest ADE),
``MR`` counts ``minFDE > miss_threshold`` (2.0 m), ``brierFDE = minFDE + (1 - p_best)^2``.
K = 1 is the most likely forecast, whose renormalised probability is 1, so brierFDE_1 = minFDE_1.
When fewer than K forecasts exist (e.g. a constant-velocity baseline with one mode), all of
them are used: the K = 6 metrics then equal the K = 1 ones.

**Missing ground truth** (av2's functions assume complete tracks): errors are taken over the
valid steps only. ADE is the mean over valid steps, FDE is the error at the *last valid* step
(as QCNet's metrics do), and an agent without any valid future step is not scored at all.
With complete ground truth this is exactly av2's ``compute_ade`` / ``compute_fde``.

**World metrics** (AV2 multi-agent; av2 ``compute_world_*``). In scene b the world m is mode
m of every scored agent jointly. The scored set is ``scored_mask`` agents with at least one
valid future step. The world probability is the mean over the scored agents of their
(non-renormalised) mode probabilities: our models predict per-agent mode probabilities, and the
mean of distributions that each sum to one is again a distribution over worlds (documented
choice; a submission must ship one probability per world). The top-K worlds by that
probability are renormalised, the best world is the one with the lowest mean FDE over the
scored agents, and in that one world: ``world_minFDE`` = mean FDE, ``world_minADE`` = mean
ADE, ``world_MR`` = fraction of scored agents missed, ``world_brierFDE`` = mean FDE +
(1 - p_world)^2. Each is averaged over scenes.

**Overlap rate** (av2 ``compute_world_collisions``). A predicted world overlaps when two
*predicted* agents (``predict_mask``) have predicted centres closer than ``overlap_threshold``
(strictly less, 1.0 m default) at the same future step. Every future step of every predicted
agent is used (predictions exist at every step even where the ground truth ends).
``overlap_rate`` is the share of scenes whose most probable world (highest world probability,
as above) overlaps; ``overlap_rate_all_worlds`` the share over all (scene, world) pairs of the
top-max(ks) worlds; ``gt_overlap_rate`` the same test on the ground truth (pairs of predicted
agents at steps where both are valid), a reference for what the data itself contains (on
real AV2 data pedestrians next to cars already come closer than 1 m); ``overlap_rate_scored``
is ``overlap_rate`` restricted to the scored agents, the tracks an AV2 multi-agent submission
holds.
**Predictions and ground truth must be in one common frame (world or scene frame) for the
overlap rate**; agent-frame predictions give meaningless overlaps. :meth:`MetricAccumulator.
update_batch` maps agent-frame model outputs to the world frame for you.

**Averaging.** Focal metrics average over scenes whose focal agent has a valid future step;
``all_*`` metrics average over every scored agent with a valid future step of every scene
(pooled); ``all_predicted_*`` over every ``predict_mask`` agent with a valid future step
(on simulated data every agent is predictable); world metrics and overlap rates average over
scenes. Scenes where no predicted or scored agent has any valid future step (test split) are
skipped and counted in ``num_skipped_scenes``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from fimp.data.features import Batch

__all__ = [
    "AgentMetrics",
    "WorldMetrics",
    "MetricAccumulator",
    "to_numpy",
    "renormalise",
    "topk_by_probability",
    "displacement_errors",
    "agent_metrics",
    "world_probability",
    "world_ranking",
    "world_metrics",
    "world_overlaps",
    "gt_overlaps",
    "COLLISION_THRESHOLD",
    "OFFROAD_THRESHOLD",
    "TURN_THRESHOLD_DEG",
    "metric_ks",
    "agent_collisions",
    "distance_to_segments",
    "heading_change",
    "ProtocolMetricAccumulator",
]

ArrayLike = Any  # numpy array or torch tensor


def to_numpy(x: ArrayLike, dtype: Any = None) -> np.ndarray:
    """A numpy copy/view of a numpy array or (any-device, grad-carrying) torch tensor.

    Half-precision tensors (bf16 / fp16 under mixed precision) are widened to float32 first,
    since numpy has no bfloat16.
    """
    if hasattr(x, "detach"):
        x = x.detach()
        if x.is_floating_point() and x.element_size() < 4:
            x = x.float()
        x = x.cpu().numpy()
    x = np.asarray(x)
    return x.astype(dtype, copy=False) if dtype is not None else x


def renormalise(p: np.ndarray) -> np.ndarray:
    """Scores ``p`` [..., k] (>= 0; negatives count as 0) -> probabilities summing to 1 over the
    last axis; all-zero rows become uniform instead of dividing by zero. The one renormalisation
    of the top-K forecasts (single agent) and the top-K worlds (multi-agent)."""
    p = np.clip(np.asarray(p, np.float64), 0.0, None)
    tot = p.sum(-1, keepdims=True)
    return np.where(tot > 0, p / np.where(tot > 0, tot, 1.0), 1.0 / p.shape[-1])


def topk_by_probability(
    pred: ArrayLike, prob: ArrayLike | None, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The top-``k`` forecasts by probability, with probabilities renormalised over them.

    Args:
        pred: [..., K, T, 2] forecasts.
        prob: [..., K] probabilities (or scores >= 0), or None for "first k, uniform".
        k: number of forecasts kept; ``min(k, K)`` are kept when fewer exist.
    Returns:
        (pred_k [..., k', T, 2], prob_k [..., k'] summing to 1, index [..., k'] into K), ordered
        by descending probability (stable: ties keep the given order).
    """
    pred = to_numpy(pred, np.float64)
    kk = min(int(k), pred.shape[-3])
    if kk < 1:
        raise ValueError(f"need at least one forecast and k >= 1, got K={pred.shape[-3]}, k={k}")
    lead = pred.shape[:-3]
    if prob is None:
        idx = np.broadcast_to(np.arange(kk), (*lead, kk))
        p = np.full((*lead, kk), 1.0 / kk)
        return pred[..., :kk, :, :], p, idx
    prob = to_numpy(prob, np.float64)
    if prob.shape != pred.shape[:-2]:
        raise ValueError(f"probabilities have shape {prob.shape}, expected {pred.shape[:-2]} (one per forecast)")
    idx = np.argsort(-prob, axis=-1, kind="stable")[..., :kk]
    p = renormalise(np.take_along_axis(prob, idx, -1))
    pk = np.take_along_axis(pred, idx[..., None, None], -3)
    return pk, p, idx


def displacement_errors(
    pred: ArrayLike, gt: ArrayLike, gt_mask: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ADE and FDE of every forecast over the valid ground-truth steps.

    Args:
        pred: [..., K, T, 2]; gt: [..., T, 2]; gt_mask: [..., T] bool (None = all valid).
    Returns:
        (ade [..., K], fde [..., K], has_gt [...]): ADE = mean error over valid steps, FDE = error
        at the last valid step; NaN where the agent has no valid step (``has_gt`` False).
    """
    pred = to_numpy(pred, np.float64)
    gt = to_numpy(gt, np.float64)
    mask = np.ones(gt.shape[:-1], bool) if gt_mask is None else to_numpy(gt_mask, bool)
    if gt.shape != pred.shape[:-3] + pred.shape[-2:] or mask.shape != gt.shape[:-1]:
        raise ValueError(f"shapes do not match: pred {pred.shape}, gt {gt.shape}, gt_mask {mask.shape}")
    t = mask.shape[-1]
    err = np.linalg.norm(pred - gt[..., None, :, :], axis=-1)  # [..., K, T]
    m = mask[..., None, :]
    cnt = mask.sum(-1)
    has = cnt > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(m, err, 0.0).sum(-1) / cnt[..., None]
    last = t - 1 - np.argmax(mask[..., ::-1], axis=-1)  # last valid step (0 if none; masked below)
    fde = np.take_along_axis(err, np.broadcast_to(last[..., None, None], err.shape[:-1] + (1,)), -1)[..., 0]
    ade = np.where(has[..., None], ade, np.nan)
    fde = np.where(has[..., None], fde, np.nan)
    return ade, fde, has


@dataclass
class AgentMetrics:
    """Per-agent best-of-K results (arrays over the leading dims; NaN where no ground truth)."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray  # bool; False where no ground truth (use has_gt)
    brier_fde: np.ndarray
    p_best: np.ndarray  # renormalised probability of the min-FDE forecast
    best_mode: np.ndarray  # index into the original K of the min-FDE forecast
    has_gt: np.ndarray


def agent_metrics(
    pred: ArrayLike,
    prob: ArrayLike | None,
    gt: ArrayLike,
    gt_mask: ArrayLike | None = None,
    k: int = 6,
    miss_threshold: float = 2.0,
) -> AgentMetrics:
    """minADE / minFDE / miss / brier-minFDE at ``k`` per agent (single-agent protocol).

    Args:
        pred: [..., K, T, 2]; prob: [..., K] or None; gt: [..., T, 2]; gt_mask: [..., T].
    """
    pk, p, idx = topk_by_probability(pred, prob, k)
    ade, fde, has = displacement_errors(pk, gt, gt_mask)
    best = np.argmin(np.where(np.isnan(fde), np.inf, fde), axis=-1)[..., None]  # first minimum
    min_fde = np.take_along_axis(fde, best, -1)[..., 0]
    min_ade = np.take_along_axis(ade, best, -1)[..., 0]
    p_best = np.take_along_axis(p, best, -1)[..., 0]
    return AgentMetrics(
        min_ade=min_ade,
        min_fde=min_fde,
        miss=has & (np.nan_to_num(min_fde) > miss_threshold),
        brier_fde=min_fde + (1.0 - p_best) ** 2,
        p_best=p_best,
        best_mode=np.take_along_axis(idx, best, -1)[..., 0],
        has_gt=has,
    )


def world_probability(prob: ArrayLike, agent_mask: ArrayLike) -> np.ndarray:
    """Probability of each world: mean over ``agent_mask`` agents of their mode probabilities.

    Args:
        prob: [B, N, K]; agent_mask: [B, N] bool.
    Returns:
        [B, K], summing to 1 per scene when each agent's probabilities do (uniform where the
        mask is empty).
    """
    prob = to_numpy(prob, np.float64)
    m = to_numpy(agent_mask, bool)
    cnt = m.sum(-1, keepdims=True)
    wp = np.where(m[..., None], prob, 0.0).sum(1) / np.maximum(cnt, 1)
    return np.where(cnt > 0, wp, 1.0 / prob.shape[-1])


def world_ranking(prob: ArrayLike, scored_mask: ArrayLike, predict_mask: ArrayLike, gt_mask: ArrayLike) -> np.ndarray:
    """The worlds of every scene ordered by probability, most probable first: long [B, K].

    The one definition of "the most probable joint world" (``overlap_rate`` uses column 0): the
    world probability (:func:`world_probability`) over the scored agents that have ground truth;
    a scene without any such agent ranks by its predicted agents instead. Ties keep mode order.

    Args:
        prob: [B, N, K]; scored_mask, predict_mask: [B, N] bool; gt_mask: [B, N, T] bool.
    """
    w = to_numpy(scored_mask, bool) & to_numpy(gt_mask, bool).any(-1)
    pm = to_numpy(predict_mask, bool)
    wp = world_probability(prob, np.where(w.any(1, keepdims=True), w, pm))
    return np.argsort(-wp, axis=-1, kind="stable")


@dataclass
class WorldMetrics:
    """Per-scene world metrics at one K (NaN where the scene has no scored agent)."""

    min_ade: np.ndarray  # [B]
    min_fde: np.ndarray  # [B]
    miss_rate: np.ndarray  # [B], fraction of scored agents missed in the best world
    brier_fde: np.ndarray  # [B]
    best_world: np.ndarray  # [B], index into K
    p_world: np.ndarray  # [B], renormalised probability of the best world
    valid: np.ndarray  # [B] bool, the scene has at least one scored agent with ground truth


def world_metrics(
    pred: ArrayLike,
    prob: ArrayLike,
    gt: ArrayLike,
    gt_mask: ArrayLike | None,
    scored_mask: ArrayLike,
    k: int = 6,
    miss_threshold: float = 2.0,
) -> WorldMetrics:
    """Joint ("world") minADE / minFDE / miss rate / brier-minFDE per scene (see module doc).

    Args:
        pred: [B, N, K, T, 2]; prob: [B, N, K]; gt: [B, N, T, 2]; gt_mask: [B, N, T] or None;
        scored_mask: [B, N] agents scored jointly (agents without valid ground truth are ignored).
    """
    pred = to_numpy(pred, np.float64)
    b, n, kk_all = pred.shape[:3]
    ade, fde, has = displacement_errors(pred, gt, gt_mask)  # [B, N, K]
    w = to_numpy(scored_mask, bool) & has  # [B, N]
    cnt = w.sum(1)
    wp = world_probability(prob, w)  # [B, K]
    kk = min(int(k), kk_all)
    idx = np.argsort(-wp, axis=-1, kind="stable")[:, :kk]
    p = renormalise(np.take_along_axis(wp, idx, -1))
    denom = np.maximum(cnt, 1)[:, None]
    wade = np.where(w[..., None], np.nan_to_num(ade), 0.0).sum(1) / denom  # [B, K]
    wfde = np.where(w[..., None], np.nan_to_num(fde), 0.0).sum(1) / denom
    wmiss = (w[..., None] & (np.nan_to_num(fde) > miss_threshold)).sum(1) / denom
    wfde_k = np.take_along_axis(wfde, idx, -1)
    best_k = np.argmin(wfde_k, axis=-1)[:, None]
    best = np.take_along_axis(idx, best_k, -1)
    valid = cnt > 0
    nan = np.where(valid, 1.0, np.nan)
    min_fde = np.take_along_axis(wfde, best, -1)[:, 0] * nan
    p_world = np.take_along_axis(p, best_k, -1)[:, 0]
    return WorldMetrics(
        min_ade=np.take_along_axis(wade, best, -1)[:, 0] * nan,
        min_fde=min_fde,
        miss_rate=np.take_along_axis(wmiss, best, -1)[:, 0] * nan,
        brier_fde=min_fde + (1.0 - p_world) ** 2,
        best_world=best[:, 0],
        p_world=p_world,
        valid=valid,
    )


def _any_pair_closer(xy: np.ndarray, step_mask: np.ndarray, agent_mask: np.ndarray, threshold: float) -> np.ndarray:
    """Whether two different masked agents come closer than ``threshold`` at the same step.

    Args:
        xy: [B, N, W, T, 2]; step_mask: [B, N, T] (steps usable per agent); agent_mask [B, N].
    Returns:
        bool [B, W]: some pair i != j and step t with both usable and |xy_i - xy_j| < threshold.
    """
    b, n, w, t, _ = xy.shape
    out = np.zeros((b, w), bool)
    if n < 2 or t == 0:
        return out
    # prune with the pairs' bounding boxes over time (a lower bound of their distance at any
    # common step): in a real scene few pairs are near, so the exact test runs on those only
    m = step_mask[:, :, None, :, None]
    lo = np.where(m, xy, np.inf).min(3)  # [B, N, W, 2]
    hi = np.where(m, xy, -np.inf).max(3)
    gap = np.maximum(np.maximum(lo[:, None] - hi[:, :, None], lo[:, :, None] - hi[:, None]), 0.0)  # [B, N, N, W, 2]
    near = (gap**2).sum(-1) < threshold**2
    upper = np.triu(np.ones((n, n), bool), 1)
    near &= (agent_mask[:, :, None] & agent_mask[:, None, :] & upper)[..., None]
    bi, ii, jj, wi = np.nonzero(near)
    thr2 = threshold**2
    chunk = max(1, 2_000_000 // max(t, 1))  # bounded memory in crowded scenes
    for s in range(0, len(bi), chunk):
        sl = slice(s, s + chunk)
        bb, i, j, ww = bi[sl], ii[sl], jj[sl], wi[sl]
        d2 = ((xy[bb, i, ww] - xy[bb, j, ww]) ** 2).sum(-1)  # [P, T]
        hit = ((d2 < thr2) & step_mask[bb, i] & step_mask[bb, j]).any(-1)
        out[bb[hit], ww[hit]] = True
    return out


def world_overlaps(pred: ArrayLike, agent_mask: ArrayLike, threshold: float = 1.0) -> np.ndarray:
    """bool [B, K]: in world k, two different ``agent_mask`` agents come closer than ``threshold``.

    Equals ``compute_world_collisions(pred[b, mask]).any(axis=0)`` of av2 per scene. ``pred``
    ([B, N, K, T, 2]) must be in one common frame for all agents of a scene.
    """
    pred = to_numpy(pred, np.float64)
    m = to_numpy(agent_mask, bool)
    steps = np.ones((*m.shape, pred.shape[3]), bool)
    return _any_pair_closer(pred, steps, m, threshold)


def gt_overlaps(gt: ArrayLike, gt_mask: ArrayLike, agent_mask: ArrayLike, threshold: float = 1.0) -> np.ndarray:
    """bool [B]: two different ``agent_mask`` agents' ground-truth centres come closer than
    ``threshold`` at a step where both are valid. gt: [B, N, T, 2], gt_mask: [B, N, T]."""
    gt = to_numpy(gt, np.float64)
    return _any_pair_closer(gt[:, :, None], to_numpy(gt_mask, bool), to_numpy(agent_mask, bool), threshold)[:, 0]


class MetricAccumulator:
    """Accumulates every metric over batches; ``compute()`` returns plain floats.

    Usage::

        acc = MetricAccumulator(ks=(1, 6))
        for batch in loader:
            out = model(batch)
            acc.update_batch(batch, out.loc, out.prob)      # agent frame -> world, then update
            # or: acc.update(pred, prob, gt, gt_mask, focal_index, scored_mask, predict_mask)
        metrics = acc.compute()    # {"minADE_6": ..., "world_minFDE_6": ..., "overlap_rate": ...}

    In a distributed run every process accumulates its own scenes (each scene on exactly one
    process) and :meth:`all_reduce` sums the states before ``compute()``.

    Keys of ``compute()`` (for every k in ``ks``; NaN where nothing was scored):
    ``minADE_k, minFDE_k, MR_k, brierFDE_k`` (focal agent, mean over scenes),
    ``all_minADE_k, all_minFDE_k, all_MR_k, all_brierFDE_k`` (all scored agents, pooled),
    ``all_predicted_minADE_k, all_predicted_minFDE_k, all_predicted_MR_k, all_predicted_brierFDE_k``
    (every predictable agent with ground truth, pooled),
    ``world_minADE_k, world_minFDE_k, world_MR_k, world_brierFDE_k`` (joint worlds, mean over
    scenes), ``overlap_rate, overlap_rate_all_worlds, gt_overlap_rate``, ``overlap_rate_scored``
    (most probable world, scored agents only, as AV2's multi-agent submissions hold only those), and the counts
    ``num_scenes`` (evaluated), ``num_skipped_scenes`` (no future ground truth),
    ``num_focal``, ``num_all_agents``, ``num_all_predicted_agents``, ``num_world_scenes``.
    """

    def __init__(self, ks: tuple[int, ...] = (1, 6), miss_threshold: float = 2.0, overlap_threshold: float = 1.0):
        if not ks or any(int(k) < 1 for k in ks):
            raise ValueError(f"ks must be positive integers, got {ks}")
        self.ks = tuple(int(k) for k in ks)
        self.miss_threshold = float(miss_threshold)
        self.overlap_threshold = float(overlap_threshold)
        self.reset()

    def keys(self) -> tuple[str, ...]:
        """The averaged metrics, in a fixed order (the layout of :meth:`state`)."""
        names = ("minADE", "minFDE", "MR", "brierFDE")
        per_k = tuple(f"{p}{n}_{k}" for k in self.ks for p in ("", "all_", "all_predicted_", "world_") for n in names)
        return per_k + ("overlap_rate", "overlap_rate_all_worlds", "gt_overlap_rate", "overlap_rate_scored")

    def reset(self) -> None:
        """Forget everything accumulated so far."""
        self._sum: dict[str, float] = dict.fromkeys(self.keys(), 0.0)
        self._cnt: dict[str, int] = dict.fromkeys(self.keys(), 0)
        self._num_scenes = 0
        self._num_skipped = 0

    def _add(self, key: str, values: np.ndarray, where: np.ndarray) -> None:
        v = np.asarray(values, np.float64)[where]
        self._sum[key] += float(v.sum())
        self._cnt[key] += int(v.size)

    def state(self) -> np.ndarray:
        """Everything accumulated as one float64 vector of sums and counts (fixed layout for these
        ``ks``). States of disjoint sets of scenes add up: the sum of two states is the state of
        their union, which is how :meth:`all_reduce` combines the ranks of a distributed run."""
        keys = self.keys()
        return np.asarray([self._sum[k] for k in keys] + [self._cnt[k] for k in keys]
                          + [self._num_scenes, self._num_skipped], np.float64)

    def load_state(self, state: ArrayLike) -> None:
        """Replace everything accumulated by ``state`` (a :meth:`state` vector, or a sum of them)."""
        v = to_numpy(state, np.float64).reshape(-1)
        keys = self.keys()
        if v.shape != (2 * len(keys) + 2,):
            raise ValueError(f"metric state has {v.size} values, expected {2 * len(keys) + 2} for ks={self.ks}")
        self._sum = {k: float(x) for k, x in zip(keys, v[: len(keys)], strict=True)}
        self._cnt = {k: int(round(x)) for k, x in zip(keys, v[len(keys): 2 * len(keys)], strict=True)}
        self._num_scenes, self._num_skipped = int(round(v[-2])), int(round(v[-1]))

    def merge(self, other: MetricAccumulator) -> None:
        """Add what ``other`` accumulated (same ``ks``) to this accumulator."""
        self.load_state(self.state() + other.state())

    def all_reduce(self, reduce_sum: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """Sum the states of every process of a distributed run into each of them.

        ``reduce_sum`` takes a float64 tensor and returns its elementwise sum over all processes
        (``trainer.strategy.reduce(t, reduce_op="sum")``, or ``torch.distributed.all_reduce``).
        Sums and counts are reduced, never per-process means, so :meth:`compute` afterwards gives
        exactly the metrics of the union of all processes' scenes.
        """
        import torch

        out = reduce_sum(torch.from_numpy(self.state()))
        self.load_state(out)

    def update(
        self,
        pred: ArrayLike,
        prob: ArrayLike | None,
        gt: ArrayLike,
        gt_mask: ArrayLike,
        focal_index: ArrayLike,
        scored_mask: ArrayLike,
        predict_mask: ArrayLike,
    ) -> None:
        """Add one batch.

        Args:
            pred: [B, N, K, T, 2] forecasts (K >= 1) in the same frame as ``gt``; use the world or
                scene frame for a meaningful overlap rate.
            prob: [B, N, K] mode probabilities (each agent's sum to 1), or None (uniform, first K).
            gt: [B, N, T, 2]; gt_mask: [B, N, T] bool (padded agents / missing steps False).
            focal_index: [B] long; scored_mask, predict_mask: [B, N] bool (padded agents False).
        """
        pred = to_numpy(pred, np.float64)
        if pred.ndim != 5 or pred.shape[-1] != 2:
            raise ValueError(f"pred must be [B, N, K, T, 2], got shape {pred.shape}")
        b, n, kk, t, _ = pred.shape
        if prob is None:
            prob = np.full((b, n, kk), 1.0 / kk)
        prob = to_numpy(prob, np.float64)
        gt = to_numpy(gt, np.float64)
        gm = to_numpy(gt_mask, bool)
        fi = to_numpy(focal_index, np.int64).reshape(-1)
        sm = to_numpy(scored_mask, bool)
        pm = to_numpy(predict_mask, bool)
        if prob.shape != (b, n, kk) or gt.shape != (b, n, t, 2) or gm.shape != (b, n, t):
            raise ValueError(
                f"inconsistent shapes: pred {pred.shape}, prob {prob.shape}, gt {gt.shape}, gt_mask {gm.shape}"
            )
        if sm.shape != (b, n) or pm.shape != (b, n) or fi.shape != (b,):
            raise ValueError(f"masks must be [B, N] = {(b, n)} and focal_index [B]")
        used = pm | sm
        if not np.isfinite(pred[used]).all() or not np.isfinite(prob[used]).all():
            raise ValueError("non-finite predictions or probabilities for a predicted agent")
        has = gm.any(-1)  # [B, N]
        rows = np.arange(b)
        focal_has = has[rows, fi]
        scene_ok = (has & (pm | sm)).any(1) | focal_has
        self._num_skipped += int((~scene_ok).sum())
        self._num_scenes += int(scene_ok.sum())
        if not scene_ok.any():
            return
        sel = np.flatnonzero(scene_ok)
        pred, prob, gt, gm, fi, sm, pm, has = pred[sel], prob[sel], gt[sel], gm[sel], fi[sel], sm[sel], pm[sel], has[sel]
        focal = np.zeros_like(sm)
        focal[np.arange(len(sel)), fi] = True
        groups = {"": focal & has, "all_": sm & has, "all_predicted_": pm & has}
        for k in self.ks:
            am = agent_metrics(pred, prob, gt, gm, k, self.miss_threshold)
            for prefix, where in groups.items():
                self._add(f"{prefix}minADE_{k}", am.min_ade, where)
                self._add(f"{prefix}minFDE_{k}", am.min_fde, where)
                self._add(f"{prefix}MR_{k}", am.miss, where)
                self._add(f"{prefix}brierFDE_{k}", am.brier_fde, where)
            wm = world_metrics(pred, prob, gt, gm, sm, k, self.miss_threshold)
            self._add(f"world_minADE_{k}", wm.min_ade, wm.valid)
            self._add(f"world_minFDE_{k}", wm.min_fde, wm.valid)
            self._add(f"world_MR_{k}", wm.miss_rate, wm.valid)
            self._add(f"world_brierFDE_{k}", wm.brier_fde, wm.valid)
        # overlaps among the top-max(ks) worlds, ranked by the scored agents' world probability
        top = world_ranking(prob, sm, pm, gm)[:, : min(max(self.ks), kk)]
        ptop = np.take_along_axis(pred, top[:, None, :, None, None], 2)
        ov = world_overlaps(ptop, pm, self.overlap_threshold)  # [B', W], world 0 most probable
        ones = np.ones(len(sel), bool)
        self._add("overlap_rate", ov[:, 0], ones)
        self._add("overlap_rate_all_worlds", ov, np.ones_like(ov))
        self._add("gt_overlap_rate", gt_overlaps(gt, gm, pm, self.overlap_threshold), ones)
        # the AV2 multi-agent view: only the scored (submitted) agents can collide
        self._add("overlap_rate_scored", world_overlaps(ptop[:, :, :1], sm, self.overlap_threshold)[:, 0], ones)

    def update_batch(self, batch: Batch, loc: torch.Tensor, prob: torch.Tensor | None) -> None:
        """Add a model output for a :class:`~fimp.data.features.Batch`: the one path from model
        outputs to metrics (training validation, ``fimp eval``, the benchmarks all use it).

        ``loc`` [B, N, K, T, 2] is in each agent's frame relative to its current position (the
        model's output); it and ``batch.fut`` are mapped to world coordinates first, so the
        overlap rate is measured in one common frame. The masks: predicted agents are
        ``predict_mask & agent_mask`` (padding rows never count), scored agents the predicted
        ones that are also ``scored_mask``.
        """
        pred_w = batch.agent_to_world(loc.detach())
        gt_w = batch.agent_to_world(batch.fut)
        pm = batch.predict_mask & batch.agent_mask
        self.update(pred_w, prob, gt_w, batch.fut_mask, batch.focal_index, batch.scored_mask & pm, pm)

    def compute(self) -> dict[str, float]:
        """Every metric as a float (NaN where nothing was scored) plus the counts."""
        out: dict[str, float] = {}
        prefixes = ("", "all_", "all_predicted_", "world_")
        for k in self.ks:
            for prefix in prefixes:
                for name in ("minADE", "minFDE", "MR", "brierFDE"):
                    key = f"{prefix}{name}_{k}"
                    c = self._cnt[key]
                    out[key] = self._sum[key] / c if c else float("nan")
        for key in ("overlap_rate", "overlap_rate_all_worlds", "gt_overlap_rate", "overlap_rate_scored"):
            c = self._cnt[key]
            out[key] = self._sum[key] / c if c else float("nan")
        out["num_scenes"] = self._num_scenes
        out["num_skipped_scenes"] = self._num_skipped
        k0 = self.ks[0]
        out["num_focal"] = self._cnt.get(f"minFDE_{k0}", 0)
        out["num_all_agents"] = self._cnt.get(f"all_minFDE_{k0}", 0)
        out["num_all_predicted_agents"] = self._cnt.get(f"all_predicted_minFDE_{k0}", 0)
        out["num_world_scenes"] = self._cnt.get(f"world_minFDE_{k0}", 0)
        return out


# ---- protocol metrics beyond Argoverse's (ETH/UCY best-of-K, collisions, map compliance, turns) --------------

#: pedestrian collision threshold (m): two pedestrians' centres closer than this at the same step
#: count as a collision (about one body width; the value common in crowd-prediction papers)
COLLISION_THRESHOLD = 0.2
#: offroad threshold (m): an endpoint farther than this from every lane centerline is off the map
OFFROAD_THRESHOLD = 2.5
#: a focal agent "turns" when its heading changes by more than this over the future (degrees)
TURN_THRESHOLD_DEG = 30.0


def metric_ks(num_modes: int) -> tuple[int, ...]:
    """The K values reported for an ``num_modes``-mode model: 1, 6 and K = M (sorted, unique)."""
    m = int(num_modes)
    if m < 1:
        raise ValueError(f"num_modes must be >= 1, got {num_modes}")
    return tuple(sorted({1, 6, m}))


def agent_collisions(xy: ArrayLike, step_mask: ArrayLike, subject_mask: ArrayLike, partner_mask: ArrayLike,
                     threshold: float = COLLISION_THRESHOLD) -> np.ndarray:
    """bool [B, N]: subject i comes closer than ``threshold`` (strictly) to another partner j at a step
    where both are usable.

    Args:
        xy: [B, N, T, 2] positions in one common frame; step_mask: [B, N, T] usable steps;
        subject_mask: [B, N] agents tested; partner_mask: [B, N] agents they can collide with.
    """
    xy = to_numpy(xy, np.float64)
    sm = to_numpy(step_mask, bool)
    subj = to_numpy(subject_mask, bool)
    part = to_numpy(partner_mask, bool)
    b, n = xy.shape[:2]
    out = np.zeros((b, n), bool)
    if n < 2:
        return out
    for s in range(b):  # one scene at a time: [N, N, T] stays small even in crowds
        i_idx, j_idx = np.flatnonzero(subj[s]), np.flatnonzero(part[s])
        if not len(i_idx) or not len(j_idx):
            continue
        xs, ms = xy[s], sm[s]
        d2 = ((xs[i_idx][:, None] - xs[j_idx][None]) ** 2).sum(-1)  # [I, J, T]
        both = ms[i_idx][:, None] & ms[j_idx][None]
        hit = (d2 < threshold**2) & both
        hit &= (i_idx[:, None] != j_idx[None, :])[..., None]
        out[s, i_idx] = hit.any((1, 2))
    return out


def distance_to_segments(points: ArrayLike, start: ArrayLike, end: ArrayLike, segment_mask: ArrayLike) -> np.ndarray:
    """[B, P]: distance of each point [B, P, 2] to the nearest masked segment (inf without segments);
    float64, :func:`fimp.data.geometry.dense_centerline_distance` on NumPy input."""
    import torch

    from fimp.data.geometry import dense_centerline_distance

    t = lambda x: torch.as_tensor(to_numpy(x, np.float64))  # noqa: E731
    mask = torch.as_tensor(to_numpy(segment_mask, bool))
    return dense_centerline_distance(t(points), t(start), t(end), mask).numpy()


def heading_change(fut_local: ArrayLike, fut_mask: ArrayLike, min_chord: float = 0.5) -> np.ndarray:
    """[B, N] absolute heading change (radians) over the future, NaN where undefined.

    ``fut_local`` [B, N, T, 2] is in each agent's frame (x along its current heading, as the model's
    frame), so the change is the angle of the final direction of travel: the chord over the last
    ``max(1, T // 6)`` steps (5 of 30, 10 of 60, 2 of 12). Undefined (NaN) where those steps are not
    valid or the chord is shorter than ``min_chord`` metres (the agent stops: no direction).
    """
    f = to_numpy(fut_local, np.float64)
    m = to_numpy(fut_mask, bool)
    t = f.shape[2]
    s = max(1, t // 6)
    if t <= s:
        return np.full(f.shape[:2], np.nan)
    chord = f[:, :, -1] - f[:, :, -1 - s]
    ok = m[:, :, -1] & m[:, :, -1 - s] & (np.linalg.norm(chord, axis=-1) >= min_chord)
    return np.where(ok, np.abs(np.arctan2(chord[..., 1], chord[..., 0])), np.nan)


class ProtocolMetricAccumulator:
    """Metrics of other protocols than Argoverse's, next to :class:`MetricAccumulator`.

    Keys of ``compute()`` (NaN where nothing was scored, ``None``-able in JSON):

    * ``sepminADE_k`` (focal) and ``all_sepminADE_k`` (all scored agents, pooled), for every k in
      ``ks``: the minimum over the top-k modes of ADE, taken **independently** of the minimum of
      FDE, the ETH/UCY protocol (Trajectron++, AgentFormer). Argoverse's ``minADE_k`` is instead
      the ADE of the min-FDE mode, so ``sepminADE_k <= minADE_k``. The FDE minima of both
      protocols coincide: the ETH/UCY best-of-20 FDE is ``all_minFDE_20``.
    * ``collision_rate``: share of scored agents (with ground truth) whose trajectory in the most
      probable joint world (world = mode m of every agent; ranked by the mean of the scored agents'
      mode probabilities, as for ``overlap_rate``) comes closer than ``collision_threshold``
      (0.2 m) to another predicted agent's at the same future step; ``gt_collision_rate`` the same
      test on the ground truth (steps where both are valid); ``collision_rate_scenes`` the share of
      scenes with at least one such scored agent.
    * ``offroad_rate``: share of scored agents (with ground truth) whose most probable endpoint
      (their own highest-probability mode, last future step) is farther than
      ``offroad_threshold`` (2.5 m) from every lane centerline segment of the scene;
      ``gt_offroad_rate`` the same for the true endpoint (last valid step). Only scenes with
      lanes count; without any lane both are NaN (not defined).
    * ``turning_minADE_k``, ``turning_minFDE_k``: focal-agent minADE / minFDE (Argoverse protocol)
      over the focal agents whose heading changes by more than ``turn_threshold_deg`` (30) over the
      future (:func:`heading_change`), with ``num_turning`` such agents.

    Use :meth:`update_batch` with a Batch and agent-frame model outputs.
    """

    def __init__(self, ks: tuple[int, ...] = (1, 6), collision_threshold: float = COLLISION_THRESHOLD,
                 offroad_threshold: float = OFFROAD_THRESHOLD, turn_threshold_deg: float = TURN_THRESHOLD_DEG,
                 miss_threshold: float = 2.0) -> None:
        if not ks or any(int(k) < 1 for k in ks):
            raise ValueError(f"ks must be positive integers, got {ks}")
        self.ks = tuple(int(k) for k in ks)
        self.collision_threshold = float(collision_threshold)
        self.offroad_threshold = float(offroad_threshold)
        self.turn_threshold = np.deg2rad(float(turn_threshold_deg))
        self.miss_threshold = float(miss_threshold)
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated so far."""
        self._sum: dict[str, float] = {}
        self._cnt: dict[str, int] = {}

    def _add(self, key: str, values: np.ndarray, where: np.ndarray) -> None:
        v = np.asarray(values, np.float64)[where]
        self._sum[key] = self._sum.get(key, 0.0) + float(v.sum())
        self._cnt[key] = self._cnt.get(key, 0) + int(v.size)

    def update(self, pred: ArrayLike, prob: ArrayLike | None, gt: ArrayLike, gt_mask: ArrayLike, focal_index: ArrayLike,
               scored_mask: ArrayLike, predict_mask: ArrayLike, heading_change_rad: ArrayLike | None = None,
               lane_start: ArrayLike | None = None, lane_end: ArrayLike | None = None,
               lane_mask: ArrayLike | None = None) -> None:
        """Add one batch; arrays as for :meth:`MetricAccumulator.update` (one common frame for all
        agents and lanes of a scene), plus ``heading_change_rad`` [B, N] (NaN = undefined) and the
        lane segments ``lane_start`` / ``lane_end`` [B, L, 2] with ``lane_mask`` [B, L]."""
        pred = to_numpy(pred, np.float64)
        b, n, kk, t, _ = pred.shape
        prob = np.full((b, n, kk), 1.0 / kk) if prob is None else to_numpy(prob, np.float64)
        gt, gm = to_numpy(gt, np.float64), to_numpy(gt_mask, bool)
        fi = to_numpy(focal_index, np.int64).reshape(-1)
        pm = to_numpy(predict_mask, bool)
        sm = to_numpy(scored_mask, bool) & pm
        has = gm.any(-1)
        scored = sm & has
        focal = np.zeros((b, n), bool)
        focal[np.arange(b), fi] = True
        focal &= has
        for k in self.ks:
            pk, _, _ = topk_by_probability(pred, prob, k)
            ade, _, _ = displacement_errors(pk, gt, gm)
            sep = np.where(np.isnan(ade), np.inf, ade).min(-1)
            self._add(f"sepminADE_{k}", sep, focal)
            self._add(f"all_sepminADE_{k}", sep, scored)
        # collisions in the most probable joint world
        wp = world_probability(prob, np.where(scored.any(1, keepdims=True), scored, pm))
        top = np.argmax(wp, axis=-1)  # first maximum: ties keep mode order
        world = np.take_along_axis(pred, top[:, None, None, None, None], 2)[:, :, 0]  # [B, N, T, 2]
        steps = np.broadcast_to(pm[..., None], (b, n, t))
        col = agent_collisions(world, steps, scored, pm, self.collision_threshold)
        self._add("collision_rate", col, scored)
        scene_ok = scored.any(1)
        self._add("collision_rate_scenes", col.any(1), scene_ok)
        gcol = agent_collisions(gt, gm & pm[..., None], scored, pm, self.collision_threshold)
        self._add("gt_collision_rate", gcol, scored)
        # map compliance of the most probable endpoint (scenes with lanes only)
        if lane_start is not None and lane_mask is not None and lane_end is not None:
            lm = to_numpy(lane_mask, bool)
            with_lanes = lm.any(1)
            if with_lanes.any():
                best = np.argmax(prob, axis=-1)  # [B, N]
                end_pred = np.take_along_axis(pred[:, :, :, -1], best[..., None, None], 2)[:, :, 0]
                last = t - 1 - np.argmax(gm[..., ::-1], axis=-1)
                end_gt = np.take_along_axis(gt, last[..., None, None], 2)[:, :, 0]
                dp = distance_to_segments(end_pred, lane_start, lane_end, lm)
                dg = distance_to_segments(end_gt, lane_start, lane_end, lm)
                where = scored & with_lanes[:, None]
                self._add("offroad_rate", dp > self.offroad_threshold, where)
                self._add("gt_offroad_rate", dg > self.offroad_threshold, where)
        # focal agents that turn
        if heading_change_rad is not None:
            hc = to_numpy(heading_change_rad, np.float64)
            turning = focal & (np.nan_to_num(hc, nan=0.0) > self.turn_threshold)
            for k in self.ks:
                am = agent_metrics(pred, prob, gt, gm, k, self.miss_threshold)
                self._add(f"turning_minADE_{k}", am.min_ade, turning)
                self._add(f"turning_minFDE_{k}", am.min_fde, turning)

    def update_batch(self, batch: Batch, loc: torch.Tensor, prob: torch.Tensor | None) -> None:
        """Add agent-frame model outputs for a Batch (predictions, ground truth and lanes in the scene frame)."""
        pm = batch.predict_mask & batch.agent_mask
        self.update(
            batch.agent_to_scene(loc.detach().float()), None if prob is None else prob.detach().double(),
            batch.agent_to_scene(batch.fut), batch.fut_mask, batch.focal_index, batch.scored_mask & pm, pm,
            heading_change_rad=heading_change(batch.fut, batch.fut_mask),
            lane_start=batch.lane_start, lane_end=batch.lane_end, lane_mask=batch.lane_mask,
        )

    def compute(self) -> dict[str, float]:
        """Every metric as a float (NaN where nothing was scored) plus ``num_turning``."""
        keys = [f"{p}sepminADE_{k}" for k in self.ks for p in ("", "all_")]
        keys += ["collision_rate", "gt_collision_rate", "collision_rate_scenes", "offroad_rate", "gt_offroad_rate"]
        keys += [f"turning_{m}_{k}" for k in self.ks for m in ("minADE", "minFDE")]
        out = {key: (self._sum[key] / self._cnt[key] if self._cnt.get(key) else float("nan")) for key in keys}
        out["num_turning"] = self._cnt.get(f"turning_minFDE_{self.ks[0]}", 0)
        return out
