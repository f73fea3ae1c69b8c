"""The FIMP network, top to bottom (see docs/model.md for the mapping onto the paper).

    motion encoder (token at the end, positional embeddings, 4 pre-norm layers)  -> H
    history agent-lane (1 layer, lanes within 50 m)                              -> H^L
    history agent-agent (3 layers, agents within 50 m)                           -> H~
    multi-head projection (one MLP per mode)                                     -> F^m
    future agent-lane (1 layer, lanes in the 100 m future region)                -> F^m
    GRU_1 (h0 = H, input F^m repeated Z times)                                   -> F^{m,z}
    future agent-agent: AV-frame projection, affinity, top-k, 3 layers           -> F~^{m,z}
    temporal attention over the Z zones (4 layers)                               -> F~^{m,z}
    GRU_2 (h0 = F^m, input F~^{m,z} repeated T/Z times)                          -> F~^{m,t}
    Laplace head (loc, ELU+1+eps scale) and endpoint-error confidence d^m        -> outputs

Per-agent work (encoder, lanes, decoder, head) runs on the *real* agents only, flattened to
[A, ...] rows, so padding costs nothing there; agent-agent interaction runs on dense padded
[B, N] scenes with masks (padded agents are never keys and never change).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fimp.data.features import LANE_ATTR_CARDINALITY, Batch
from fimp.data.geometry import agent_neighbours, lane_neighbours, lanes_in_agent_frames, relative_poses
from fimp.model.config import FIMPConfig
from fimp.model.layers import MLP, CrossAttentionBlock, MultiMLP, PairAttentionBlock, SelfAttentionBlock

__all__ = ["FIMP", "FIMPOutput", "pairwise_affinity", "select_topk", "candidate_mask", "zone_gru"]

_LANE_IN = 4 + sum(LANE_ATTR_CARDINALITY)  # start (2), end - start (2), one-hot attributes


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


def _to_dense(flat: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Scatter rows of real agents [A, ...] into padded slots [B, N, ...] (zeros elsewhere)."""
    out = flat.new_zeros(*mask.shape, *flat.shape[1:])
    out[mask] = flat
    return out


def _pair_geometry(pos: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """[B, N, N, 4]: [p_ij, cos th_ij, sin th_ij], pose of j in the frame of i."""
    p, th = relative_poses(pos, heading)
    return torch.cat([p, torch.cos(th)[..., None], torch.sin(th)[..., None]], -1)


def pairwise_affinity(fa: torch.Tensor) -> torch.Tensor:
    """A_ij = -|f_i - f_j|^2 = 2 f_i.f_j - |f_i|^2 - |f_j|^2 for fa [..., N, C] -> [..., N, N].

    One batched matrix product instead of a [..., N, N, C] difference tensor (paper appendix).
    """
    sq = (fa * fa).sum(-1)
    return 2.0 * (fa @ fa.transpose(-1, -2)) - sq[..., :, None] - sq[..., None, :]


def candidate_mask(agent_mask: torch.Tensor) -> torch.Tensor:
    """bool [B, N, N]: j may be a future partner of i (both real agents of the scene, j != i)."""
    n = agent_mask.shape[1]
    eye = torch.eye(n, dtype=torch.bool, device=agent_mask.device)
    return agent_mask[:, :, None] & agent_mask[:, None, :] & ~eye


def select_topk(score: torch.Tensor, allowed: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep, for every row i, the (at most) k allowed columns j with the highest score.

    Args:
        score: [..., N, N]; allowed: bool, broadcastable to score.
    Returns:
        mask (bool, shape of score) and index [..., N, min(k, N)] long with -1 where fewer
        than k candidates exist.
    """
    n = score.shape[-1]
    k = min(k, n)
    val, idx = score.masked_fill(~allowed, float("-inf")).topk(k, dim=-1)
    sel = torch.isfinite(val)
    mask = torch.zeros(score.shape, dtype=torch.bool, device=score.device).scatter(-1, idx, sel)
    return mask, idx.masked_fill(~sel, -1)


def zone_gru(gru: nn.GRU, inputs: torch.Tensor, h0: torch.Tensor, repeat: int) -> torch.Tensor:
    """Run a 1-layer GRU over ``inputs`` [R, S, C], each step repeated ``repeat`` times.

    Equals ``gru(inputs.repeat_interleave(repeat, 1), h0[None])[0]`` ([R, S * repeat, C]). Without
    autograd the input projection is computed once per distinct input (S instead of
    S * repeat times) in a plain loop, which is faster on CPU; with autograd ``nn.GRU`` itself
    runs (its fused backward is the faster one).
    """
    if torch.is_grad_enabled() or gru.num_layers != 1 or gru.bidirectional or not gru.batch_first:
        seq = inputs.repeat_interleave(repeat, dim=1) if repeat > 1 else inputs
        return gru(seq, h0[None].contiguous())[0]
    gi = F.linear(inputs, gru.weight_ih_l0, gru.bias_ih_l0)  # [R, S, 3C]
    w_hh, b_hh = gru.weight_hh_l0, gru.bias_hh_l0
    h = h0
    out = []
    for s in range(inputs.shape[1]):
        i_r, i_z, i_n = gi[:, s].chunk(3, -1)
        for _ in range(repeat):
            h_r, h_z, h_n = F.linear(h, w_hh, b_hh).chunk(3, -1)
            r = torch.sigmoid(i_r + h_r)
            z = torch.sigmoid(i_z + h_z)
            n = torch.tanh(i_n + r * h_n)
            h = n + z * (h - n)
            out.append(h)
    return torch.stack(out, 1)


class MotionEncoder(nn.Module):
    """Eqs. 4-6: per-step MLP, learnable token at the END, positional embeddings, 4 layers."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.embed = MLP(2, c)
        self.token = nn.Parameter(torch.randn(c) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.num_history + 1, c) * 0.02)
        self.type_embed = nn.Embedding(cfg.num_agent_types, c) if cfg.agent_type_embedding else None
        self.layers = nn.ModuleList(
            SelfAttentionBlock(c, cfg.heads, cfg.ffn_ratio, cfg.dropout) for _ in range(cfg.encoder_layers)
        )
        self.norm = nn.LayerNorm(c)

    def forward(self, disp: torch.Tensor, mask: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        a = disp.shape[0]
        x = self.embed(disp)  # [A, T_h, C]
        tok = self.token.expand(a, 1, -1)
        if self.type_embed is not None:
            tok = tok + self.type_embed(agent_type)[:, None]
        x = torch.cat([x, tok], 1)
        key_mask = torch.cat([mask, mask.new_ones(a, 1)], 1)  # the token is always attendable
        for layer in self.layers:
            x = layer(x, key_mask, self.pos)
        return self.norm(x[:, -1])


class TemporalAttention(nn.Module):
    """Temporal attention over the Z zone features (motion-encoder shape, no token)."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.pos = nn.Parameter(torch.randn(cfg.num_zones, c) * 0.02)
        self.layers = nn.ModuleList(
            SelfAttentionBlock(c, cfg.heads, cfg.ffn_ratio, cfg.dropout) for _ in range(cfg.temporal_layers)
        )
        self.norm = nn.LayerNorm(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, None, self.pos)
        return self.norm(x)


class LaneEncoder(nn.Module):
    """Eq. 7: L_iw = MLP([l_start, l_end - l_start, attr]) in agent frame i, gathered per agent.

    Each agent gets only the lanes of its regions, padded to the largest count in the batch, so
    the cost is sum over agents of (lanes in region), not N x L. The history and future regions
    share one gathered set (the history region is a subset of the future one by default); each
    attention gets its own mask over it.
    """

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        self.mlp = MLP(_LANE_IN, cfg.hidden)
        self.register_buffer("attr_offset", torch.tensor([0, *torch.tensor(LANE_ATTR_CARDINALITY).cumsum(0)[:-1].tolist()]), persistent=False)

    def onehot(self, lane_attr: torch.Tensor) -> torch.Tensor:
        """[..., 4] categories -> [..., sum(card)] one-hot (float)."""
        idx = lane_attr + self.attr_offset
        out = lane_attr.new_zeros(*lane_attr.shape[:-1], sum(LANE_ATTR_CARDINALITY), dtype=torch.float32)
        return out.scatter_(-1, idx, 1.0)

    def forward(
        self,
        start: torch.Tensor,
        vec: torch.Tensor,
        attr: torch.Tensor,
        lane_ok: torch.Tensor,
        regions: list[tuple[float, float]],
    ) -> tuple[torch.Tensor, list[torch.Tensor]] | None:
        """Gather, per agent, the lanes of the union of ``regions`` and embed them once.

        Args:
            start, vec: [A, L, 2] lane start and direction in each agent's frame.
            attr: [A, L, S] one-hot lane attributes (a view of the scene's lanes).
            lane_ok: [A, L] real lanes of the agent's scene.
            regions: (radius, forward shift) per consumer (history / future region).
        Returns:
            hidden lane features [A, K, C] (before the MLP's last Linear, see ``out_proj``)
            and one mask [A, K] per region, or None when no agent has any lane.
        """
        a = start.shape[0]
        ones = lane_ok.new_ones(a, 1)
        near = [lane_neighbours(start[:, None], vec[:, None], ones, lane_ok, r, sh)[:, 0] for r, sh in regions]
        union = near[0]
        for m in near[1:]:
            union = union | m
        k = int(union.sum(-1).max()) if a else 0
        if k == 0:
            return None
        idx = torch.sort(union.to(torch.uint8), dim=-1, descending=True, stable=True).indices[:, :k]
        rows = torch.arange(a, device=start.device)[:, None]
        feats = torch.cat([start[rows, idx], vec[rows, idx], attr[rows, idx]], -1)
        # the last Linear of the MLP is folded into each attention's K/V projection
        return self.mlp.net[:-1](feats), [m[rows, idx] for m in near]

    @property
    def out_proj(self) -> nn.Linear:
        """The last Linear of the lane MLP (applied inside the attention blocks)."""
        return self.mlp.net[-1]


class FIMP(nn.Module):
    """Future Interaction Modeling for multi-agent motion Prediction. See the module docstring."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c, blk = cfg.hidden, (cfg.heads, cfg.ffn_ratio, cfg.dropout)
        self.encoder = MotionEncoder(cfg)
        if cfg.history_agent_lane or cfg.future_agent_lane:
            self.lane_encoder = LaneEncoder(cfg)
        if cfg.history_agent_lane:
            self.history_lane = nn.ModuleList(CrossAttentionBlock(c, *blk) for _ in range(cfg.history_lane_layers))
        if cfg.history_agent_agent:
            self.history_agent = nn.ModuleList(PairAttentionBlock(c, *blk) for _ in range(cfg.history_agent_layers))
        self.projection = MultiMLP(cfg.num_modes, c)
        if cfg.future_agent_lane:
            self.future_lane = nn.ModuleList(CrossAttentionBlock(c, *blk) for _ in range(cfg.future_lane_layers))
        self.gru1 = nn.GRU(c, c, batch_first=True)
        if cfg.uses_future_agent_agent:
            if cfg.matching == "affinity":
                # Eq. 12: F_alpha_i = MLP(F_i) + MLP([p_alpha_i, cos, sin])
                self.affinity_feat = MLP(c, c)
                self.affinity_pose = MLP(4, c)
                if cfg.affinity_bias:
                    # learned temperature of the affinity logit bias, starts at 1/sqrt(C)
                    self.affinity_log_scale = nn.Parameter(torch.tensor(-0.5 * math.log(c)))
            self.future_agent = nn.ModuleList(PairAttentionBlock(c, *blk) for _ in range(cfg.future_agent_layers))
        self.temporal = TemporalAttention(cfg)
        self.gru2 = nn.GRU(c, c, batch_first=True)
        # hidden width C: MLP(c, 4) would squeeze through LayerNorm(4) (loc stuck near 1 m) and
        # MLP(c, 1) through LayerNorm(1), whose output is always 0 (confidence independent of input)
        self.head = MLP(c, 4, c)  # loc (2), scale (2)
        self.confidence = MLP(c, 1, c)

    # ------------------------------------------------------------------ helpers
    def _check(self, batch: Batch) -> None:
        cfg = self.cfg
        if batch.num_history != cfg.num_history or batch.num_future != cfg.num_future:
            raise ValueError(
                f"batch has {batch.num_history} history / {batch.num_future} future steps but the model "
                f"was configured for {cfg.num_history} / {cfg.num_future} (scenes {batch.scene_id[:3]}...)"
            )

    def _match(
        self, fz: torch.Tensor, batch: Batch
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        """Future partners of every agent for the configured matching strategy.

        Args:
            fz: dense zone features [B, G, N, C] (G = M * Z).
        Returns:
            mask [B, G|1, N, N] (i attends to j), logit bias [B, G, N, N] or None,
            top-k index [B, G|1, N, k] (-1 = none) or None, affinity [B, G, N, N] or None.
        """
        cfg = self.cfg
        am = batch.agent_mask
        allowed = candidate_mask(am)
        k = min(cfg.top_k, max(am.shape[1] - 1, 1))  # i itself is never a candidate
        if cfg.matching == "radius":
            return agent_neighbours(batch.pos, am, cfg.match_radius)[:, None], None, None, None
        if cfg.matching == "nearest":
            score = -torch.cdist(batch.pos.float(), batch.pos.float())[:, None]  # [B, 1, N, N]
            mask, idx = select_topk(score, allowed[:, None], k)
            return mask, None, idx, None
        # Eq. 12, with the AV-frame pose of agent i taken relative to the reference agent alpha:
        # exactly batch.pos/heading in the scene frame, and invariant to any Batch-level SE(2)
        ref = batch.ref_index.clamp_min(0)
        p, th = relative_poses(batch.pos, batch.heading)
        rows = torch.arange(am.shape[0], device=am.device)
        pa = torch.cat([p[rows, ref], torch.cos(th[rows, ref])[..., None], torch.sin(th[rows, ref])[..., None]], -1)
        fa = self.affinity_feat(fz) + self.affinity_pose(pa)[:, None]  # [B, G, N, C]
        aff = pairwise_affinity(fa)
        mask, idx = select_topk(aff, allowed[:, None], k)
        bias = aff * self.affinity_log_scale.exp() if cfg.affinity_bias else None
        return mask, bias, idx, aff

    # ------------------------------------------------------------------ forward
    def forward(self, batch: Batch) -> FIMPOutput:
        cfg = self.cfg
        self._check(batch)
        am = batch.agent_mask
        b, n = am.shape
        m, z, t, c = cfg.num_modes, cfg.num_zones, cfg.num_future, cfg.hidden
        bi = am.nonzero(as_tuple=True)[0]  # scene of every real agent
        a = int(bi.shape[0])

        # 1. motion encoder -> history feature H [A, C]
        h = self.encoder(batch.hist_disp[am], batch.hist_mask[am], batch.agent_type[am])

        # lane geometry in every real agent's frame [A, L, 2]
        if cfg.history_agent_lane or cfg.future_agent_lane:
            start, vec = lanes_in_agent_frames(
                batch.pos[am][:, None], batch.heading[am][:, None], batch.lane_start[bi], batch.lane_end[bi]
            )
            start, vec = start[:, 0], vec[:, 0]
            attr = self.lane_encoder.onehot(batch.lane_attr)[bi]
            lane_ok = batch.lane_mask[bi]

        # lanes of the history and future regions, gathered and embedded once (Eq. 7)
        lanes = lane_masks = None
        if cfg.history_agent_lane or cfg.future_agent_lane:
            regions = []
            if cfg.history_agent_lane:
                regions.append((cfg.lane_radius, 0.0))
            if cfg.future_agent_lane:
                regions.append((cfg.future_lane_radius, cfg.future_lane_shift))
            got = self.lane_encoder(start, vec, attr, lane_ok, regions)
            if got is not None:
                lanes, lane_masks = got

        # 2. history agent-lane -> H^L
        x = h
        if cfg.history_agent_lane and lanes is not None:
            xq = x[:, None]
            for layer in self.history_lane:
                xq = layer(xq, lanes, lane_masks[0], self.lane_encoder.out_proj)
            x = xq[:, 0]

        # 3. history agent-agent -> H~ (dense scenes)
        geom = _pair_geometry(batch.pos, batch.heading)  # [B, N, N, 4]
        if cfg.history_agent_agent:
            nbr = agent_neighbours(batch.pos, am, cfg.agent_radius)[:, None]  # [B, 1, N, N]
            xd = _to_dense(x, am)[:, None]
            for layer in self.history_agent:
                xd = layer(xd, geom, nbr)
            x = xd[:, 0][am]

        # 4. multi-head projection -> F^m [A, M, C]
        fm = self.projection(x)

        # 5. future agent-lane over the future region
        if cfg.future_agent_lane and lanes is not None:
            for layer in self.future_lane:
                fm = layer(fm, lanes, lane_masks[-1], self.lane_encoder.out_proj)

        # 6. GRU_1: h0 = H, input F^m repeated Z times -> F^{m,z} [A, M, Z, C]
        fm_rows = fm.reshape(a * m, c)
        h0 = h[:, None].expand(a, m, c).reshape(a * m, c)
        fz = zone_gru(self.gru1, fm_rows[:, None], h0, z)

        # 7. future agent-agent interaction per (m, z), dense scenes [B, M*Z, N, C]
        topk_index = match_mask = affinity = None
        if cfg.uses_future_agent_agent:
            fd = _to_dense(fz.reshape(a, m * z, c), am).transpose(1, 2).contiguous()
            mask, bias, idx, aff = self._match(fd, batch)
            for layer in self.future_agent:
                fd = layer(fd, geom, mask, bias)
            fz = fd.transpose(1, 2)[am].reshape(a * m, z, c)
            match_mask = mask.reshape(b, -1, 1, n, n).expand(b, m, z, n, n) if mask.shape[1] == 1 else mask.reshape(b, m, z, n, n)
            if aff is not None:
                affinity = aff.reshape(b, m, z, n, n)
            if idx is not None:
                kk = idx.shape[-1]
                topk_index = idx.reshape(b, -1, 1, n, kk).expand(b, m, z, n, kk) if idx.shape[1] == 1 else idx.reshape(b, m, z, n, kk)

        # 8. temporal attention over zones, 9. GRU_2 (h0 = F^m, input F~^{m,z} repeated T/Z times)
        fz = self.temporal(fz)
        ft = zone_gru(self.gru2, fz, fm_rows, cfg.steps_per_zone)  # [A*M, T, C]

        # 10. Laplace head and confidence
        out = self.head(ft)
        loc = out[..., :2].reshape(a, m, t, 2)
        if cfg.loc_parametrization == "delta":
            loc = loc.cumsum(dim=2)
        scale = (F.elu(out[..., 2:]) + 1.0 + cfg.min_scale).reshape(a, m, t, 2)
        d = F.softplus(self.confidence(ft[:, -1])).reshape(a, m)

        loc_d = _to_dense(loc, am)
        scale_d = _to_dense(scale - 1.0, am) + 1.0
        d_d = _to_dense(d, am)
        return FIMPOutput(
            loc=loc_d,
            scale=scale_d,
            pred_error=d_d,
            prob=torch.softmax(-d_d, dim=-1),
            topk_index=topk_index,
            match_mask=match_mask,
            affinity=affinity,
        )

    def loss(self, out: FIMPOutput, batch: Batch) -> dict[str, torch.Tensor]:
        """WTA Laplace NLL + smooth-L1 endpoint-error loss (+ the optional auxiliary affinity loss);
        see :func:`fimp.model.loss.fimp_loss`."""
        from fimp.model.loss import fimp_loss

        cfg = self.cfg
        return fimp_loss(
            out,
            batch,
            reg_weight=cfg.reg_weight,
            cls_weight=cfg.cls_weight,
            aux_weight=cfg.affinity_aux_weight,
            aux_temperature=cfg.affinity_aux_temperature,
            affinity_scale=1.0 / math.sqrt(cfg.hidden),
        )
