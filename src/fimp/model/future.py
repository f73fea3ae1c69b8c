"""The future decoder (paper Fig. 2, right): from H~ to the step features F~^{m,t}.

    multi-head projection (Eq. 11, one MLP per mode)                      -> F^m
    future agent-lane (lanes in the future region)                        -> F^m
    GRU_1 (h0 = H, input F^m repeated Z times)                            -> F^{m,z}
    future agent-agent: matching (Eq. 12, affinity + top-k), Eq. 13       -> F~^{m,z}
    temporal attention over the Z zones                                   -> F~^{m,z}
    GRU_2 (h0 = F^m, input F~^{m,z} repeated T/Z times)                   -> F~^{m,t}
"""

from __future__ import annotations

import functools

import torch
from torch import nn

from fimp.data.features import Batch
from fimp.model.config import FIMPConfig
from fimp.model.history import to_dense
from fimp.model.lanes import LaneSet
from fimp.model.layers import (
    CrossAttentionBlock,
    LayerNorm,
    MultiMLP,
    PairAttentionBlock,
    SelfAttentionBlock,
    _folded,
    _kernel_chunks,
    _kernel_fn,
    _off,
    _run_chunks,
    _use_kernel,
)
from fimp.model.linear import BLOCKS, bucket_rows, linear, onednn_product, use_onednn
from fimp.model.matching import FutureMatching, Matches, partner_list

__all__ = ["FutureDecoder", "TemporalAttention", "zone_gru"]


def zone_gru(gru: nn.GRU, inputs: torch.Tensor, h0: torch.Tensor, repeat: int, fast: bool = False) -> torch.Tensor:
    """Run a 1-layer GRU over ``inputs`` [R, S, C], each step repeated ``repeat`` times.

    Equals ``gru(inputs.repeat_interleave(repeat, 1), h0[None])[0]`` ([R, S * repeat, C]), which
    is what runs by default. ``fast``: the input projection is computed once per distinct input
    (S instead of S * repeat times) in a plain loop, which is faster on CPU, with and without
    autograd (on CPU ``nn.GRU`` is a composite of the same per-step ops under autograd, plus the
    repeated input projection and its backward: measured at C = 64 on 1 302 rows, GRU_2 fwd + bwd
    ~145 -> ~97 ms, GRU_1 ~24 -> ~16 ms).
    """
    if not fast or gru.num_layers != 1 or gru.bidirectional or not gru.batch_first:
        seq = inputs.repeat_interleave(repeat, dim=1) if repeat > 1 else inputs
        return gru(seq, h0[None].contiguous())[0]
    return _zone_gru_loop(gru, inputs, h0, repeat)


def _zone_gru_loop(gru: nn.GRU, inputs: torch.Tensor, h0: torch.Tensor, repeat: int) -> torch.Tensor:
    """:func:`zone_gru` as a plain loop, the input projection once per distinct input."""
    if not torch.is_grad_enabled() and not torch.jit.is_tracing():
        return _zone_gru_loop_nograd(gru, inputs, h0, repeat)
    gi = linear(inputs, gru.weight_ih_l0, gru.bias_ih_l0)  # [R, S, 3C]
    w_hh, b_hh = gru.weight_hh_l0, gru.bias_hh_l0
    if (_use_kernel("gru", gi) and not torch.is_autocast_enabled("cpu")
            and h0.dtype == w_hh.dtype == b_hh.dtype == gi.dtype):
        return _GRUKernel.apply(gi, h0, w_hh, b_hh, repeat)
    h = h0.to(gi.dtype)  # under autocast the projections are bf16 / fp16: one dtype for the state
    out = []
    c = h0.shape[-1]
    # one unbind, not a select per zone: each select's backward zero-fills a whole [R, S, 3C] gradient
    for zone in gi.unbind(1):
        i_rz, i_n = zone.split([2 * c, c], -1)
        for _ in range(repeat):
            h_rz, h_n = linear(h, w_hh, b_hh).split([2 * c, c], -1)
            r, z = torch.sigmoid(i_rz + h_rz).chunk(2, -1)  # r and z gates in one op each
            n = torch.tanh(torch.addcmul(i_n, r, h_n))
            h = torch.lerp(n, h, z)  # n + z * (h - n)
            out.append(h)
    return torch.stack(out, 1)


class _GRUKernel(torch.autograd.Function):
    """:func:`_zone_gru_loop` from the input projections ``gi`` [R, S, 3C] on, with the gate maths
    of every step in the C kernel ``fimp/model/kernels/gru.c`` (forward and backward) and the
    hidden-state matmuls in PyTorch: the same function as one autograd node for the sequence
    instead of about ten per step (whose gradient splits, stack and elementwise passes cost more
    than the matmuls on CPU). Keeps the gates [R, 4C] of every step for the backward."""

    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh, repeat):  # type: ignore[override]
        r, s, c3 = gi.shape
        c, steps = c3 // 3, s * repeat
        gi, h0 = gi.contiguous(), h0.contiguous()
        out, gh = gi.new_empty(r, steps, c), gi.new_empty(r, c3)
        # the gates per step: one [T, R, 4C] block would pass glibc's largest mmap threshold (32 MB)
        # at a few thousand rows and be mapped and faulted in anew on every call
        save = [gi.new_empty(r, 4 * c) for _ in range(steps)]
        fwd, chunks, w_t = _kernel_fn("gru", "fimp_gru_forward", gi.dtype), _kernel_chunks(r), w_hh.t()
        # the hidden-state product on oneDNN (fimp.model.linear): the state copied into a zero-padded
        # block of a fixed row count, the gates read from the first r rows of the product
        dnn = use_onednn(gi, w_hh, b_hh) and r >= BLOCKS[-1]
        if dnn:
            h_pad, w_c = gi.new_zeros(bucket_rows(r), c), w_hh.contiguous()

        def gates(r0: int, r1: int, zone, gh, hp, hp_stride: int, ht, st) -> int:
            return fwd(_off(zone, r0, s * c3), s * c3, _off(gh, r0, c3), _off(hp, r0, hp_stride), hp_stride, r1 - r0, c,
                       _off(ht, r0, steps * c), steps * c, _off(st, r0, 4 * c))

        hp, hp_stride = h0, c  # the previous state: h0, then a strided column of out
        for t in range(steps):
            if dnn:
                h_pad[:r].copy_(h0 if t == 0 else out[:, t - 1])
                gh = onednn_product(h_pad, w_c, b_hh)
            else:
                torch.addmm(b_hh, hp, w_t, out=gh)
            _run_chunks(functools.partial(gates, zone=gi[:, t // repeat], gh=gh, hp=hp, hp_stride=hp_stride, ht=out[:, t],
                                          st=save[t]), chunks)
            hp, hp_stride = out[:, t], steps * c
        ctx.save_for_backward(h0, w_hh, out)
        ctx.repeat, ctx.gates, ctx.dnn = repeat, save, dnn
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        (h0, w_hh, out), save = ctx.saved_tensors, ctx.gates
        r, steps, c = out.shape
        repeat = ctx.repeat
        s = steps // repeat
        g = g.contiguous()
        d_gi, carry = g.new_empty(r, s, 3 * c), g.new_zeros(r, c)
        # with oneDNN the gate gradients live in a zero-padded block (rows past r stay 0)
        dgh = g.new_zeros(bucket_rows(r), 3 * c) if ctx.dnn else g.new_empty(r, 3 * c)
        w_t = w_hh.t().contiguous() if ctx.dnn else None
        d_w, d_b = torch.zeros_like(w_hh), g.new_zeros(3 * c)
        bwd, chunks = _kernel_fn("gru", "fimp_gru_backward", g.dtype), _kernel_chunks(r)

        def gates(r0: int, r1: int, gt, st, hp, hp_stride: int, zone, add: int) -> int:
            return bwd(_off(gt, r0, steps * c), steps * c, _off(carry, r0, c), _off(st, r0, 4 * c), _off(hp, r0, hp_stride),
                       hp_stride, r1 - r0, c, _off(dgh, r0, 3 * c), _off(zone, r0, s * 3 * c), s * 3 * c, add)

        for t in reversed(range(steps)):
            hp, hp_stride = (h0, c) if t == 0 else (out[:, t - 1], steps * c)
            # a zone's last step comes first: it writes the zone's input gradient, the others add
            _run_chunks(functools.partial(gates, gt=g[:, t], st=save[t], hp=hp, hp_stride=hp_stride,
                                          zone=d_gi[:, t // repeat], add=int(t % repeat != repeat - 1)), chunks)
            d_w.addmm_(dgh[:r].t(), hp)
            d_b += dgh[:r].sum(0)
            if ctx.dnn:  # the gradient into the previous state
                carry.add_(onednn_product(dgh, w_t)[:r])
            else:
                carry.addmm_(dgh, w_hh)
        return d_gi, carry, d_w, d_b, None


def _zone_gru_loop_nograd(gru: nn.GRU, inputs: torch.Tensor, h0: torch.Tensor, repeat: int) -> torch.Tensor:
    """:func:`_zone_gru_loop` without autograd, the new-gate ``tanh`` as ``2 sigmoid(2a) - 1``.

    On CPU ``tanh`` costs about three times a ``sigmoid`` per element (measured ~0.10 vs ~0.03 ms
    on [180, 128]). The doubled pre-activation ``2a = 2 i_n + r * (2 h_n)`` comes from the n-gate
    rows of the projections scaled by 2, which is exact in floating point; only ``2 s - 1``
    rounds differently from ``tanh`` (~1e-7 absolute). Per step one ``addmm`` onto the zone's
    constant ``[i_rz + b_rz, b_n]`` and six more ops (the per-op overhead dominates small batches).
    GRU_2 at 30 agents: ~16.2 -> ~14 CPU ms; at 1 agent ~2.7 -> ~1.8 ms.
    """
    c = h0.shape[-1]

    def scaled():  # the n-gate rows doubled, once per set of weights (the fast path's fold cache)
        scale = torch.ones(3 * c, dtype=gru.weight_hh_l0.dtype, device=gru.weight_hh_l0.device)
        scale[2 * c:] = 2.0
        return ((gru.weight_hh_l0 * scale[:, None]).t(), gru.bias_hh_l0 * scale,
                gru.weight_ih_l0 * scale[:, None], gru.bias_ih_l0 * scale)

    params = (gru.weight_hh_l0, gru.bias_hh_l0, gru.weight_ih_l0, gru.bias_ih_l0)
    w_t, b_hh, w_ih, b_ih = _folded(gru, "zone_gru_x2", params, scaled)
    gi = linear(inputs, w_ih, b_ih)  # [R, S, 3C], n part doubled
    base = torch.cat([gi[..., :2 * c] + b_hh[:2 * c], b_hh[2 * c:].expand(*gi.shape[:-1], c)], -1)
    minus_one, two = inputs.new_full((), -1.0), inputs.new_full((), 2.0)
    h = h0.to(gi.dtype)  # under autocast (mixed-precision validation) the projections are bf16 / fp16
    out = []
    for s in range(inputs.shape[1]):
        const, i_n = base[:, s], gi[:, s, 2 * c:]
        for _ in range(repeat):
            pre = torch.addmm(const, h, w_t)  # [h_rz + i_rz + b_rz, h_n + b_n]
            r, z = pre[:, :2 * c].sigmoid_().chunk(2, -1)
            sig = torch.addcmul(i_n, r, pre[:, 2 * c:]).sigmoid_()
            h = torch.lerp(torch.addcmul(minus_one, sig, two), h, z)  # n = tanh(i_n + r * h_n)
            out.append(h)
    return torch.stack(out, 1)


class TemporalAttention(nn.Module):
    """Temporal attention over the Z zone features (motion-encoder shape, no token)."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.pos = nn.Parameter(torch.randn(cfg.num_zones, c) * 0.02)
        self.layers = nn.ModuleList(
            SelfAttentionBlock(c, cfg.heads, cfg.ffn_ratio, cfg.dropout) for _ in range(cfg.temporal_layers)
        )
        self.norm = LayerNorm(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x [R, Z, C]. Returns [R, Z, C]."""
        for layer in self.layers:
            x = layer(x, None, self.pos)
        return self.norm(x)


class FutureDecoder(nn.Module):
    """Multi-head projection, future agent-lane, GRU_1, future agent-agent with matching,
    temporal attention and GRU_2 (module docstring). Switched-off modules do not exist."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c, blk = cfg.hidden, (cfg.heads, cfg.ffn_ratio, cfg.dropout)
        self.fast = False
        self.num_modes, self.num_zones, self.steps_per_zone = cfg.num_modes, cfg.num_zones, cfg.steps_per_zone
        self.hidden, self.heads = c, cfg.heads
        self.projection = MultiMLP(cfg.num_modes, c)
        if cfg.future_agent_lane:
            lane_bias = (cfg.lane_distance_bias, cfg.lane_distance_scale)
            self.lane = nn.ModuleList(CrossAttentionBlock(c, *blk, *lane_bias) for _ in range(cfg.future_lane_layers))
        self.gru1 = nn.GRU(c, c, batch_first=True)
        if cfg.uses_future_agent_agent:
            self.matching = FutureMatching(cfg)
            self.agent = nn.ModuleList(PairAttentionBlock(c, *blk) for _ in range(cfg.future_agent_layers))
        self.temporal = TemporalAttention(cfg)
        self.gru2 = nn.GRU(c, c, batch_first=True)

    def _listed(self, agents: int, k: int, dense_shape: torch.Size) -> bool:
        """Future agent-agent over partner lists (True) or dense [N, N] logits (False); same function.

        Under autograd always lists. Without it, per group the dense block touches B * N * N * heads
        logits and the lists A * k * C gathered key / value channels (both measured at about the same
        cost per element on a 1-thread CPU), so lists win once N > k * C / heads (160 agents at
        C = 128, k = 10) and grow linearly in the agents. Export traces the dense block (its shapes
        stay dynamic).
        """
        if torch.jit.is_tracing():
            return False
        if torch.is_grad_enabled():
            return True
        b, n = dense_shape
        return agents * k * self.hidden <= b * n * n * self.heads

    def forward(
        self, h: torch.Tensor, x: torch.Tensor, batch: Batch, lanes: LaneSet | None, pair_pose: torch.Tensor
    ) -> tuple[torch.Tensor, Matches | None]:
        """Args: H and H~ [A, C] of the real agents, their lanes, pair_pose [B, N, N, 4].

        Returns the step features F~^{m,t} [A, M, T, C] and the future partners (None when
        future agent-agent interaction is off).
        """
        am = batch.agent_mask
        a, c = x.shape
        m, z = self.num_modes, self.num_zones
        fm = self.projection(x)  # F^m [A, M, C]
        if hasattr(self, "lane") and lanes is not None:
            for layer in self.lane:
                fm = layer(fm, lanes=lanes, region="future")
        fm_rows = fm.reshape(a * m, c)
        h0 = h[:, None].expand(a, m, c).reshape(a * m, c)
        fz = zone_gru(self.gru1, fm_rows[:, None], h0, z, self.fast)  # F^{m,z} [A*M, Z, C]
        matches = None
        if hasattr(self, "agent"):
            matches = self.matching(fz.reshape(a, m * z, c), batch)
            if self.fast and matches.index is not None and self._listed(a, matches.index.shape[-1], am.shape):
                # the same interaction over the k listed partners of every (agent, group) row: no
                # padded slot and no [N, N] logits (whose backward copies dominate a CPU training step)
                partners = partner_list(matches, am, m * z)
                rows = fz.reshape(a * m * z, c)
                for layer in self.agent:
                    rows = layer(rows, pair_pose, partners=partners)
                fz = rows.reshape(a * m, z, c)
            else:
                # every (m, z) group interacts separately: dense scenes [B, M*Z, N, C]
                fd = to_dense(fz.reshape(a, m * z, c), am).transpose(1, 2).contiguous()
                for layer in self.agent:
                    fd = layer(fd, pair_pose, matches.mask, matches.bias)
                fz = fd.transpose(1, 2)[am].reshape(a * m, z, c)
        fz = self.temporal(fz)
        ft = zone_gru(self.gru2, fz, fm_rows, self.steps_per_zone, self.fast)  # F~^{m,t} [A*M, T, C]
        return ft.reshape(a, m, -1, c), matches
