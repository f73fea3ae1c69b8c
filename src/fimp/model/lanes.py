"""Lane embedding (Eq. 7) and the per-agent lane sets of the history and future regions.

Opt-in lane options (``FIMPConfig.lane_features``, ``lane_distance_bias``, ``lane_context``; all off
by default, which is Eq. 7 exactly): distance-scaled embedding inputs
(:func:`scaled_lane_features`), per-agent lane distances for the attention's distance bias
(``LaneSet.history_dist`` / ``future_dist``), and where each segment's lane leads
(:func:`lane_context_features`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fimp.data.features import LANE_ATTR_CARDINALITY, Batch
from fimp.data.geometry import lane_distance, lanes_in_agent_frames, lanes_within
from fimp.model.config import FIMPConfig
from fimp.model.layers import MLP

__all__ = ["LaneSet", "KeyChunk", "KeyChunks", "chunk_bounds", "LaneEncoder", "GatheredIndex", "scaled_lane_features", "lane_context_features", "CONTEXT_FEATURES"]

_LANE_IN = 4 + sum(LANE_ATTR_CARDINALITY)  # start (2), end - start (2), one-hot attributes
_SCALED_IN = 7 + sum(LANE_ATTR_CARDINALITY)  # scaled_lane_features (7), one-hot attributes
#: columns of :func:`lane_context_features`
CONTEXT_FEATURES = ("log_to_chain_end", "end_heading_cos", "end_heading_sin", "leads_none", "leads_left", "leads_right")
#: metres: two segment end points closer than this are the same point (chains and successors);
#: the data's own joints coincide exactly, this only absorbs float32 rounding of the scene frame
_JOIN_TOL = 1e-2


def scaled_lane_features(start: torch.Tensor, vec: torch.Tensor, dist: torch.Tensor, scale: float) -> torch.Tensor:
    """Embedding inputs [..., 7] that keep a segment's direction visible at any distance.

    ``[start / sqrt(|start|^2 + 1), log1p(|start| / scale), log1p(dist / scale), vec / sqrt(|vec|^2 +
    0.01), log1p(|vec| / scale)]`` for the segment start and direction ``vec`` [..., 2] in the agent
    frame and its distance ``dist`` [...] from the agent: the bearing of the start and the heading of the
    segment as (softened) unit vectors, magnitudes on a log scale. Eq. 7's raw metres let a far start
    point dominate the first layer (its LayerNorm then removes the scale), so far segments of any
    direction or attributes embed alike (benchmarks/results/map_use.md); here every input stays O(1).
    """
    r2 = (start * start).sum(-1, keepdim=True)
    l2 = (vec * vec).sum(-1, keepdim=True)
    return torch.cat([
        start * torch.rsqrt(r2 + 1.0),  # ~ start / 1 m near the agent, the unit bearing beyond
        torch.log1p(r2.sqrt() / scale),
        torch.log1p(dist[..., None] / scale),
        vec * torch.rsqrt(l2 + 1e-2),
        torch.log1p(l2.sqrt() / scale),
    ], -1)


def lane_context_features(lane_start: torch.Tensor, lane_end: torch.Tensor, lane_attr: torch.Tensor,
                          lane_mask: torch.Tensor, scale: float) -> torch.Tensor:
    """Where every segment's lane leads, from the segments of its scene alone: [B, L, 6].

    A *chain* is a maximal run of consecutive segments (index order) of one scene where each starts
    where the previous one ends (within 1 cm) and has the same attributes: the pieces of one source
    lane (polylines are cut into consecutive segments in order, :class:`fimp.data.scene.LaneSegments`).
    Per segment (columns :data:`CONTEXT_FEATURES`):

    * ``log1p(d / scale)``, d = length along the chain from the segment's start to the chain's end;
    * cos / sin of the chain's last-segment heading minus this segment's heading (the lane's end heading);
    * three 0/1 flags: some chain of the scene *starting* at this chain's end point carries turn
      direction none / left / right: the successors, e.g. the junction pieces an approach lane feeds.

    All rotation and translation invariant. Padded segments get finite values (they are masked).
    Cost: O(B * L) plus one [B, R, R] distance matrix of the R chains per scene; under a trace
    (``fimp export``) a [B, L, L] one, whose shape depends on [B, L] alone (:func:`_lane_context_static`).
    """
    dense = torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()
    return _lane_context(lane_start, lane_end, lane_attr, lane_mask, scale, dense)


def _lane_context_static(lane_start: torch.Tensor, lane_end: torch.Tensor, lane_attr: torch.Tensor,
                         lane_mask: torch.Tensor, scale: float) -> torch.Tensor:
    """:func:`lane_context_features` with the [B, L, L] successor table that a trace uses."""
    return _lane_context(lane_start, lane_end, lane_attr, lane_mask, scale, dense=True)


def _lane_context(lane_start: torch.Tensor, lane_end: torch.Tensor, lane_attr: torch.Tensor,
                  lane_mask: torch.Tensor, scale: float, dense: bool) -> torch.Tensor:
    """:func:`lane_context_features`; ``dense`` finds successors among all [B, L] slots instead of
    among the chains only. Every size and index comes from tensor ops, so the dense variant traces
    (a trace would freeze Python ints); the compact one reads the chain count from the data."""
    s, e = lane_start.reshape(-1, 2).float(), lane_end.reshape(-1, 2).float()
    attr, m = lane_attr.reshape(-1, lane_attr.shape[-1]), lane_mask.reshape(-1)
    ones = torch.ones_like(lane_mask, dtype=torch.long)
    idx = ones.reshape(-1).cumsum(0) - 1  # flat segment index
    scene_start = (ones.cumsum(1) == 1).reshape(-1)  # slot 0 of a scene: chains never cross scenes
    joined = (
        (torch.linalg.vector_norm(e[:-1] - s[1:], dim=-1) <= _JOIN_TOL) & (attr[:-1] == attr[1:]).all(-1)
        & m[:-1] & m[1:]
    )
    head = torch.cat([torch.ones_like(m[:1]), ~joined]) | scene_start  # first segment of its chain
    tail = torch.cat([head[1:], torch.ones_like(m[:1])])  # last segment of its chain
    chain = torch.cumsum(head.long(), 0) - 1
    # chain -> its first / last segment: exactly one head (tail) per chain adds its index
    first = torch.zeros_like(idx).scatter_add(0, chain, idx * head)[chain]
    last = torch.zeros_like(idx).scatter_add(0, chain, idx * tail)[chain]
    vec = e - s
    length = torch.linalg.vector_norm(vec, dim=-1)
    cs = torch.cumsum(length.double(), 0)
    to_end = (cs[last] - cs).float() + length  # this segment and the rest of its chain
    v_end = vec[last]
    norm = (length * length[last]).clamp_min(1e-6)
    cos = (vec * v_end).sum(-1) / norm
    sin = (vec[:, 0] * v_end[:, 1] - vec[:, 1] * v_end[:, 0]) / norm
    # successors: the chains of the scene whose first point is this chain's last point, each chain
    # stored at its first segment; per segment its chain's flags (leads[first])
    ok = head & m
    turn = nn.functional.one_hot(attr[:, 2].clamp(0, 2), 3).float()
    if dense:
        okc = ok[:, None]
        start_pt = torch.where(okc, s, torch.full_like(s, -1e9)).reshape(lane_start.shape)
        end_pt = torch.where(okc, e[last], torch.full_like(e, 1e9)).reshape(lane_start.shape)
        gap = end_pt[:, :, None, :] - start_pt[:, None, :, :]
        joins = (gap * gap).sum(-1) <= _JOIN_TOL ** 2  # [B, L(end), L(start)]
        table = (turn * okc).reshape(end_pt.shape[0], end_pt.shape[1], 3)
        leads = (joins.float() @ table).clamp_max(1.0).reshape(-1, 3)
    else:
        b, nl = lane_mask.shape
        heads = ok.nonzero().flatten()
        scene = heads // max(nl, 1)
        local = (ok.view(b, nl).long().cumsum(1) - 1).reshape(-1)[heads]  # rank of the chain in its scene
        r = int(local.max()) + 1 if heads.numel() else 0
        start_pt = s.new_full((b, r, 2), -1e9)
        end_pt = s.new_full((b, r, 2), 1e9)
        table = s.new_zeros(b, r, 3)
        start_pt[scene, local], end_pt[scene, local], table[scene, local] = s[heads], e[last[heads]], turn[heads]
        # exact differences: cdist's default switches to |a|^2 + |b|^2 - 2ab beyond 25 points, whose
        # float32 rounding at scene coordinates of ~100 m is several cm and missed ~5% of the joins
        joins = torch.cdist(end_pt, start_pt, compute_mode="donot_use_mm_for_euclid_dist") <= _JOIN_TOL
        leads = s.new_zeros(s.shape[0], 3)
        leads[heads] = (joins.float() @ table).clamp_max(1.0)[scene, local]  # [B, R(end), 3] at the heads
    out = torch.cat([torch.log1p(to_end / scale)[:, None], cos[:, None], sin[:, None], leads[first]], -1)
    return out.reshape(lane_mask.shape[0], lane_mask.shape[1], len(CONTEXT_FEATURES)).to(lane_start.dtype)


@dataclass(eq=False)
class GatheredIndex:
    """Which lanes make up every real agent's key set (:meth:`LaneEncoder.gather`), as P entries.

    Attributes:
        scene: long [A], the scene of every real agent (``batch.agent_mask`` order).
        agent, lane, slot: long [P], entry p is lane ``lane[p]`` of agent ``agent[p]``'s scene, at
            position ``slot[p]`` of that agent's key set.
        agents, k: A, and the key-set size K (the largest count of the batch; a tensor when traced).
        history, future: bool [P], the entry lies in the history / future region (None when
            that module is off); union: bool [P], in either (all True unless traced).
    """

    scene: torch.Tensor
    agent: torch.Tensor
    lane: torch.Tensor
    slot: torch.Tensor
    agents: int | torch.Tensor
    k: int | torch.Tensor
    history: torch.Tensor | None
    future: torch.Tensor | None
    union: torch.Tensor

    def layout(self, values: torch.Tensor | None) -> torch.Tensor | None:
        """Per-entry values [P, ...] -> the padded key sets [A, K, ...] (zeros / False in empty slots)."""
        if values is None:
            return None
        if torch.jit.is_tracing() or values.shape[0] == self.agents * self.k:
            # every agent has exactly K entries, in slot order (traced; or no agent is short of K)
            return values.reshape(self.agents, -1, *values.shape[1:])
        out = values.new_zeros(self.agents, self.k, *values.shape[1:])
        return out.index_put((self.agent, self.slot), values)


@dataclass(eq=False)
class KeyChunk:
    """Key sets of some agents with similar lane counts, padded to the largest count among them.

    Attributes:
        rows: long [A_c], the agents (rows of the real agents' order).
        keys: [A_c, K_c, C] their keys (as :attr:`LaneSet.keys`), each agent's own first.
        mask: bool [A_c, K_c], the slot holds a key (slots past an agent's count repeat its first key).
        dist: [A_c, K_c] distances for the attention's distance bias, or None.
    """

    rows: torch.Tensor
    keys: torch.Tensor
    mask: torch.Tensor
    dist: torch.Tensor | None


@dataclass(eq=False)
class KeyChunks:
    """One region's key sets in :class:`KeyChunk` s (:meth:`LaneSet.chunks`).

    Attributes:
        parts: the chunks (agents without any key in the region are in none).
        has: bool [A], the agent has at least one key in the region.
        inv: long [A], row of every agent in the chunks' rows concatenated (0 for agents without keys).
    """

    parts: list[KeyChunk]
    has: torch.Tensor
    inv: torch.Tensor
    #: the chunks' keys in one tensor [slots, C] (each part's keys a view of consecutive rows), where
    #: they were gathered from the packed keys in one piece; else None
    joined: torch.Tensor | None = None


#: cost of one more chunk in the chunked lane attention, in padded key slots (per-op overhead of
#: the attention forward and backward; 4096 measured best of 1024 - 16384 on the 1-thread dev CPU at C = 64)
CHUNK_COST_SLOTS = 4096
#: :meth:`LaneSet.chunks` attends over the padded keys (when built) while their A * K slots are at most
#: this many times the chunks' slots: a gathered key copy costs about as much as attending over a
#: slot with the history region's 8 query rows (measured at 30 agents / 400 lanes, C = 128)
PADDED_SLACK = 1.25
#: the chunk split is chosen among at most this many cut positions (quantiles of the sorted counts)
_CHUNK_CUTS = 48


def chunk_bounds(counts: list[int], overhead: int | None = None) -> list[tuple[int, int]]:
    """Cut descending ``counts`` into runs [s, e) minimising ``sum (e - s) * counts[s] + overhead * runs``.

    Exact over the cut positions considered (every position for short lists, else ``_CHUNK_CUTS``
    quantile positions plus every position where the count changes among them): a small dynamic
    programme. An agent's keys are padded to the largest count of its run.
    """
    n = len(counts)
    if n == 0:
        return []
    overhead = CHUNK_COST_SLOTS if overhead is None else overhead
    if n <= _CHUNK_CUTS:
        cuts = list(range(n + 1))
    else:
        cuts = sorted({round(i * n / _CHUNK_CUTS) for i in range(_CHUNK_CUTS + 1)})
    best = [0.0] + [float("inf")] * (len(cuts) - 1)
    prev = [0] * len(cuts)
    for j in range(1, len(cuts)):
        e = cuts[j]
        for i in range(j):
            s = cuts[i]
            cost = best[i] + (e - s) * counts[s] + overhead
            if cost < best[j]:
                best[j], prev[j] = cost, i
    out = []
    j = len(cuts) - 1
    while j > 0:
        out.append((cuts[prev[j]], cuts[j]))
        j = prev[j]
    return out[::-1]


class LaneSet:
    """The lanes every real agent may attend to, gathered per agent and padded to K.

    Attributes (the padded layouts are built on first use from the packed entries):
        keys: [A, K, C] the Eq. 7 embeddings L_iw (plain path), or the hidden layer of the lane
            MLP (fast path; its last Linear, ``proj``, is then folded into each attention).
        proj: the lane MLP's last Linear when ``keys`` are hidden features, else None.
        history: bool [A, K], lane within the history region (``lane_radius``); None when the
            history agent-lane module is off.
        future: bool [A, K], lane within the future region; None when future agent-lane is off.
        history_dist, future_dist: [A, K] metres from the agent (history) or from the future
            region's centre (future) to each segment, for the attention's distance bias; None
            unless ``lane_distance_bias`` is on (and the module exists).

    :meth:`chunks` gives a region's key sets without the padding to K (the fast path's attention).

    Without autograd the fast path may embed the lanes straight into the padded layout
    (``padded_keys``, where padding adds few rows): ``packed["keys"]`` is then None until
    :meth:`packed_keys` gathers it, and :meth:`chunks` attends over the padded keys themselves
    where that touches at most :data:`PADDED_SLACK` times the chunks' slots (no gathered copy).
    """

    def __init__(self, index: GatheredIndex, keys: torch.Tensor | None, proj: nn.Linear | None,
                 history: torch.Tensor | None, future: torch.Tensor | None, history_dist: torch.Tensor | None = None,
                 future_dist: torch.Tensor | None = None, padded_keys: torch.Tensor | None = None) -> None:
        """Args: the gather ``index`` and per-entry values [P, ...] (keys, region masks, distances);
        or ``keys`` None and ``padded_keys`` [A, K, C], the keys already in the padded layout."""
        if (keys is None) == (padded_keys is None):
            raise ValueError("give the keys either packed [P, C] or padded [A, K, C]")
        self.index = index
        self.proj = proj
        self.packed = {"keys": keys, "history": history, "future": future, "history_dist": history_dist,
                       "future_dist": future_dist}
        self._layouts: dict[str, torch.Tensor | None] = {}
        if padded_keys is not None:
            self._layouts["keys"] = padded_keys
        self._chunks: dict[str, KeyChunks] = {}

    def _flat_entries(self) -> torch.Tensor:
        """Row of every packed entry in the padded keys viewed as [A * K, C]."""
        return self.index.agent * int(self.index.k) + self.index.slot

    def packed_keys(self) -> torch.Tensor:
        """The keys per entry [P, C] (gathered from the padded keys when only those were built)."""
        if self.packed["keys"] is None:
            keys = self._layouts["keys"]
            self.packed["keys"] = keys.reshape(-1, keys.shape[-1]).index_select(0, self._flat_entries())
        return self.packed["keys"]

    def _layout(self, name: str) -> torch.Tensor | None:
        if name not in self._layouts:
            self._layouts[name] = self.index.layout(self.packed[name])
        return self._layouts[name]

    keys = property(lambda self: self._layout("keys"))
    history = property(lambda self: self._layout("history"))
    future = property(lambda self: self._layout("future"))
    history_dist = property(lambda self: self._layout("history_dist"))
    future_dist = property(lambda self: self._layout("future_dist"))

    def region(self, name: str) -> tuple[torch.Tensor, torch.Tensor | None, nn.Linear | None, torch.Tensor | None]:
        """``(keys, mask, proj, dist)`` of region ``name`` ("history" / "future"), padded [A, K]."""
        return self.keys, self._layout(name), self.proj, self._layout(f"{name}_dist")

    def chunks(self, name: str) -> KeyChunks:
        """Region ``name``'s key sets in chunks of agents with similar counts (cached).

        The agents with keys in the region, sorted by their count, are cut into runs
        (:func:`chunk_bounds`) and each run's keys are padded only to its own largest count, so
        the attention touches about the region's entries instead of A * K slots (about half of
        those are padding, and the history region holds about half of the future one's lanes).
        All chunks are gathered from the packed keys by one ``index_select`` (one scatter-add
        backward) and split. Same keys, masks and distances per agent as the padded layout.
        """
        if name in self._chunks:
            return self._chunks[name]
        g = self.index
        a = int(g.agents)
        region = self.packed[name]
        dev = g.agent.device
        ent = region.nonzero().flatten()  # the region's entries, agent-major
        cnt = torch.bincount(g.agent[ent], minlength=a)
        first = torch.cumsum(cnt, 0) - cnt
        order = torch.argsort(cnt, descending=True, stable=True)
        counts = cnt[order].tolist()
        n = sum(1 for x in counts if x > 0)
        bounds = chunk_bounds(counts[:n])
        padded = self._layouts.get("keys") if self.packed["keys"] is None else None
        slots = sum((e - s) * counts[s] for s, e in bounds)
        if padded is not None and bounds and padded.shape[0] * padded.shape[1] <= PADDED_SLACK * slots:
            # one chunk: the padded keys themselves (no gathered copy); rows without a key in the
            # region attend to every slot (finite) and are then discarded, as in the padded path
            has = cnt > 0
            rows = torch.arange(a, device=dev)
            mask = self._layout(name) | ~has[:, None]
            part = KeyChunk(rows, padded, mask, self._layout(f"{name}_dist"))
            self._chunks[name] = KeyChunks([part], has, rows)
            return self._chunks[name]
        rows, pos, masks = [], [], []
        joined = None
        for s, e in bounds:
            r = order[s:e]
            kc = counts[s]
            slots = torch.arange(kc, device=dev)
            c = cnt[r][:, None]
            masks.append(slots[None, :] < c)
            pos.append((first[r][:, None] + torch.minimum(slots[None, :], c - 1)).reshape(-1))
            rows.append(r)
        parts: list[KeyChunk] = []
        if bounds:
            at = ent.index_select(0, torch.cat(pos))  # entry of every chunk slot
            sizes = [m.numel() for m in masks]
            # split (not sliced): the backward joins the chunks' gradients in one cat instead of
            # one zero-filled copy of the whole gathered tensor per chunk
            if padded is not None:  # gathered from the padded keys (no packed copy)
                keys = padded.reshape(-1, padded.shape[-1]).index_select(0, self._flat_entries()[at]).split(sizes)
            else:
                joined = self.packed["keys"].index_select(0, at)
                keys = joined.split(sizes)
            dist = self.packed[f"{name}_dist"]
            dist = [None] * len(sizes) if dist is None else dist.index_select(0, at).split(sizes)
            for r, m, kc, dc in zip(rows, masks, keys, dist, strict=True):
                parts.append(KeyChunk(r, kc.view(*m.shape, -1), m, None if dc is None else dc.view(m.shape)))
        inv = torch.zeros(a, dtype=torch.long, device=dev)
        if n:
            inv[torch.cat(rows)] = torch.arange(n, device=dev)
        self._chunks[name] = KeyChunks(parts, cnt > 0, inv, joined)
        return self._chunks[name]


class LaneEncoder(nn.Module):
    """Eq. 7: L_iw = MLP([l_start, l_end - l_start, attr]) in agent frame i, gathered per agent.

    Each agent gets only the lanes of its regions, padded to the largest count in the batch, so
    the cost is sum over agents of (lanes in region), not N x L. The history and future regions
    share one gathered set (their union) and one embedding (the paper "borrows" the Eq. 7
    embedding for the future interaction); each attention gets its own mask over it.

    With ``lane_features = "scaled"`` the MLP's inputs are :func:`scaled_lane_features` instead of
    raw metres, with ``lane_context`` the :func:`lane_context_features` of the segment are appended,
    and with ``lane_distance_bias`` the lane set carries the distances the attention bias needs.
    """

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        self.fast = False
        self.history_region = (cfg.lane_radius, 0.0) if cfg.history_agent_lane else None
        self.future_region = (cfg.future_lane_radius, cfg.future_lane_shift) if cfg.future_agent_lane else None
        self.scaled = cfg.lane_features == "scaled"
        self.context = cfg.lane_context
        self.distance_bias = cfg.lane_distance_bias
        self.scale = float(cfg.lane_distance_scale)
        d_in = (_SCALED_IN if self.scaled else _LANE_IN) + (len(CONTEXT_FEATURES) if self.context else 0)
        self.mlp = MLP(d_in, cfg.hidden)
        offsets = torch.tensor([0, *torch.tensor(LANE_ATTR_CARDINALITY).cumsum(0)[:-1].tolist()])
        self.register_buffer("attr_offset", offsets, persistent=False)

    def onehot(self, lane_attr: torch.Tensor) -> torch.Tensor:
        """[..., 4] categories -> [..., sum(card)] one-hot (float)."""
        idx = lane_attr + self.attr_offset
        out = lane_attr.new_zeros(*lane_attr.shape[:-1], sum(LANE_ATTR_CARDINALITY), dtype=torch.float32)
        return out.scatter_(-1, idx, 1.0)

    def inputs(self, start: torch.Tensor, vec: torch.Tensor, attr_onehot: torch.Tensor,
               context: torch.Tensor | None = None) -> torch.Tensor:
        """The lane MLP's input [..., d_in] for segments (``start``, ``vec`` [..., 2] in the agent frame).

        Eq. 7's ``[start, vec, attr]`` by default; the scaled features instead with ``lane_features =
        "scaled"``; ``context`` ([..., 6], :func:`lane_context_features`) appended with ``lane_context``.
        """
        if self.scaled:
            geo = scaled_lane_features(start, vec, lane_distance(start, vec), self.scale)
        else:
            geo = torch.cat([start, vec], -1)
        parts = [geo, attr_onehot]
        if self.context:
            if context is None:
                raise ValueError("lane_context is on: the lane inputs need the segments' context features")
            parts.append(context)
        return torch.cat(parts, -1)

    def regions(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor]:
        """Which lanes of each real agent's scene lie in its regions.

        Returns ``(bi, history, future, union)``: the scene of every real agent [A] and bool [A, L]
        masks of the history and future regions (None for a module that is off) and their union.
        Computed in the scene frame (:func:`fimp.data.geometry.lanes_within`); only the lanes an
        agent keeps are moved into its frame (:meth:`gather`).
        """
        am = batch.agent_mask
        bi = am.nonzero(as_tuple=True)[0]  # scene of every real agent

        def near(region: tuple[float, float] | None) -> torch.Tensor | None:
            if region is None:
                return None
            radius, shift = region
            centre = batch.pos
            if shift != 0.0:
                centre = centre + shift * torch.stack([torch.cos(batch.heading), torch.sin(batch.heading)], -1)
            return (lanes_within(centre, batch.lane_start, batch.lane_end, radius) & batch.lane_mask[:, None, :])[am]

        hist, fut = near(self.history_region), near(self.future_region)
        union = hist if fut is None else fut if hist is None else hist | fut
        return bi, hist, fut, union

    def gather(self, batch: Batch) -> GatheredIndex | None:
        """The key set of every real agent: the lanes of its regions' union, in index order.

        Eager: the union's entries packed (no padded slot; the key set is padded to the largest
        count of the batch only when the embeddings are scattered into it). Traced (``fimp
        export``): every agent gets K = the largest count slots, its own lanes first (a ``topk``
        order, as the exporter has no stable sort), the rest masked, so every shape stays dynamic.
        None when there is no agent, no lane or no lane in any region.
        """
        tracing = torch.jit.is_tracing()
        if not tracing and (int(batch.agent_mask.sum()) == 0 or batch.lane_mask.shape[1] == 0):
            return None
        bi, hist, fut, union = self.regions(batch)
        a = bi.shape[0] if tracing else int(bi.shape[0])
        if tracing:
            # k stays a tensor (dynamic lane count); without any lane one masked lane is gathered,
            # which the attention blocks ignore (queries without keys stay unchanged)
            k = union.sum(-1).max().clamp_min(1)
            nl = union.shape[-1]
            rank = union.float() * (nl + 1) - torch.arange(nl, device=union.device, dtype=torch.float32)
            idx = rank.topk(nl, dim=-1).indices[:, :k]  # [A, K]
            rows = torch.arange(a, device=union.device)[:, None].expand_as(idx)
            agent, lane = rows.reshape(-1), idx.reshape(-1)
            slot = torch.arange(k, device=union.device)[None, :].expand_as(idx).reshape(-1)
        else:
            counts = union.sum(-1)
            k = int(counts.max())
            if k == 0:
                return None
            agent, lane = union.nonzero(as_tuple=True)  # row-major: each agent's lanes in index order
            first = torch.cumsum(counts, 0) - counts  # entry index of every agent's first lane
            slot = torch.arange(agent.shape[0], device=union.device) - first[agent]

        at = agent * union.shape[-1] + lane  # every entry in the [A * L] masks: one flat gather per mask

        def pick(mask: torch.Tensor | None) -> torch.Tensor | None:
            return None if mask is None else mask.reshape(-1).index_select(0, at)

        return GatheredIndex(bi, agent, lane, slot, a, k, pick(hist), pick(fut), pick(union))

    def forward(self, batch: Batch) -> LaneSet | None:
        """The lane sets of the real agents (``batch.agent_mask`` order), or None without lanes."""
        g = self.gather(batch)
        if g is None:
            return None
        am = batch.agent_mask
        scene = g.scene[g.agent]
        nl = batch.lane_start.shape[1]
        flat = scene * nl + g.lane  # every entry's lane in the [B * L] lanes: one index for every lane table

        def lanes_at(table: torch.Tensor) -> torch.Tensor:  # table [B, L, F] -> [P, F]
            return table.reshape(-1, table.shape[-1]).index_select(0, flat)

        # the kept lanes only, each in its agent's frame: [P, 2] (P entries)
        s_g, v_g = lanes_in_agent_frames(
            batch.pos[am].index_select(0, g.agent)[:, None], batch.heading[am].index_select(0, g.agent)[:, None],
            lanes_at(batch.lane_start)[:, None], lanes_at(batch.lane_end)[:, None],
        )
        s_g, v_g = s_g[:, 0, 0], v_g[:, 0, 0]
        context = None
        if self.context:
            ctx = lane_context_features(batch.lane_start, batch.lane_end, batch.lane_attr, batch.lane_mask, self.scale)
            context = lanes_at(ctx)
        feats = self.inputs(s_g, v_g, self.onehot(lanes_at(batch.lane_attr)), context)
        # the last Linear of the MLP is folded into each attention's K/V projection on the fast path
        padded_keys = None
        if self._embed_padded(g, feats.shape[0]):
            # straight into the padded [A, K] layout (empty slots embed zero features; masked)
            padded_keys, keys = self.mlp.hidden(g.layout(feats)), None
        else:
            keys = self.mlp.hidden(feats) if self.fast else self.mlp(feats)
        hist, fut = g.history, g.future
        hist_dist = fut_dist = None
        if self.distance_bias:
            if hist is not None:
                hist_dist = lane_distance(s_g, v_g)
            if fut is not None:
                shift = self.future_region[1]
                fut_dist = hist_dist if shift == 0.0 and hist_dist is not None else lane_distance(s_g, v_g, shift)
        return LaneSet(g, keys, self.mlp.net[-1] if self.fast else None, hist, fut, hist_dist, fut_dist, padded_keys)

    def _embed_padded(self, g: GatheredIndex, entries: int) -> bool:
        """Embed the lanes into the padded layout (True) or per entry (False); same keys.

        Fast path without autograd (and not traced) only, where the padding adds at most
        ``PADDED_SLACK - 1`` of the entries as rows: the attention then reads the padded keys
        without gathering them per region (:meth:`LaneSet.chunks`)."""
        if not self.fast or torch.is_grad_enabled() or torch.jit.is_tracing():
            return False
        return int(g.agents) * int(g.k) <= PADDED_SLACK * entries
