"""How a trained FIMP uses the map: lane sets, lane attention, lane attributes, inference ablations.

Everything here observes a model without changing what it computes:

* :func:`gather_lanes` repeats the gather of :class:`fimp.model.lanes.LaneEncoder` (which lanes
  every real agent gets, in which order) and returns the agent-frame geometry of each gathered
  key, so attention weights can be related to where the lanes are.
* :class:`LaneAttentionRecorder` registers forward hooks on the agent-lane attention blocks
  (history and future) and recomputes each block's softmax weights from the block's own inputs
  with the plain maths of :class:`fimp.model.layers.CrossAttentionBlock` (the fast path computes
  the same function); the forward pass itself is untouched.
* :func:`attention_summary` turns weights [R, H, Q, K] into per-head entropy, effective number of
  lanes, top-1 weight and the attention mass on lane groups against the uniform share.
* :func:`embedding_sensitivity` asks the Eq. 7 lane MLP how much a segment's embedding changes
  when its direction, its attributes or its distance change, as a function of its distance.
* :func:`turn_lane_approach`: how far ahead the first turn-marked lane piece on a turning focal
  agent's true path is (does the turn have to be anticipated from far away, or is it at hand?).
* :func:`lane_regions` and :func:`strip_lanes` / :func:`constant_lane_attributes` are the inference
  ablations (restricted lane regions, no lanes, no attributes) used by ``benchmarks/map_use.py``.

Lane groups of one agent (all in its own frame, x along its heading; distances to the nearest
point of the segment):

* ``near5``: the segment passes within 5 m of the agent;
* ``own_lane``: within 2 m of the agent and pointing within 30 degrees of its heading (the lane it
  drives on);
* ``on_path``: within 2 m of some valid ground-truth future position of the agent (the lanes it
  will drive on; an oracle group, for analysis only);
* ``behind``: the segment lies entirely behind the agent (both end points at x < -5 m);
* ``on_mode_path`` (future attention, one set per mode): within 2 m of that mode's own predicted
  positions (does mode m look at the lanes it then drives along?).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from fimp.data.features import Batch
from fimp.data.geometry import lanes_in_agent_frames

__all__ = [
    "GatheredLanes",
    "gather_lanes",
    "segment_distance",
    "lane_groups",
    "mode_path_groups",
    "cross_attention_weights",
    "LaneAttentionRecorder",
    "attention_summary",
    "AttentionAccumulator",
    "lane_regions",
    "strip_lanes",
    "constant_lane_attributes",
    "quantiles",
    "embedding_sensitivity",
    "turn_lane_approach",
    "GROUPS",
]

#: lane groups of :func:`lane_groups` (module docstring) and the per-mode group of :func:`mode_path_groups`
GROUPS = ("near5", "own_lane", "on_path", "behind", "on_mode_path")


@dataclass(eq=False)
class GatheredLanes:
    """The lanes every real agent attends to, in the order of the model's key set.

    Attributes:
        index: long [A, K] lane index into the batch's lanes (scene of the agent).
        valid: bool [A, K] the key is one of the agent's lanes (the union of its regions).
        history: bool [A, K] or None, within the history region.
        future: bool [A, K] or None, within the future region.
        start: [A, K, 2] segment start in the agent frame; vec: [A, K, 2] end - start.
        attr: long [A, K, 4] lane attributes.
        agent_batch: long [A] scene of every real agent; agent_slot: long [A] its slot in the scene.
    """

    index: torch.Tensor
    valid: torch.Tensor
    history: torch.Tensor | None
    future: torch.Tensor | None
    start: torch.Tensor
    vec: torch.Tensor
    attr: torch.Tensor
    agent_batch: torch.Tensor
    agent_slot: torch.Tensor


def gather_lanes(encoder: nn.Module, batch: Batch) -> GatheredLanes | None:
    """Which lanes ``encoder`` (a :class:`fimp.model.lanes.LaneEncoder`) gathers for each agent.

    The key sets of ``LaneEncoder.forward`` (:meth:`~fimp.model.lanes.LaneEncoder.gather`): the union
    of the history and future regions in index order, padded to the largest count of the batch.
    Returns None where the encoder returns None (no agent or no lane in the batch).
    """
    g = encoder.gather(batch)
    if g is None:
        return None
    bi, slot = batch.agent_mask.nonzero(as_tuple=True)
    index = g.layout(g.lane)  # [A, K]; empty slots point at lane 0 and are not valid
    valid = g.layout(g.union)
    rows = bi[:, None]
    start, vec = lanes_in_agent_frames(batch.pos[batch.agent_mask][:, None], batch.heading[batch.agent_mask][:, None],
                                       batch.lane_start[rows, index], batch.lane_end[rows, index])
    return GatheredLanes(
        index=index, valid=valid, history=g.layout(g.history), future=g.layout(g.future),
        start=start[:, 0], vec=vec[:, 0], attr=batch.lane_attr[rows, index], agent_batch=bi, agent_slot=slot,
    )


def segment_distance(points: torch.Tensor, start: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """Distance of points [..., P, 2] to segments [..., K, 2] (start, end - start): [..., P, K]."""
    rel = points[..., :, None, :] - start[..., None, :, :]
    ln2 = (vec * vec).sum(-1).clamp_min(1e-9)[..., None, :]
    u = ((rel * vec[..., None, :, :]).sum(-1) / ln2).clamp(0.0, 1.0)
    closest = start[..., None, :, :] + u[..., None] * vec[..., None, :, :]
    return torch.linalg.vector_norm(points[..., :, None, :] - closest, dim=-1)


def lane_groups(lanes: GatheredLanes, fut: torch.Tensor, fut_mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """The lane groups of the module docstring, each bool [A, K] (and ``valid``).

    Args:
        lanes: from :func:`gather_lanes`.
        fut: [A, T, 2] ground-truth future of the same agents in their own frames; fut_mask [A, T].
    """
    origin = lanes.start.new_zeros(lanes.start.shape[0], 1, 2)
    d0 = segment_distance(origin, lanes.start, lanes.vec)[:, 0]  # [A, K]
    ang = torch.atan2(lanes.vec[..., 1], lanes.vec[..., 0]).abs()
    dpath = segment_distance(fut, lanes.start, lanes.vec)  # [A, T, K]
    dpath = torch.where(fut_mask[..., None], dpath, torch.full_like(dpath, math.inf)).min(1).values
    end_x = lanes.start[..., 0] + lanes.vec[..., 0]
    v = lanes.valid
    return {
        "near5": v & (d0 <= 5.0),
        "own_lane": v & (d0 <= 2.0) & (ang <= math.radians(30.0)),
        "on_path": v & (dpath <= 2.0),
        "behind": v & (lanes.start[..., 0] < -5.0) & (end_x < -5.0),
    }


def mode_path_groups(lanes: GatheredLanes, loc: torch.Tensor, radius: float = 2.0) -> torch.Tensor:
    """bool [A, M, K]: the segment passes within ``radius`` of mode m's predicted positions.

    Args:
        loc: [A, M, T, 2] predicted locations of the same agents in their own frames.
    """
    a, m, t, _ = loc.shape
    d = segment_distance(loc.reshape(a, m * t, 2), lanes.start, lanes.vec).reshape(a, m, t, -1)
    return lanes.valid[:, None] & (d.min(2).values <= radius)


def cross_attention_weights(block: nn.Module, x: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor,
                            key_proj: nn.Linear | None = None, key_dist: torch.Tensor | None = None) -> torch.Tensor:
    """Softmax weights [R, H, Q, K] of a :class:`fimp.model.layers.CrossAttentionBlock` call.

    Same arguments as the block's forward (``key_dist`` feeds the block's distance bias, if it has
    one); plain maths (the block's fast path computes the same attention). Masked keys get weight 0;
    a row without keys gets all zeros.
    """
    r, nq, c = x.shape
    h = block.heads
    d = c // h
    q = block.q(block.norm_q(x)).reshape(r, nq, h, d).transpose(1, 2)  # [R, H, Q, d]
    emb = keys if key_proj is None else key_proj(keys)
    k = block.kv(emb)[..., :c].reshape(r, -1, h, d).transpose(1, 2)  # [R, H, K, d]
    logits = (q @ k.transpose(-1, -2)) / math.sqrt(d)
    bias = block.logit_bias(key_dist)
    if bias is not None:
        logits = logits + bias[:, :, None, :]
    logits = logits.masked_fill(~key_mask[:, None, None, :], -math.inf)
    w = torch.softmax(logits, dim=-1)
    return torch.nan_to_num(w, nan=0.0)


class LaneAttentionRecorder:
    """Records the agent-lane attention weights of every forward pass of ``model`` (a FIMP).

    ``records`` maps ``"history/0"``, ``"future/0"``, ... (module / layer) to the weights
    [A, H, Q, K] of the last forward pass (Q = 1 for history, M modes for the future), and
    ``masks`` to the key masks [A, K]. Use as a context manager; hooks are removed on exit.
    """

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self.records: dict[str, torch.Tensor] = {}
        self.masks: dict[str, torch.Tensor] = {}
        self._handles: list[Any] = []

    def __enter__(self) -> LaneAttentionRecorder:
        for part in ("history", "future"):
            layers = getattr(getattr(self.model, part), "lane", None)
            if layers is None:
                continue
            for i, block in enumerate(layers):
                self._handles.append(block.register_forward_hook(self._hook(f"{part}/{i}"), with_kwargs=True))
        return self

    def _hook(self, name: str):
        def hook(block: nn.Module, args: tuple, kwargs: dict, _out: Any) -> None:
            if kwargs.get("lanes") is not None:  # called with a LaneSet: its padded layout
                x = args[0] if args else kwargs["x"]
                keys, key_mask, key_proj, key_dist = kwargs["lanes"].region(kwargs["region"])
            else:
                names = ("x", "keys", "key_mask", "key_proj", "key_dist")
                x, keys, key_mask, key_proj, key_dist = [*args, *(kwargs.get(k) for k in names[len(args):])][:5]
            with torch.no_grad():
                self.records[name] = cross_attention_weights(block, x, keys, key_mask, key_proj, key_dist)
            self.masks[name] = key_mask
        return hook

    def __exit__(self, *exc: Any) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()


def attention_summary(weights: torch.Tensor, mask: torch.Tensor, groups: dict[str, torch.Tensor],
                      rows: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per-row, per-head statistics of attention weights (sums over rows, for accumulation).

    Args:
        weights: [R, H, Q, K] (rows summing to 1 over the masked keys).
        mask: bool [R, K] keys attended to; groups: name -> bool [R, K] (subsets of interest) or
            [R, Q, K] (one subset per query, e.g. the lanes along each mode's own prediction).
        rows: bool [R] rows to count (default: every row with at least one key).
    Returns:
        float64 sums over the counted rows and the Q queries, each [H]: ``count`` (rows x queries),
        ``keys`` (K of the row), ``entropy`` (nats), ``norm_entropy`` (entropy / log K, rows with
        K >= 2), ``eff_lanes`` (exp entropy), ``top1``, ``top10`` (mass of the 10 largest weights);
        per group ``mass_<g>`` and ``share_<g>`` (|g| / K, the mass under uniform attention);
        ``mode_tv``: mean total-variation distance between the Q queries' distributions (Q > 1).
    """
    r, h, nq, _ = weights.shape
    kcount = mask.sum(-1)
    ok = kcount > 0 if rows is None else rows & (kcount > 0)
    w = weights[ok].double()  # [R', H, Q, K]
    kc = kcount[ok].double()
    ent = -(w * torch.log(w.clamp_min(1e-30))).sum(-1)  # [R', H, Q]
    logk = torch.log(kc)[:, None, None]
    many = (kc >= 2)[:, None, None].expand_as(ent)
    out: dict[str, torch.Tensor] = {
        "count": torch.full((h,), float(w.shape[0] * nq), dtype=torch.float64),
        "keys": (kc[:, None, None].expand_as(ent)).sum((0, 2)),
        "entropy": ent.sum((0, 2)),
        "norm_entropy": torch.where(many, ent / logk.clamp_min(1e-9), torch.zeros_like(ent)).sum((0, 2)),
        "norm_entropy_count": many.double().sum((0, 2)),
        "eff_lanes": ent.exp().sum((0, 2)),
        "top1": w.max(-1).values.sum((0, 2)),
        "top10": w.topk(min(10, w.shape[-1]), dim=-1).values.sum(-1).sum((0, 2)),
    }
    for name, g in groups.items():
        gm = g[ok].double()  # [R', K] (one set per row) or [R', Q, K] (one per query)
        gq = gm[:, None, None] if gm.dim() == 2 else gm[:, None]  # [R', 1, 1 or Q, K]
        out[f"mass_{name}"] = (w * gq).sum(-1).sum((0, 2))
        share = (gq.sum(-1) / kc[:, None, None]).expand(-1, h, nq)  # [R', H, Q]
        out[f"share_{name}"] = share.sum((0, 2))
    if nq > 1:
        pair = (w[:, :, :, None, :] - w[:, :, None, :, :]).abs().sum(-1) * 0.5  # [R', H, Q, Q]
        npairs = nq * (nq - 1)
        out["mode_tv"] = pair.sum((2, 3)).sum(0) / npairs * nq  # per row: mean over pairs, times Q
    return out


@dataclass
class AttentionAccumulator:
    """Adds :func:`attention_summary` sums over batches and turns them into means per head."""

    sums: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)

    def add(self, name: str, stats: dict[str, torch.Tensor]) -> None:
        cur = self.sums.setdefault(name, {})
        for k, v in stats.items():
            cur[k] = cur[k] + v if k in cur else v.clone()

    def means(self) -> dict[str, dict[str, Any]]:
        """name -> {stat: [per-head means], stat_mean: mean over heads, lift_<g>: mass / share}."""
        res: dict[str, dict[str, Any]] = {}
        for name, s in self.sums.items():
            cnt = s["count"].clamp_min(1.0)
            m: dict[str, Any] = {"rows_x_queries": float(s["count"][0])}
            for k, v in s.items():
                if k in ("count", "norm_entropy_count"):
                    continue
                den = s["norm_entropy_count"].clamp_min(1.0) if k == "norm_entropy" else cnt
                per_head = (v / den).tolist()
                m[k] = per_head
                m[f"{k}_mean"] = float(np.mean(per_head))
            for g in GROUPS:
                if f"mass_{g}" in s:
                    lift = (s[f"mass_{g}"] / s[f"share_{g}"].clamp_min(1e-12)).tolist()
                    m[f"lift_{g}"] = lift
                    m[f"lift_{g}_mean"] = float(np.mean(lift))
            res[name] = m
        return res


@contextmanager
def lane_regions(model: nn.Module, history: tuple[float, float] | None | str = "keep",
                 future: tuple[float, float] | None | str = "keep") -> Iterator[nn.Module]:
    """Temporarily set the (radius, forward shift) of the lane regions of ``model.lanes``.

    ``"keep"`` leaves a region as it is; a tuple replaces it. Only which lanes are gathered changes
    (an inference ablation); no weight changes. Restored on exit.
    """
    enc = model.lanes
    old = (enc.history_region, enc.future_region)
    if enc.history_region is not None and history != "keep":
        enc.history_region = history
    if enc.future_region is not None and future != "keep":
        enc.future_region = future
    try:
        yield model
    finally:
        enc.history_region, enc.future_region = old


def strip_lanes(batch: Batch) -> Batch:
    """The batch with every lane masked out (the model then sees no map)."""
    return replace(batch, lane_mask=torch.zeros_like(batch.lane_mask))


def constant_lane_attributes(batch: Batch) -> Batch:
    """The batch with every lane attribute set to category 0 (not an intersection, no traffic
    control, no turn, vehicle lane): the geometry stays, the attributes carry nothing."""
    return replace(batch, lane_attr=torch.zeros_like(batch.lane_attr))


def quantiles(values: Any, qs: tuple[float, ...] = (0.1, 0.25, 0.5, 0.75, 0.9)) -> dict[str, float]:
    """``mean`` and the quantiles ``p10`` ... of a 1-d sample (NaN where empty)."""
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        return {"mean": float("nan"), **{f"p{round(q * 100)}": float("nan") for q in qs}}
    return {"mean": float(v.mean()), **{f"p{round(q * 100)}": float(np.quantile(v, q)) for q in qs}}



def embedding_sensitivity(encoder: nn.Module, radii: tuple[float, ...] = (2.0, 5.0, 10.0, 20.0, 40.0, 80.0),
                          angles: int = 8, seg_len: float = 5.0) -> dict[str, dict[str, float]]:
    """How distinguishable lanes are in the Eq. 7 embedding, by distance from the agent.

    For segments starting at distance r (``angles`` bearings around the agent), the cosine
    similarity between the embedding of

    * ``direction``: a segment pointing along the agent's heading and the same one pointing across it;
    * ``attributes``: a plain lane and the same segment marked intersection + traffic control +
      left turn;
    * ``distance``: the segment and the same one 25% farther away (same bearing and direction).

    1.0 means the two cannot be told apart. Args: ``encoder`` a :class:`fimp.model.lanes.LaneEncoder`
    (its ``mlp`` and ``onehot``). Returns ``{str(r): {"direction", "attributes", "distance"}}``
    (means over the bearings).
    """
    from fimp.data.scene import TurnDirection

    plain = encoder.onehot(torch.zeros(1, 4, dtype=torch.long))
    marked = encoder.onehot(torch.tensor([[1, 1, int(TurnDirection.LEFT), 0]]))
    fwd, side = torch.tensor([[seg_len, 0.0]]), torch.tensor([[0.0, seg_len]])
    cos = nn.functional.cosine_similarity
    out: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for r in radii:
            acc = {"direction": 0.0, "attributes": 0.0, "distance": 0.0}
            for j in range(angles):
                a = 2 * math.pi * j / angles
                p = torch.tensor([[r * math.cos(a), r * math.sin(a)]])

                def emb(pos: torch.Tensor, vec: torch.Tensor, attr: torch.Tensor) -> torch.Tensor:
                    # a lone straight piece: no successor, its chain ends with it
                    ctx = None
                    if getattr(encoder, "context", False):
                        ctx = torch.tensor([[math.log1p(seg_len / encoder.scale), 1.0, 0.0, 0.0, 0.0, 0.0]])
                    return encoder.mlp(encoder.inputs(pos, vec, attr, ctx))[0]

                base = emb(p, fwd, plain)
                acc["direction"] += float(cos(base, emb(p, side, plain), dim=0))
                acc["attributes"] += float(cos(base, emb(p, fwd, marked), dim=0))
                acc["distance"] += float(cos(base, emb(1.25 * p, fwd, plain), dim=0))
            out[f"{r:g}"] = {k: v / angles for k, v in acc.items()}
    return out


def turn_lane_approach(batch: Batch, turn_deg: float = 30.0, radius: float = 1.0) -> list[tuple[float, float, float]]:
    """For every focal agent that turns (heading change > ``turn_deg`` over the future, as the
    turning metric), where its true path first touches a turn-marked lane segment.

    Returns one ``(distance_m, time_s, speed_mps)`` per such agent whose path comes within
    ``radius`` of a segment with ``turn_direction != NONE``: the straight-line distance from the
    current position to that first future point, its time (0.1 s steps) and the agent's current
    speed (last history displacement x 10). Needs no model.
    """
    from fimp.data.scene import TurnDirection
    from fimp.metrics import heading_change

    hc = heading_change(batch.fut, batch.fut_mask)
    out: list[tuple[float, float, float]] = []
    for s in range(batch.num_scenes):
        f = int(batch.focal_index[s])
        if not (math.isfinite(float(hc[s, f])) and float(hc[s, f]) > math.radians(turn_deg)):
            continue
        turn = batch.lane_mask[s] & (batch.lane_attr[s, :, 2] != int(TurnDirection.NONE))
        if not bool(turn.any()):
            continue
        st, ve = lanes_in_agent_frames(batch.pos[s:s + 1, f:f + 1], batch.heading[s:s + 1, f:f + 1],
                                       batch.lane_start[s:s + 1, turn], batch.lane_end[s:s + 1, turn])
        fut, fm = batch.fut[s, f], batch.fut_mask[s, f]
        d = segment_distance(fut, st[0, 0], ve[0, 0]).min(-1).values
        hit = torch.nonzero((d <= radius) & fm).flatten()
        if len(hit):
            t = int(hit[0])
            out.append((float(fut[t].norm()), (t + 1) * 0.1, float(batch.hist_disp[s, f, -1].norm()) * 10.0))
    return out
