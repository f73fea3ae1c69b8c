"""Lane embedding (Eq. 7) and the per-agent lane sets of the history and future regions."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fimp.data.features import LANE_ATTR_CARDINALITY, Batch
from fimp.data.geometry import lane_neighbours, lanes_in_agent_frames
from fimp.model.config import FIMPConfig
from fimp.model.layers import MLP

__all__ = ["LaneSet", "LaneEncoder"]

_LANE_IN = 4 + sum(LANE_ATTR_CARDINALITY)  # start (2), end - start (2), one-hot attributes


@dataclass(eq=False)
class LaneSet:
    """The lanes every real agent may attend to, gathered per agent and padded to K.

    Attributes:
        keys: [A, K, C] the Eq. 7 embeddings L_iw (plain path), or the hidden layer of the lane
            MLP (fast path; its last Linear, ``proj``, is then folded into each attention).
        proj: the lane MLP's last Linear when ``keys`` are hidden features, else None.
        history: bool [A, K], lane within the history region (``lane_radius``); None when the
            history agent-lane module is off.
        future: bool [A, K], lane within the future region; None when future agent-lane is off.
    """

    keys: torch.Tensor
    proj: nn.Linear | None
    history: torch.Tensor | None
    future: torch.Tensor | None


class LaneEncoder(nn.Module):
    """Eq. 7: L_iw = MLP([l_start, l_end - l_start, attr]) in agent frame i, gathered per agent.

    Each agent gets only the lanes of its regions, padded to the largest count in the batch, so
    the cost is sum over agents of (lanes in region), not N x L. The history and future regions
    share one gathered set (their union) and one embedding (the paper "borrows" the Eq. 7
    embedding for the future interaction); each attention gets its own mask over it.
    """

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        self.fast = False
        self.history_region = (cfg.lane_radius, 0.0) if cfg.history_agent_lane else None
        self.future_region = (cfg.future_lane_radius, cfg.future_lane_shift) if cfg.future_agent_lane else None
        self.mlp = MLP(_LANE_IN, cfg.hidden)
        offsets = torch.tensor([0, *torch.tensor(LANE_ATTR_CARDINALITY).cumsum(0)[:-1].tolist()])
        self.register_buffer("attr_offset", offsets, persistent=False)

    def onehot(self, lane_attr: torch.Tensor) -> torch.Tensor:
        """[..., 4] categories -> [..., sum(card)] one-hot (float)."""
        idx = lane_attr + self.attr_offset
        out = lane_attr.new_zeros(*lane_attr.shape[:-1], sum(LANE_ATTR_CARDINALITY), dtype=torch.float32)
        return out.scatter_(-1, idx, 1.0)

    def regions(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None,
                                             torch.Tensor | None, torch.Tensor]:
        """Every lane of each real agent's scene in that agent's frame, and which lie in its regions.

        Returns ``(bi, start, vec, history, future, union)``: the scene of every real agent [A],
        segment start and direction [A, L, 2] in the agent's own frame, bool [A, L] masks of the
        history and future regions (None for a module that is off) and their union.
        (:func:`fimp.analysis.mapuse.gather_lanes` reads the same sets.)
        """
        am = batch.agent_mask
        bi = am.nonzero(as_tuple=True)[0]  # scene of every real agent
        start, vec = lanes_in_agent_frames(
            batch.pos[am][:, None], batch.heading[am][:, None], batch.lane_start[bi], batch.lane_end[bi]
        )
        start, vec = start[:, 0], vec[:, 0]  # [A, L, 2] in every agent's own frame
        lane_ok = batch.lane_mask[bi]
        ones = lane_ok.new_ones(lane_ok.shape[0], 1)

        def near(region: tuple[float, float] | None) -> torch.Tensor | None:
            if region is None:
                return None
            return lane_neighbours(start[:, None], vec[:, None], ones, lane_ok, *region)[:, 0]

        hist, fut = near(self.history_region), near(self.future_region)
        union = hist if fut is None else fut if hist is None else hist | fut
        return bi, start, vec, hist, fut, union

    def forward(self, batch: Batch) -> LaneSet | None:
        """The lane sets of the real agents (``batch.agent_mask`` order), or None without lanes."""
        tracing = torch.jit.is_tracing()  # fimp.export: one traced path for every scene size
        if not tracing and (int(batch.agent_mask.sum()) == 0 or batch.lane_mask.shape[1] == 0):
            return None
        bi, start, vec, hist, fut, union = self.regions(batch)
        a = bi.shape[0] if tracing else int(bi.shape[0])
        if tracing:
            # k stays a tensor (dynamic lane count); without any lane one masked lane is gathered,
            # which the attention blocks ignore (queries without keys stay unchanged)
            k = union.sum(-1).max().clamp_min(1)
            nl = union.shape[-1]
            # the union's lanes first, each group in index order: what the stable sort gives
            # (the TorchScript-based ONNX exporter has no stable sort)
            rank = union.float() * (nl + 1) - torch.arange(nl, device=union.device, dtype=torch.float32)
            idx = rank.topk(nl, dim=-1).indices[:, :k]
        else:
            k = int(union.sum(-1).max())
            if k == 0:
                return None
            # the lanes of the union first (stable order), cut to the largest count of the batch
            idx = torch.sort(union.to(torch.uint8), dim=-1, descending=True, stable=True).indices[:, :k]
        rows = torch.arange(a, device=start.device)[:, None]
        # attributes one-hot for the gathered lanes only (no [A, L, attributes] tensor)
        feats = torch.cat([start[rows, idx], vec[rows, idx], self.onehot(batch.lane_attr)[bi[:, None], idx]], -1)
        hist = None if hist is None else hist[rows, idx]
        fut = None if fut is None else fut[rows, idx]
        if self.fast:
            # the last Linear of the MLP is folded into each attention's K/V projection
            return LaneSet(self.mlp.net[:-1](feats), self.mlp.net[-1], hist, fut)
        return LaneSet(self.mlp(feats), None, hist, fut)
