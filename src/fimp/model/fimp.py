"""The FIMP network as the paper draws it (Fig. 2); docs/model.md maps every class onto the paper.

    LaneEncoder      Eq. 7 lane embeddings, gathered per agent (history and future regions)
    HistoryEncoder   motion encoder (Eqs. 4-6) -> H, history agent-lane (Eq. 8) -> H^L,
                     history agent-agent (Eqs. 9-10) -> H~
    FutureDecoder    multi-head projection (Eq. 11) -> F^m, future agent-lane, GRU_1 -> F^{m,z},
                     future agent-agent with matching (Eqs. 12-13), temporal attention, GRU_2
                     -> F~^{m,t}
    PredictionHead   Laplace loc / scale per step, endpoint-error confidence d^m -> softmin

Per-agent work (encoder, lanes, decoder, head) runs on the *real* agents only, flattened to
[A, ...] rows, so padding costs nothing there; agent-agent interaction runs on dense padded
[B, N] scenes with masks (padded agents are never keys and never change).

The loss is not part of the network: it lives in :mod:`fimp.train.loss`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fimp.data.features import Batch
from fimp.data.geometry import centerline_distance, dense_centerline_distance, relative_poses
from fimp.model.config import FIMPConfig
from fimp.model.future import FutureDecoder
from fimp.model.head import PredictionHead
from fimp.model.history import HistoryEncoder, to_dense
from fimp.model.lanes import LaneEncoder
from fimp.model.matching import Matches

__all__ = ["FIMP", "FIMPOutput", "pair_pose"]


@dataclass(eq=False)
class FIMPOutput:
    """Predictions for every agent slot of a batch (padded slots hold loc 0, scale 1, prob 1/M).

    Attributes:
        loc: [B, N, M, T, 2] Laplace location, agent frame, relative to the current position.
        scale: [B, N, M, T, 2] Laplace scale (ELU + 1 + min_scale).
        pred_error: [B, N, M] predicted endpoint displacement error d^m >= 0.
        prob: [B, N, M] softmin(d) over the modes.
        topk_index: [B, M, Z, N, k] long, selected future partners j of agent i (-1 = none);
            for ``affinity`` and ``nearest`` matching, else None.
        match_mask: [B, M, Z, N, N] bool (a broadcast view), i attends to j in future
            agent-agent interaction; None when that module is off.
        affinity: [B, M, Z, N, N] learned future affinity A_ij (``affinity`` matching only).
    """

    loc: torch.Tensor
    scale: torch.Tensor
    pred_error: torch.Tensor
    prob: torch.Tensor
    topk_index: torch.Tensor | None = None
    match_mask: torch.Tensor | None = None
    affinity: torch.Tensor | None = None

    def world(self, batch: Batch) -> torch.Tensor:
        """Predicted locations in world coordinates, float64 [B, N, M, T, 2]."""
        return batch.agent_to_world(self.loc)


def pair_pose(pos: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """[B, N, N, 4]: [p_ij, cos th_ij, sin th_ij], pose of agent j in the frame of agent i."""
    p, th = relative_poses(pos, heading)
    return torch.cat([p, torch.cos(th)[..., None], torch.sin(th)[..., None]], -1)


def _per_group(t: torch.Tensor | None, b: int, m: int, z: int) -> torch.Tensor | None:
    """[B, G or 1, N, X] -> [B, M, Z, N, X] (a broadcast view when shared by all groups)."""
    if t is None:
        return None
    if t.shape[1] == 1:
        return t[:, None].expand(b, m, z, *t.shape[2:])
    return t.reshape(b, m, z, *t.shape[2:])


class FIMP(nn.Module):
    """Future Interaction Modeling for multi-agent motion Prediction (see the module docstring).

    Args:
        cfg: the hyperparameters.
        fast_path: use the CPU-tuned exact rewrites of the attention blocks, the GRUs and the
            dropout instead of the plain paper maths (same function; see :meth:`set_fast_path`).
    """

    def __init__(self, cfg: FIMPConfig, fast_path: bool = False) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.history_agent_lane or cfg.future_agent_lane:
            self.lanes = LaneEncoder(cfg)
        self.history = HistoryEncoder(cfg)
        self.future = FutureDecoder(cfg)
        self.head = PredictionHead(cfg)
        self.set_fast_path(fast_path)

    def set_fast_path(self, enabled: bool) -> FIMP:
        """Choose, for every block at once, the plain paper maths (False) or the fast path (True).

        The fast path computes the same function (tested against the plain one, outputs and
        gradients): MLP last layers folded into attention projections, per-pair keys shared by
        all M * Z groups, K/V projections absorbed into the lane queries, matmul attention and a
        cheaper GRU loop where they are faster on CPU, and dropout masks drawn from random words.
        It changes no parameter. Returns ``self``.
        """
        self.fast_path = bool(enabled)
        for mod in self.modules():
            if hasattr(mod, "fast"):
                mod.fast = self.fast_path
        return self

    def set_fold_cache(self, enabled: bool) -> FIMP:
        """Keep the fast path's folded projection weights between no-grad calls (True) or fold
        them on every call (False, the default). Folding costs a few small matrix products per
        layer and call; the cache saves them for a model whose weights no longer change, i.e. for
        inference (:class:`fimp.predict.Predictor` turns it on). Do not train with it on: a fused
        optimizer step changes the weights without changing what the cache checks (see
        :func:`fimp.model.layers._folded`). Returns ``self``."""
        for mod in self.modules():
            mod.__dict__["_fold_cache"] = bool(enabled)
        self._drop_folds()
        return self

    def _drop_folds(self) -> None:
        """Forget every folded weight the fold cache holds."""
        for mod in self.modules():
            mod.__dict__.pop("_folds", None)

    def train(self, mode: bool = True) -> FIMP:
        """``nn.Module.train`` (and ``eval``), also dropping the folded weights kept by the fold
        cache: a training phase between two evaluations may update the weights in ways the cache
        cannot detect (fused optimizer steps, EMA swaps)."""
        self._drop_folds()
        return super().train(mode)

    def _check(self, batch: Batch) -> None:
        cfg = self.cfg
        if batch.num_history != cfg.num_history or batch.num_future != cfg.num_future:
            raise ValueError(
                f"batch has {batch.num_history} history / {batch.num_future} future steps but the model "
                f"was configured for {cfg.num_history} / {cfg.num_future} (scenes {batch.scene_id[:3]}...)"
            )

    def forward(self, batch: Batch) -> FIMPOutput:
        self._check(batch)
        lanes = self.lanes(batch) if hasattr(self, "lanes") else None
        poses = pair_pose(batch.pos, batch.heading)
        h, h_tilde = self.history(batch, lanes, poses)
        ft, matches = self.future(h, h_tilde, batch, lanes, poses)  # [A, M, T, C]
        a, m, t, c = ft.shape
        dist = self._endpoint_distance(batch, m) if self.cfg.confidence_lane_distance else None
        loc, scale, d = self.head(ft.reshape(a * m, t, c), dist)
        return self._output(batch, loc.reshape(a, m, t, 2), scale.reshape(a, m, t, 2), d.reshape(a, m), matches)

    @staticmethod
    def _endpoint_distance(batch: Batch, m: int):
        """The head's ``endpoint_distance``: agent-frame endpoints [A * M, 2] of the real agents ->
        metres to the nearest lane centerline segment of their scene [A * M] (``inf`` without lanes)."""
        am = batch.agent_mask

        def dist(end: torch.Tensor) -> torch.Tensor:
            lanes = (batch.lane_start.to(end.dtype), batch.lane_end.to(end.dtype), batch.lane_mask)
            scene_end = batch.agent_to_scene(to_dense(end.reshape(-1, m, 2), am)).to(end.dtype)  # [B, N, M, 2]
            if torch.jit.is_tracing():  # tensor ops only, every segment at once
                b, n = am.shape
                return dense_centerline_distance(scene_end.reshape(b, n * m, 2), *lanes).reshape(b, n, m)[am].reshape(-1)
            scene = am.nonzero()[:, 0].repeat_interleave(m)
            return centerline_distance(scene_end[am].reshape(-1, 2), scene, *lanes)

        return dist

    def _output(
        self, batch: Batch, loc: torch.Tensor, scale: torch.Tensor, d: torch.Tensor, matches: Matches | None
    ) -> FIMPOutput:
        """Scatter the real agents' predictions into the padded [B, N, ...] slots."""
        am = batch.agent_mask
        b, m, z = am.shape[0], self.cfg.num_modes, self.cfg.num_zones
        d_dense = to_dense(d, am)
        return FIMPOutput(
            loc=to_dense(loc, am),
            scale=to_dense(scale - 1.0, am) + 1.0,
            pred_error=d_dense,
            prob=torch.softmax(-d_dense, dim=-1),
            topk_index=None if matches is None else _per_group(matches.index, b, m, z),
            match_mask=None if matches is None else _per_group(matches.mask, b, m, z),
            affinity=None if matches is None else _per_group(matches.affinity, b, m, z),
        )
