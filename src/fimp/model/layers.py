"""Building blocks of FIMP: MLPs and pre-norm attention blocks over dense padded key sets.

Every attention block is a residual pre-norm block (LN -> attention -> residual; LN -> MLP ->
residual), the shape of the paper's Eqs. 5-6. Key sets are dense padded tensors with a boolean
mask; a query whose key set is empty keeps its input unchanged (the whole block update is
zeroed), so no softmax over an empty set can produce NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from fimp.model.linear import Linear, feed_forward, linear

__all__ = [
    "Dropout",
    "MLP",
    "MultiMLP",
    "FeedForward",
    "SelfAttentionBlock",
    "CrossAttentionBlock",
    "PairAttentionBlock",
    "PartnerList",
]


class Dropout(nn.Module):
    """Dropout with probability ``p``; on CPU in the fast path the mask comes from random words.

    ``torch.nn.Dropout`` draws one Bernoulli sample per element, which on CPU costs several
    times the matmul it follows. With ``fast`` set (see :meth:`fimp.model.FIMP.set_fast_path`)
    the keep-mask on CPU is ``r >= round(p * 2**31)`` over uniform 31-bit integers (two per
    64-bit random number), so the drop probability equals ``p`` to within 2**-32 (float32 cannot
    tell the difference) and kept values are scaled by 1 / (1 - p); where the C kernel
    ``fimp/model/kernels/dropout.c`` builds, it draws the mask and writes the output in one pass
    (:class:`_DropoutKernel`, ``p`` to within 2**-33). Elsewhere ``F.dropout``.
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)
        self.fast = False
        self.threshold = int(round(self.p * 2**31))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if not self.fast or x.device.type != "cpu":
            return F.dropout(x, self.p, True)
        if _use_kernel("dropout", x) and not torch.is_autocast_enabled("cpu"):
            return _DropoutKernel.apply(x, self.p)
        n = x.numel()
        words = torch.empty((n + 1) // 2, dtype=torch.int64).random_()  # 63 random bits each
        # low 32 bits and high 31 bits; clearing bit 31 of both leaves two uniform 31-bit integers
        rnd = words.view(torch.int32)[:n].view(x.shape).bitwise_and_(0x7FFFFFFF)
        scale = 2.0**31 / (2**31 - self.threshold)
        return x * (rnd >= self.threshold).to(x.dtype).mul_(scale)

    def residual(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``x + self(z)``: a residual branch ``z`` added to its input ``x``; where the dropout kernel
        runs, the add is in its pass (:class:`_DropoutResidual`: the same mask and values)."""
        if (self.training and self.p != 0.0 and self.fast and x.shape == z.shape and x.dtype == z.dtype
                and _use_kernel("dropout", z) and x.device == z.device and not torch.is_autocast_enabled("cpu")):
            return _DropoutResidual.apply(x, z, self.p)
        return x + self(z)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def _dropout_kernel_forward(ctx, z: torch.Tensor, res: torch.Tensor | None, p: float) -> torch.Tensor:
    """``dropout(z)`` (``res + dropout(z)`` with a residual ``res``) by ``dropout.c``; keeps the mask in ``ctx``."""
    threshold = int(round(p * 2**32))
    scale = 2.0**32 / (2**32 - threshold)  # 1 / P(keep)
    seed = int(torch.empty((), dtype=torch.int64).random_())
    z = z.contiguous()
    res = None if res is None else res.contiguous()
    out, keep = torch.empty_like(z), torch.empty(z.shape, dtype=torch.uint8)
    fn = _kernel_fn("dropout", "fimp_dropout_forward", z.dtype)
    _run_chunks(lambda a, b: fn(_off(z, a, 1), _off(res, a, 1), _off(out, a, 1), _off(keep, a, 1), b - a, threshold, scale,
                                seed, a // 2), _element_chunks(z.numel()))
    ctx.save_for_backward(keep)
    ctx.scale = scale
    return out


def _dropout_kernel_backward(ctx, g: torch.Tensor) -> torch.Tensor:
    """The gradient of the dropped input: ``g`` masked and scaled by the forward's mask."""
    (keep,) = ctx.saved_tensors
    g = g.contiguous()
    d = torch.empty_like(g)
    fn = _kernel_fn("dropout", "fimp_dropout_backward", g.dtype)
    _run_chunks(lambda a, b: fn(_off(g, a, 1), _off(keep, a, 1), b - a, ctx.scale, _off(d, a, 1)), _element_chunks(g.numel()))
    return d


class _DropoutKernel(torch.autograd.Function):
    """:class:`Dropout` by the C kernel ``fimp/model/kernels/dropout.c``: keep ``u >= round(p * 2**32)``
    for uniform 32-bit ``u`` from a SplitMix64 stream seeded by one draw of PyTorch's generator
    (so ``torch.manual_seed`` reproduces the masks); the keep-mask is stored as bytes."""

    @staticmethod
    def forward(ctx, x, p):  # type: ignore[override]
        return _dropout_kernel_forward(ctx, x, None, p)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        return _dropout_kernel_backward(ctx, g), None


class _DropoutResidual(torch.autograd.Function):
    """``x + dropout(z)`` by the dropout kernel in one pass (:meth:`Dropout.residual`); the mask
    drawn as by :class:`_DropoutKernel` (the same seed draw, so the same mask for the same generator
    state). Gradients: ``g`` for ``x``, the masked and scaled ``g`` for ``z``."""

    @staticmethod
    def forward(ctx, x, z, p):  # type: ignore[override]
        return _dropout_kernel_forward(ctx, z, x, p)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        return g, _dropout_kernel_backward(ctx, g), None


def _on_rows(fn, x: torch.Tensor) -> torch.Tensor:
    """``fn`` (per-row layers) on ``x`` [..., C] viewed as 2-D rows [N, C], reshaped back.

    The same values; on CPU the backward of a Linear on a 3-D input copies its gradients and
    inputs into new tensors of the 3-D shape (three copies of an FFN's hidden layer), on rows it
    does not (FFN forward + backward at C = 64 on 5 970 rows, median of 30: ~32 -> ~28 ms).
    """
    if x.dim() == 2:
        return fn(x)
    y = fn(x.reshape(-1, x.shape[-1]))
    return y.view(*x.shape[:-1], y.shape[-1])


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` (same parameters and state-dict keys) that, when ``fast``, runs the C kernel
    ``fimp/model/kernels/norm.c`` where it builds (CPU, float32 / float64, one normalized
    dimension, with weight and bias; :class:`_NormKernel`): faster than PyTorch's forward and
    backward at the model's 32 or 64 channels on the dev CPUs. Same function up to float rounding."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fast = False

    def uses_kernel(self, x: torch.Tensor) -> bool:
        """Whether :meth:`forward` on ``x`` runs the C kernel (:class:`_NormKernel`)."""
        return (self.fast and self.weight is not None and self.bias is not None and len(self.normalized_shape) == 1
                and x.dtype == self.weight.dtype and _use_kernel("norm", x))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.uses_kernel(x):
            return _NormKernel.apply(x, self.weight, self.bias, self.eps, False)
        return super().forward(x)


class _NormKernel(torch.autograd.Function):
    """:class:`LayerNorm` by the C kernel ``norm.c``: rows split between torch's threads, the
    weight and bias gradients summed over the threads' partial sums.

    With ``relu`` it is ``relu(LayerNorm(x))`` in one pass (:meth:`MLP.hidden`): the backward masks
    the incoming gradient by the saved output as ``threshold_backward(g, y, 0)`` does (zero where
    ``y <= 0``). Saving ``y`` costs no memory: the unfused ReLU saves the same output for its
    backward (and the next Linear keeps it as its input)."""

    @staticmethod
    def forward(ctx, x, w, b, eps, relu):  # type: ignore[override]
        c = x.shape[-1]
        rows = x.reshape(-1, c).contiguous()
        r, w, b = rows.shape[0], w.contiguous(), b.contiguous()
        # y in x's shape (contiguous, so addressed as rows): a view would forbid the in-place ReLU after it
        y, mean, rstd = rows.new_empty(x.shape), rows.new_empty(r), rows.new_empty(r)
        fn = _kernel_fn("norm", "fimp_norm_forward", rows.dtype)
        _run_chunks(lambda r0, r1: fn(_off(rows, r0, c), w.data_ptr(), b.data_ptr(), eps, r1 - r0, c, int(relu),
                                      _off(y, r0, c), _off(mean, r0, 1), _off(rstd, r0, 1)),
                    _kernel_chunks(r, NORM_MIN_ROWS))
        ctx.save_for_backward(rows, w, mean, rstd, y if relu else None)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        rows, w, mean, rstd, y = ctx.saved_tensors
        r, c = rows.shape
        g2 = g.reshape(r, c).contiguous()
        dx = torch.empty_like(rows)
        chunks = _kernel_chunks(r, NORM_MIN_ROWS)
        parts = rows.new_empty(len(chunks), 2, c)  # per chunk: its rows' dw, db
        slot = {r0: i for i, (r0, _) in enumerate(chunks)}
        fn = _kernel_fn("norm", "fimp_norm_backward", rows.dtype)

        def run(r0: int, r1: int) -> int:
            dw = _off(parts, slot[r0], 2 * c)
            return fn(_off(g2, r0, c), _off(rows, r0, c), _off(y, r0, c), _off(mean, r0, 1), _off(rstd, r0, 1),
                      w.data_ptr(), r1 - r0, c, _off(dx, r0, c), dw, dw + c * rows.element_size())

        _run_chunks(run, chunks)
        dwb = parts.sum(0)
        return dx.view(g.shape), dwb[0], dwb[1], None, None


class MLP(nn.Module):
    """Linear -> LayerNorm -> ReLU -> Linear (the embedding MLP used everywhere).

    The hidden width defaults to ``max(d_in, d_out)``: a narrow output head (4 or 1 numbers)
    must not squeeze through a LayerNorm of that width (LayerNorm(1) outputs only zeros).
    Where the LayerNorm runs its C kernel (fast path, :meth:`LayerNorm.uses_kernel`) the ReLU is
    fused into it (:meth:`hidden`): no separate ReLU pass forward or backward, same values.
    """

    def __init__(self, d_in: int, d_out: int, d_hidden: int | None = None) -> None:
        super().__init__()
        d_hidden = d_hidden or max(d_in, d_out)
        self.net = nn.Sequential(
            Linear(d_in, d_hidden), LayerNorm(d_hidden), nn.ReLU(inplace=True), Linear(d_hidden, d_out)
        )

    def hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The hidden layer ``relu(LayerNorm(Linear(x)))`` (``self.net[:-1](x)``): where the LayerNorm
        runs its C kernel, with the ReLU in the kernel (:class:`_NormKernel` with ``relu``); else the
        three modules themselves (not fast, not CPU, autocast, tracing)."""
        h = self.net[0](x)
        norm = self.net[1]
        if norm.uses_kernel(h):
            return _NormKernel.apply(h, norm.weight, norm.bias, norm.eps, True)
        return self.net[2](norm(h))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _on_rows(lambda t: self.net[3](self.hidden(t)), x)


class MultiMLP(nn.Module):
    """M independent MLPs (one per mode, Eq. 11) evaluated in one batched einsum.

    Input [R, C] -> output [R, M, C]; same shape as ``MLP`` but with separate weights per mode.
    """

    def __init__(self, num: int, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.w1 = nn.Parameter(torch.empty(num, dim, dim))
        self.b1 = nn.Parameter(torch.zeros(num, dim))
        self.ln_w = nn.Parameter(torch.ones(num, dim))
        self.ln_b = nn.Parameter(torch.zeros(num, dim))
        self.w2 = nn.Parameter(torch.empty(num, dim, dim))
        self.b2 = nn.Parameter(torch.zeros(num, dim))
        bound = 1.0 / math.sqrt(dim)
        nn.init.uniform_(self.w1, -bound, bound)
        nn.init.uniform_(self.w2, -bound, bound)
        nn.init.uniform_(self.b1, -bound, bound)
        nn.init.uniform_(self.b2, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.einsum("rc,mcd->rmd", x, self.w1) + self.b1
        h = F.layer_norm(h, (self.dim,)) * self.ln_w + self.ln_b
        h = F.relu(h)
        return torch.einsum("rmc,mcd->rmd", h, self.w2) + self.b2


class FeedForward(nn.Module):
    """Linear -> ReLU -> Linear. Dropout is applied by the caller on the residual branch only
    (not on the wide hidden layer: on CPU the random masks cost more than the matmuls)."""

    def __init__(self, dim: int, ratio: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.net = nn.Sequential(Linear(dim, dim * ratio), nn.ReLU(inplace=True), Linear(dim * ratio, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        up, down = self.net[0], self.net[2]
        if up.fast:  # one oneDNN or MKL Function where feed_forward has one, else the three layers
            return feed_forward(x, up.weight, up.bias, down.weight, down.bias)
        return _on_rows(self.net, x)


def _head_indicator(dim: int, heads: int, like: torch.Tensor) -> torch.Tensor:
    """[dim, heads] float: 1 where channel c belongs to head h (channels split as in _split_heads)."""
    d = dim // heads
    return torch.eye(heads, dtype=like.dtype, device=like.device).repeat_interleave(d, dim=0)


def _head_sums(prod: torch.Tensor, ones: torch.Tensor) -> torch.Tensor:
    """Per-head sums of channel products ``prod`` [..., C] (heads of d = C / heads consecutive
    channels) as one matrix-vector product with ``ones`` [d, 1]: [numel / d, 1]. The same sums
    as ``prod.view(..., heads, d).sum(-1)``, about twice as fast on CPU for d = 8 (a reduction
    over a contiguous inner dimension of 8 is slow; measured 117 -> 58 us on [256, 10, 64])."""
    return prod.reshape(-1, ones.shape[0]) @ ones


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """[..., S, C] -> [..., heads, S, C / heads]."""
    *lead, s, c = x.shape
    return x.reshape(*lead, s, heads, c // heads).transpose(-3, -2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[..., heads, S, d] -> [..., S, heads * d]."""
    *lead, h, s, d = x.shape
    return x.transpose(-3, -2).reshape(*lead, s, h * d)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Scaled dot-product attention, heads in dim -3 (Eq. 1). ``mask`` True = key attendable."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def _mask_bias(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A bool key mask (True = key) as the additive logit bias of ``like``'s dtype: 0 on keys, -inf elsewhere."""
    return torch.zeros(mask.shape, dtype=like.dtype, device=like.device).masked_fill_(~mask, float("-inf"))


def _bmm_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    """:func:`_attend` as batched matmuls with the key mask [R, S_k] as an additive -inf bias.

    q [R, h, S_q, d], k / v [R, h, S_k, d] (contiguous); every row keeps an attendable key. Fast
    path under autograd for short masked sequences (the motion encoder's steps): its backward is
    cheaper on CPU than the fused kernel's for heads of 8 channels (measured ~19 -> ~12 ms per layer
    at C = 64 on 217 agents x 21 steps).
    """
    r, h, sq, d = q.shape
    sk = k.shape[2]
    bias = _mask_bias(key_mask, q)[:, None, None, :].expand(r, h, sq, sk).reshape(r * h, sq, sk)
    logits = torch.baddbmm(bias, q.reshape(r * h, sq, d), k.reshape(r * h, sk, d).transpose(1, 2),
                           alpha=1.0 / math.sqrt(d))
    return torch.bmm(torch.softmax(logits, dim=-1), v.reshape(r * h, sk, d)).view(r, h, sq, d)


#: floats of one block's logits in :func:`key_attention` (rows x queries x keys): the blocks' logits
#: and gathered keys stay in the 1 MB L2 / the L3 between the matmuls of a block. On the 1-thread
#: dev CPU (Zen 3, future agent-lane at C = 64: 133 agents x 48 query rows x 596 keys) 2^16 - 2^18
#: floats measured alike, one block for all rows about 15% slower
KEY_BLOCK_FLOATS = 1 << 18


def key_attention(q: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor, scale: float) -> torch.Tensor:
    """``softmax(scale * q keys^T + mask) keys`` per row: attention whose values are its keys.

    q [R, Q, D] query rows, keys [R, K, D] (the keys are the values), mask [R, 1, K] bool (True =
    key) or an additive float bias [R, 1 | Q, K] (-inf on the masked keys; it may carry a
    gradient). Every query row keeps a key. The lane attention's absorbed form
    (:meth:`CrossAttentionBlock._absorbed`). Under autograd on CPU it runs as blocked batched
    matmuls (:class:`_KeyAttention`: one key gradient instead of a key and a value gradient summed,
    no recomputed logits; measured on the dev CPU 15-25% less forward + backward time than the fused
    SDPA kernel at 8 - 48 query rows); else (inference, CUDA, autocast) as SDPA. Same function.
    """
    if _blocked_key_attention(q, keys):
        if mask.dtype == torch.bool:
            mask = _mask_bias(mask, q)
        return _KeyAttention.apply(q.contiguous(), keys.contiguous(), mask.to(q.dtype).contiguous(), scale)
    kk = keys[:, None]
    return F.scaled_dot_product_attention(q[:, None], kk, kk, attn_mask=mask[:, None], scale=scale)[:, 0]


def _blocked_key_attention(q: torch.Tensor, keys: torch.Tensor) -> bool:
    """Whether :func:`key_attention` runs as blocked matmuls: CPU, autograd, float32 / float64, not
    traced, not under autocast."""
    return (q.device.type == "cpu" and torch.is_grad_enabled() and not torch.jit.is_tracing()
            and not torch.is_autocast_enabled("cpu") and q.dtype in (torch.float32, torch.float64)
            and q.dtype == keys.dtype)


def _key_blocks(n: int, nq: int, nk: int) -> list[slice]:
    """Blocks of about :data:`KEY_BLOCK_FLOATS` logits of ``n`` rows with ``nq x nk`` logits each."""
    step = max(1, KEY_BLOCK_FLOATS // max(1, nq * nk))
    return [slice(i, i + step) for i in range(0, n, step)]


def _key_forward(q: torch.Tensor, keys: torch.Tensor, bias: torch.Tensor, scale: float, p: torch.Tensor,
                 out: torch.Tensor) -> None:
    """Per block of rows: the logits ``scale q keys^T + bias`` into ``p``, softmax in place, ``out = p keys``."""
    kt = keys.transpose(1, 2)
    for s in _key_blocks(q.shape[0], q.shape[1], keys.shape[1]):
        torch.baddbmm(bias[s], q[s], kt[s], alpha=scale, out=p[s])
        torch.ops.aten._softmax.out(p[s], -1, False, out=p[s])
        torch.bmm(p[s], keys[s], out=out[s])


def _key_backward(g: torch.Tensor, q: torch.Tensor, keys: torch.Tensor, p: torch.Tensor, out: torch.Tensor, scale: float,
                  dq: torch.Tensor | None, dk: torch.Tensor | None, db: torch.Tensor | None = None) -> None:
    """:func:`_key_forward`'s backward per block of rows into ``dq``, ``dk`` (keys as keys and as values) and
    the bias gradient ``db`` (summed over the query rows where the bias has one row); None: not wanted."""
    delta = (g * out).sum(-1, keepdim=True)  # [R, Q, 1]: sum_j P_j dP_j = dO . O
    for s in _key_blocks(q.shape[0], q.shape[1], keys.shape[1]):
        ds = torch.bmm(g[s], keys[s].transpose(1, 2))  # dP
        ds.sub_(delta[s]).mul_(p[s])  # the logits' gradient P * (dP - delta)
        if dq is not None:
            torch.bmm(ds, keys[s], out=dq[s])
            dq[s].mul_(scale)
        if dk is not None:
            torch.bmm(p[s].transpose(1, 2), g[s], out=dk[s])  # as values
            dk[s].baddbmm_(ds.transpose(1, 2), q[s], alpha=scale)  # as keys
        if db is not None:
            db[s] = ds if db.shape[1] == ds.shape[1] else ds.sum(1, keepdim=True)


def _keys_kernel(q: torch.Tensor, joined: torch.Tensor) -> bool:
    """Whether :class:`_ChunkedKeyAttention` runs on the C kernel ``keys.c``: float32 on the CPU, where
    the kernel builds and :func:`fimp.model.linear.gemm_enabled` (its products are ``gemm.c``'s tile)."""
    from fimp.model import linear as _linear

    return (q.dtype == torch.float32 and joined.dtype == torch.float32 and _use_kernel("keys", q)
            and _linear.gemm_enabled())


def _chunk_slots(plan: list[tuple[torch.Tensor, torch.Tensor]]) -> list[slice]:
    """Each chunk's rows of the joined keys [slots, D] (:class:`_ChunkedKeyAttention`): consecutive
    runs of n_i * K_i slots."""
    out, off = [], 0
    for _, mask in plan:
        out.append(slice(off, off + mask.numel()))
        off += mask.numel()
    return out


def _run_agents(call, n: int) -> None:
    """``call(r0, r1)`` of the lane attention kernel over a chunk's ``n`` agents, split between the
    torch threads; a nonzero return is the kernel's allocation failure."""
    if any(_run_chunks(call, _kernel_chunks(n, 1))):
        raise MemoryError("lane attention kernel: out of memory")


class _ChunkedKeyAttention(torch.autograd.Function):
    """:func:`key_attention` of several chunks of rows (:meth:`CrossAttentionBlock._absorbed_chunks`):
    chunk i's rows ``rows_i`` of ``q`` [A, Q, D] attend to their keys, consecutive rows of ``joined``
    [slots, D] viewed as [n_i, K_i, D], with the bool mask [n_i, K_i]. Output [A, Q, D] (0 on rows in
    no chunk). As :class:`_KeyAttention` per chunk; the key gradient is written straight into one
    [slots, D] tensor (the gradient of ``joined``)."""

    @staticmethod
    def forward(ctx, q, joined, plan, scale):  # type: ignore[override]
        out = q.new_zeros(q.shape)
        nq = q.shape[1]
        ctx.kernel = _keys_kernel(q, joined)
        if ctx.kernel:
            return _ChunkedKeyAttention._kernel_forward(ctx, q.contiguous(), joined.contiguous(), plan, scale, out)
        probs = []
        for (rows, mask), sl in zip(plan, _chunk_slots(plan), strict=True):
            n, nk = mask.shape
            keys = joined[sl].view(n, nk, -1)
            qp = q.index_select(0, rows)
            bias = _mask_bias(mask[:, None, :], q)
            p, op = q.new_empty(n, nq, nk), q.new_empty(n, nq, q.shape[2])
            _key_forward(qp, keys, bias, scale, p, op)
            out.index_copy_(0, rows, op)
            probs.append((p, op))
        ctx.save_for_backward(q, joined)
        ctx.plan, ctx.probs, ctx.scale = plan, probs, scale
        return out

    @staticmethod
    def _kernel_forward(ctx, q, joined, plan, scale, out):
        """The forward by the C kernel ``keys.c``: the probabilities kept transposed per chunk, [n, K_c, Q]."""
        fn = _kernel_fn("keys", "fimp_keys_forward", q.dtype)
        (_, nq, d), probs = q.shape, []
        # the rows as the kernel reads them (int64, contiguous), held for the backward too
        plan = [(rows.to(torch.int64).contiguous(), mask) for rows, mask in plan]
        for (rows, mask), sl in zip(plan, _chunk_slots(plan), strict=True):
            n, nk = mask.shape
            keys, m8, pt = joined[sl], mask.contiguous().view(torch.uint8), q.new_empty(n, nk, nq)

            def call(r0, r1, rows=rows, keys=keys, m8=m8, pt=pt, nk=nk):  # this chunk's tensors bound
                return fn(r1 - r0, nq, nk, d, q.data_ptr(), _off(rows, r0, 1), _off(keys, r0 * nk, d), _off(m8, r0, nk),
                          scale, _off(pt, r0, nk * nq), out.data_ptr())

            _run_agents(call, n)
            probs.append(pt)
        ctx.save_for_backward(q, joined, out)
        ctx.plan, ctx.probs, ctx.scale = plan, probs, scale
        return out

    @staticmethod
    def _kernel_backward(ctx, g):
        """The backward by the C kernel ``keys.c``."""
        q, joined, out = ctx.saved_tensors
        fn = _kernel_fn("keys", "fimp_keys_backward", q.dtype)
        g = g.contiguous()
        _, nq, d = q.shape
        dq = q.new_zeros(q.shape) if ctx.needs_input_grad[0] else None
        dj = torch.empty_like(joined) if ctx.needs_input_grad[1] else None
        for (rows, mask), pt, sl in zip(ctx.plan, ctx.probs, _chunk_slots(ctx.plan), strict=True):
            n, nk = mask.shape
            keys, dk = joined[sl], None if dj is None else dj[sl]

            def call(r0, r1, rows=rows, keys=keys, pt=pt, dk=dk, nk=nk):  # this chunk's tensors bound
                return fn(r1 - r0, nq, nk, d, q.data_ptr(), _off(rows, r0, 1), _off(keys, r0 * nk, d), _off(pt, r0, nk * nq),
                          out.data_ptr(), g.data_ptr(), ctx.scale, None if dq is None else dq.data_ptr(), _off(dk, r0 * nk, d))

            _run_agents(call, n)
        ctx.probs = None
        return dq, dj, None, None

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        if ctx.kernel:
            return _ChunkedKeyAttention._kernel_backward(ctx, g)
        q, joined = ctx.saved_tensors
        scale = ctx.scale
        g = g.contiguous()
        nq = q.shape[1]
        dq = q.new_zeros(q.shape) if ctx.needs_input_grad[0] else None
        dj = torch.empty_like(joined) if ctx.needs_input_grad[1] else None
        for (rows, mask), (p, op), sl in zip(ctx.plan, ctx.probs, _chunk_slots(ctx.plan), strict=True):
            n, nk = mask.shape
            keys = joined[sl].view(n, nk, -1)
            dk = None if dj is None else dj[sl].view(n, nk, -1)
            qp, gp = q.index_select(0, rows), g.index_select(0, rows)
            dqp = q.new_empty(n, nq, q.shape[2]) if dq is not None else None
            _key_backward(gp, qp, keys, p, op, scale, dqp, dk)
            if dq is not None:
                dq.index_copy_(0, rows, dqp)
        ctx.probs = None
        return dq, dj, None, None


class _KeyAttention(torch.autograd.Function):
    """:func:`key_attention` under autograd: per block of rows (:data:`KEY_BLOCK_FLOATS`) one
    ``baddbmm`` for the logits, an in-place softmax and one ``bmm``. Keeps the probabilities
    [R, Q, K] for the backward (no recomputation); the key gradient is ``P^T dO + scale dS^T q``."""

    @staticmethod
    def forward(ctx, q, keys, bias, scale):  # type: ignore[override]
        r, nq, _ = q.shape
        nk = keys.shape[1]
        out, p = q.new_empty(q.shape), q.new_empty(r, nq, nk)
        _key_forward(q, keys, bias, scale, p, out)
        ctx.save_for_backward(q, keys, p, out)
        ctx.scale = scale
        ctx.bias_rows = bias.shape[1]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        q, keys, p, out = ctx.saved_tensors
        scale = ctx.scale
        want_q, want_k, want_b = ctx.needs_input_grad[:3]
        g = g.contiguous()
        dq = torch.empty_like(q) if want_q else None
        dk = torch.empty_like(keys) if want_k else None
        db = q.new_empty(q.shape[0], ctx.bias_rows, keys.shape[1]) if want_b else None
        _key_backward(g, q, keys, p, out, scale, dq, dk, db)
        return dq, dk, db, None


def step_attention(q: torch.Tensor, kv: torch.Tensor | None, key_mask: torch.Tensor, heads: int) -> torch.Tensor:
    """Masked multi-head attention over short sequences (the motion encoder's steps) from
    projections whose heads are not split.

    ``kv`` None: ``q`` is a fused projection qkv [R, S, 3C] and every step queries; else ``q``
    [R, S_q, C] queries the keys and values of ``kv`` [R, S, 2C] ([k | v]). ``key_mask`` [R, S],
    True = key; every row keeps a key. Returns [R, S_q, C], heads merged. Where the C kernel
    ``fimp/model/kernels/steps.c`` builds (CPU, float32 / float64) it runs on the projections as
    they are (:class:`_StepKernel`: no head split / merge copies, no [R * heads] batch of tiny
    matmuls); else :func:`_bmm_attention`. Same function; the kernel's is not twice differentiable.
    """
    c = q.shape[-1] // 3 if kv is None else q.shape[-1]
    if (_use_kernel("steps", q) and (kv is None or kv.dtype == q.dtype) and c % heads == 0
            and c // heads in STEP_HEAD_DIMS):
        return _StepKernel.apply(q, kv, key_mask, heads)
    r = q.shape[0]
    if kv is None:
        qq, k, v = q.reshape(r, -1, 3, heads, c // heads).permute(2, 0, 3, 1, 4).contiguous().unbind(0)
    else:
        qq = _split_heads(q, heads).contiguous()
        k, v = kv.reshape(r, -1, 2, heads, c // heads).permute(2, 0, 3, 1, 4).contiguous().unbind(0)
    return _merge_heads(_bmm_attention(qq, k, v, key_mask))


#: every kernel call of ``steps.c`` starts at a multiple of this many rows, and its weights are allocated
#: for the rows rounded up to it: a multiple of the kernel's rows per vector group (its STEPS_LANES,
#: 16 with AVX-512, else 8)
STEP_LANES = 16
#: the channels per head ``steps.c`` is compiled for (its dispatcher's cases); other heads use the matmuls
STEP_HEAD_DIMS = (4, 8, 16)


def _lane_chunks(rows: int) -> list[tuple[int, int]]:
    """:func:`_kernel_chunks` cut at multiples of :data:`STEP_LANES` rows."""
    cuts = sorted({min(rows, -(-a // STEP_LANES) * STEP_LANES) for a, _ in _kernel_chunks(rows)} | {rows})
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a] or [(0, rows)]


class _StepKernel(torch.autograd.Function):
    """:func:`step_attention` by the C kernel ``fimp/model/kernels/steps.c`` (forward and backward)."""

    @staticmethod
    def _layout(q: torch.Tensor, kv: torch.Tensor | None) -> tuple:
        """(S_q, S, C, q row / step strides, k and v offsets in kv's tensor, kv row / step strides)."""
        if kv is None:
            s, c3 = q.shape[1:]
            c = c3 // 3
            return s, s, c, s * c3, c3, c, 2 * c, s * c3, c3
        (sq, c), s = q.shape[1:], kv.shape[1]
        return sq, s, c, sq * c, c, 0, c, s * 2 * c, 2 * c

    @staticmethod
    def forward(ctx, q, kv, key_mask, heads):  # type: ignore[override]
        q = q.contiguous()
        kv = None if kv is None else kv.contiguous()
        src = q if kv is None else kv
        sq, s, c, q_row, q_step, k_off, v_off, kv_row, kv_step = _StepKernel._layout(q, kv)
        r, esz = q.shape[0], q.element_size()
        scale = 1.0 / math.sqrt(c // heads)
        mask = key_mask.to(torch.bool).contiguous()
        # the weights in the kernel's layout: groups of STEP_LANES rows, the rows innermost
        out, att = q.new_empty(r, sq, c), q.new_empty(-(-r // STEP_LANES) * STEP_LANES, sq, heads, s)
        fn = _kernel_fn("steps", "fimp_steps_forward", q.dtype)

        def run(r0: int, r1: int) -> int:
            kv0 = src.data_ptr() + r0 * kv_row * esz
            return fn(_off(q, r0, q_row), q_row, q_step, kv0 + k_off * esz, kv0 + v_off * esz, kv_row, kv_step,
                      _off(mask, r0, s), r1 - r0, sq, s, c, heads, scale, _off(out, r0, sq * c),
                      _off(att, r0, sq * heads * s))

        if any(_run_chunks(run, _lane_chunks(r))):
            raise MemoryError("step attention kernel: out of memory")
        ctx.save_for_backward(q, src, att)
        ctx.fused, ctx.scale, ctx.heads = kv is None, scale, heads
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        q, src, att = ctx.saved_tensors
        kv = None if ctx.fused else src
        sq, s, c, q_row, q_step, k_off, v_off, kv_row, kv_step = _StepKernel._layout(q, kv)
        r, esz, h = q.shape[0], q.element_size(), ctx.heads
        g = g.contiguous()
        d_q = torch.empty_like(q)
        d_src = d_q if kv is None else torch.empty_like(kv)
        fn = _kernel_fn("steps", "fimp_steps_backward", q.dtype)

        def run(r0: int, r1: int) -> int:
            kv0, d0 = src.data_ptr() + r0 * kv_row * esz, d_src.data_ptr() + r0 * kv_row * esz
            return fn(_off(g, r0, sq * c), _off(q, r0, q_row), q_row, q_step, kv0 + k_off * esz, kv0 + v_off * esz,
                      kv_row, kv_step, _off(att, r0, sq * h * s), r1 - r0, sq, s, c, h, ctx.scale,
                      _off(d_q, r0, q_row), d0 + k_off * esz, d0 + v_off * esz)

        if any(_run_chunks(run, _lane_chunks(r))):
            raise MemoryError("step attention kernel: out of memory")
        return d_q, (None if kv is None else d_src), None, None


#: floats of one block's [rows, S, S, C] products in :func:`short_attention` (about the 1 MB L2 cache
#: of the dev CPU, as :data:`LISTED_BLOCK_FLOATS`)
SHORT_BLOCK_FLOATS = 1 << 18


def short_attention(qkv: torch.Tensor, heads: int) -> torch.Tensor:
    """Unmasked multi-head attention over short sequences (the Z zones) from a fused projection.

    qkv [R, S, 3C]; returns [R, S, C], heads merged. Fast path under autograd: all (i, j)
    channel products of a block of rows in one [rows, S, S, C] tensor, summed per head
    (:func:`_head_sums`), so no head split / merge copies and no tiny batched matmuls (both
    slow on CPU for S = 5); and one function with a hand-written backward: forward and
    backward run over blocks of rows whose [rows, S, S, C] channel products (about
    :data:`SHORT_BLOCK_FLOATS` floats) stay in cache; only the attention weights [R, S, S, heads] are kept for the backward, which rebuilds
    the products per block. Outside the blocks nothing of size [R, S, S, C] exists (on a
    1-thread CPU those memory-bound passes were about a third of a temporal-attention layer).
    Where the C kernel ``fimp/model/kernels/short.c`` builds (CPU, float32 / float64), it runs
    instead (:class:`_ShortKernel`): the same function with every product in registers.
    Not twice differentiable.
    """
    if _use_kernel("short", qkv) and qkv.shape[-1] % (3 * heads) == 0:
        return _ShortKernel.apply(qkv, heads)
    return _ShortAttention.apply(qkv, heads)


def _use_kernel(name: str, x: torch.Tensor) -> bool:
    """A compiled kernel of :mod:`fimp.model.kernels` for ``x``: CPU, float32 / float64, not traced, built."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or torch.jit.is_tracing():
        return False
    from fimp.model.kernels import kernel

    return kernel(name) is not None


def _kernel_fn(name: str, fn: str, dtype: torch.dtype):
    from fimp.model.kernels import kernel

    return getattr(kernel(name), f"{fn}_{'f32' if dtype == torch.float32 else 'f64'}")


#: fewest rows (or elements / 64 for dropout) per thread of a kernel call: below, one thread
KERNEL_MIN_ROWS = 256
#: fewest rows per thread of a LayerNorm kernel call. Measured on the 2-core dev CPU (2 threads, right
#: after a parallel PyTorch op, forward + backward at 32 channels): 19 200 rows on two threads 1.34 ms
#: against 0.89 on one, 115 200 rows 4.4 against 4.3, 310 000 rows 46 against 57 (a second thread
#: starts late while PyTorch's OpenMP workers still spin, which costs more than the short call gains)
NORM_MIN_ROWS = 1 << 16
_POOL: list = []  # [(workers, ThreadPoolExecutor)] of the kernels' row chunks


def _kernel_chunks(rows: int, min_rows: int | None = None) -> list[tuple[int, int]]:
    """Contiguous row ranges [r0, r1), one per torch thread (``torch.get_num_threads()``); one
    range where the rows are few (under ``min_rows`` per thread, default :data:`KERNEL_MIN_ROWS`)."""
    t = max(1, min(torch.get_num_threads(), rows // (KERNEL_MIN_ROWS if min_rows is None else min_rows)))
    cuts = [rows * i // t for i in range(t + 1)]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a] or [(0, rows)]


def _element_chunks(n: int) -> list[tuple[int, int]]:
    """:func:`_kernel_chunks` over ``n`` elements in units of 64: every chunk starts at an even
    element, so the dropout kernel's random words (two elements each) and hence its mask do not
    depend on the thread count."""
    return [(a * 64, min(b * 64, n)) for a, b in _kernel_chunks((n + 63) // 64)]


def _run_chunks(fn, chunks: list[tuple[int, int]]) -> list:
    """``fn(r0, r1)`` for every chunk, in parallel threads where there are several (a ctypes call
    releases the GIL, so the kernels' chunks run on as many cores as torch's threads)."""
    if len(chunks) == 1:
        return [fn(*chunks[0])]
    from concurrent.futures import ThreadPoolExecutor

    if not _POOL or _POOL[0][0] < len(chunks) - 1:  # (workers, pool), grown when torch gets more threads
        _POOL[:] = [(len(chunks) - 1, ThreadPoolExecutor(max_workers=len(chunks) - 1, thread_name_prefix="fimp-kernel"))]
    rest = [_POOL[0][1].submit(fn, *ab) for ab in chunks[1:]]
    first = fn(*chunks[0])  # the calling thread takes the first chunk: one thread fewer to hand off to
    return [first, *(f.result() for f in rest)]


def _off(t: torch.Tensor | None, rows: int, per_row: int) -> int | None:
    """Address of row ``rows`` of ``t`` viewed as rows of ``per_row`` elements (None for None)."""
    return None if t is None else t.data_ptr() + rows * per_row * t.element_size()


class _ShortKernel(torch.autograd.Function):
    """:func:`short_attention` by the C kernel ``fimp/model/kernels/short.c`` (forward and backward)."""

    @staticmethod
    def forward(ctx, qkv, heads):  # type: ignore[override]
        r, s, c3 = qkv.shape
        c = c3 // 3
        scale = 1.0 / math.sqrt(c // heads)
        qkv = qkv.contiguous()
        out, att = qkv.new_empty(r, s, c), qkv.new_empty(r, s, s, heads)
        fn = _kernel_fn("short", "fimp_short_forward", qkv.dtype)
        if any(_run_chunks(lambda r0, r1: fn(_off(qkv, r0, s * c3), r1 - r0, s, c, heads, scale, _off(out, r0, s * c),
                                             _off(att, r0, s * s * heads)), _kernel_chunks(r))):
            raise MemoryError("zone attention kernel: out of memory")
        ctx.save_for_backward(qkv, att)
        ctx.scale, ctx.heads = scale, heads
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        qkv, att = ctx.saved_tensors
        r, s, c3 = qkv.shape
        g = g.contiguous()
        d_qkv = torch.empty_like(qkv)
        fn, c, h = _kernel_fn("short", "fimp_short_backward", qkv.dtype), c3 // 3, ctx.heads
        if any(_run_chunks(lambda r0, r1: fn(_off(g, r0, s * c), _off(qkv, r0, s * c3), _off(att, r0, s * s * h), r1 - r0,
                                             s, c, h, ctx.scale, _off(d_qkv, r0, s * c3)), _kernel_chunks(r))):
            raise MemoryError("zone attention kernel: out of memory")
        return d_qkv, None


class _ShortAttention(torch.autograd.Function):
    """Blocked short attention with a recomputing backward (:func:`short_attention`)."""

    @staticmethod
    def forward(ctx, qkv, heads):  # type: ignore[override]
        r, s, c3 = qkv.shape
        c = c3 // 3
        d = c // heads
        scale = 1.0 / math.sqrt(d)
        hs, ones = _head_indicator(c, heads, qkv).t(), qkv.new_ones(d, 1)
        qkv = qkv.contiguous()
        att = qkv.new_empty(r, s, s, heads)
        out = qkv.new_empty(r, s, c)
        block = max(1, SHORT_BLOCK_FLOATS // (s * s * c))
        for r0 in range(0, r, block):
            r1 = min(r0 + block, r)
            n = r1 - r0
            q, k, v = qkv[r0:r1].split(c, dim=-1)  # [n, S, C] each
            logits = _head_sums(q[:, :, None, :] * k[:, None, :, :], ones).view(n, s, s, heads).mul_(scale)
            a = torch.softmax(logits, dim=2)  # [n, S_q, S_k, heads], over the keys
            att[r0:r1] = a
            out[r0:r1] = (a.view(-1, heads) @ hs).view(n, s, s, c).mul_(v[:, None, :, :]).sum(2)
        ctx.save_for_backward(qkv, att)
        ctx.scale, ctx.block = scale, block
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        qkv, att = ctx.saved_tensors
        r, s, c3 = qkv.shape
        c = c3 // 3
        heads = att.shape[-1]
        hs, ones = _head_indicator(c, heads, qkv).t(), qkv.new_ones(c // heads, 1)
        g = g.contiguous()
        d_qkv = torch.empty_like(qkv)
        block = ctx.block
        for r0 in range(0, r, block):
            r1 = min(r0 + block, r)
            n = r1 - r0
            q, k, v = qkv[r0:r1].split(c, dim=-1)
            d_q, d_k, d_v = d_qkv[r0:r1].split(c, dim=-1)
            gb, a = g[r0:r1], att[r0:r1]
            d_att = _head_sums(gb[:, :, None, :] * v[:, None, :, :], ones).view(n, s, s, heads)  # [n, i, j, h]
            d_v.copy_((a.view(-1, heads) @ hs).view(n, s, s, c).mul_(gb[:, :, None, :]).sum(1))
            # softmax backward over the keys j, then the logits' scale
            d_dot = d_att.sub_((a * d_att).sum(2, keepdim=True)).mul_(a).mul_(ctx.scale)
            d_dot = (d_dot.view(-1, heads) @ hs).view(n, s, s, c)
            d_q.copy_((d_dot * k[:, None, :, :]).sum(2))
            d_k.copy_(d_dot.mul_(q[:, :, None, :]).sum(1))
        return d_qkv, None


#: longest unmasked sequence for :func:`_short_attention_nograd` (measured on the 1-thread dev CPU
#: at C = 128, 8 heads: S = 5 ~1.5 -> ~0.8 ms per 180 rows; S = 8 slower than the fused kernel)
SHORT_ATTENTION_MAX = 6


def _short_attention_nograd(qkv: torch.Tensor, heads: int) -> torch.Tensor:
    """:func:`short_attention` without autograd: the per-head sums as a sum over a [.., heads, d] view.

    Unmasked multi-head attention over short sequences from a fused projection [R, S, 3C], no
    head split / merge copy; the [R, S, S, C] products are built for blocks of rows that keep
    them about 2 MB (cache-resident). Returns [R, S, C], heads merged. Faster than the fused
    kernel for S <= :data:`SHORT_ATTENTION_MAX` (the Z zones of the temporal attention).
    """
    r, s, c3 = qkv.shape
    c = c3 // 3
    d = c // heads
    qkv = qkv.reshape(r, s, 3, heads, d)
    block = max(1, (1 << 19) // (s * s * c))
    out = []
    for r0 in range(0, r, block):
        q, k, v = qkv[r0:r0 + block].unbind(2)  # [n, S, h, d] each
        logits = (q[:, :, None] * k[:, None]).sum(-1)  # [n, S_q, S_k, h]
        att = torch.softmax(logits.mul_(1.0 / math.sqrt(d)), dim=2)  # over the keys
        out.append((att[..., None] * v[:, None]).sum(2).reshape(-1, s, c))
    if not out:  # no rows
        return qkv.new_zeros(0, s, c)
    return out[0] if len(out) == 1 else torch.cat(out)


def _keep_rows(has: torch.Tensor, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``torch.where(has, y, x)``: rows without keys keep their input. On CPU, where every row has
    keys, ``y`` itself (no pass over the rows, and no two masked gradients in the backward); the
    check would cost a device sync elsewhere, and a trace keeps the ``where``."""
    if has.device.type == "cpu" and not torch.jit.is_tracing() and bool(has.all()):
        return y
    return torch.where(has, y, x)


def _folded(owner: nn.Module, name: str, params: tuple[torch.Tensor, ...], make):
    """``make()``, the weights folded from ``params``, cached on ``owner`` between no-grad calls
    when the model's fold cache is on (:meth:`fimp.model.FIMP.set_fold_cache`; inference wrappers
    such as :class:`fimp.predict.Predictor` switch it on). Off, and under autograd or tracing,
    the weights are folded on every call.

    The cache is keyed by each parameter's identity, storage and in-place version counter, so a
    ``load_state_dict``, a move to another device or an in-place change under ``torch.no_grad``
    refolds. The key cannot see every update: PyTorch's fused AdamW step and writes through
    ``param.data`` (Lightning's EMA weight swap) leave the version counter as it was, which is why
    the cache is off unless asked for and dropped whenever the model switches between train and
    eval mode."""
    if torch.is_grad_enabled() or torch.jit.is_tracing() or not owner.__dict__.get("_fold_cache", False):
        return make()
    key = tuple((id(p), p.data_ptr(), p._version) for p in params)
    cache = owner.__dict__.setdefault("_folds", {})
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        hit = (key, make(), params)  # params kept alive so their ids cannot be reused
        cache[name] = hit
    return hit[1]


class SelfAttentionBlock(nn.Module):
    """Pre-norm transformer layer over sequences [R, S, C] with an optional key mask [R, S].

    Eqs. 5-6: ``A' = MHSA(LN(A + p)) + (A + p)``, ``A'' = MLP(LN(A')) + A'``; ``pos``
    (broadcastable to [R, S, C]) is added to the layer input, in every layer. Every sequence
    must keep at least one attendable key (the motion encoder's token always is).

    Fast path (``fast``): unmasked attention under autograd uses :func:`short_attention` (its
    backward is faster on CPU than the fused kernel's for the Z zones), without autograd over at
    most :data:`SHORT_ATTENTION_MAX` steps :func:`_short_attention_nograd`, masked attention
    :func:`step_attention` (the motion encoder's steps), else one contiguous q/k/v copy for the
    fused kernel; same function.
    """

    def __init__(self, dim: int, heads: int, ffn_ratio: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.fast = False
        self.norm1 = LayerNorm(dim)
        self.qkv = Linear(dim, 3 * dim)
        self.out = Linear(dim, dim)
        self.norm2 = LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)
        self.drop = Dropout(dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None, pos: torch.Tensor | None = None) -> torch.Tensor:
        if pos is not None:
            x = x + pos
        r, n, c = x.shape
        h = self.heads
        if self.fast and torch.is_grad_enabled() and not torch.jit.is_tracing():
            return self._forward_rows(x, key_mask)
        if self.fast and key_mask is None and n <= SHORT_ATTENTION_MAX and not torch.jit.is_tracing():
            o = _short_attention_nograd(self.qkv(self.norm1(x)), h)
        elif self.fast and key_mask is not None and not torch.jit.is_tracing():
            o = step_attention(self.qkv(self.norm1(x)), None, key_mask, h)
        else:
            qkv = self.qkv(self.norm1(x)).reshape(r, n, 3, h, c // h).permute(2, 0, 3, 1, 4)
            if self.fast:
                qkv = qkv.contiguous()  # the fused kernel is much slower on strided views
            mask = None if key_mask is None else key_mask[:, None, None, :]
            o = _merge_heads(_attend(qkv[0], qkv[1], qkv[2], mask))
        x = self.drop.residual(x, self.out(o))
        return self.drop.residual(x, self.ffn(self.norm2(x)))

    def _forward_rows(self, x: torch.Tensor, key_mask: torch.Tensor | None) -> torch.Tensor:
        """:meth:`forward`'s fast path under autograd: the per-position layers on [R * S, C] rows
        (2-D inputs, see :func:`_on_rows`), only the attention on [R, S, .] sequences."""
        r, n, c = x.shape
        h = self.heads
        rows = x.reshape(r * n, c)
        qkv = self.qkv(self.norm1(rows)).view(r, n, 3 * c)
        o = short_attention(qkv, h) if key_mask is None else step_attention(qkv, None, key_mask, h)
        rows = self.drop.residual(rows, self.out(o.reshape(r * n, c)))
        rows = self.drop.residual(rows, self.ffn(self.norm2(rows)))
        return rows.view(r, n, c)

    def forward_last(self, x: torch.Tensor, key_mask: torch.Tensor | None = None, pos: torch.Tensor | None = None) -> torch.Tensor:
        """``forward(x, key_mask, pos)[:, -1:]`` ([R, 1, C]) without computing the other positions.

        Only the last position queries (every position is still a key and value), and the output
        projection and feed-forward run on that row alone: the last motion-encoder layer, whose
        other rows are discarded (H is the token's output).
        """
        if pos is not None:
            x = x + pos
        r, n, c = x.shape
        h = self.heads
        hx = self.norm1(x)
        w, b = self.qkv.weight, self.qkv.bias
        q = linear(hx[:, -1:], w[:c], b[:c])  # [R, 1, C]
        kv = linear(hx, w[c:], b[c:])  # [R, S, 2C]
        if self.fast and key_mask is not None and not torch.jit.is_tracing():
            o = step_attention(q, kv, key_mask, h)  # [R, 1, C]
        else:
            q = q.reshape(r, 1, h, c // h).transpose(1, 2)  # [R, h, 1, d]
            kv = kv.reshape(r, n, 2, h, c // h).permute(2, 0, 3, 1, 4).contiguous()
            mask = None if key_mask is None else key_mask[:, None, None, :]
            o = _merge_heads(_attend(q, kv[0], kv[1], mask))  # [R, 1, C]
        y = self.drop.residual(x[:, -1:], self.out(o))
        return self.drop.residual(y, self.ffn(self.norm2(y)))


class CrossAttentionBlock(nn.Module):
    """Queries [R, Q, C] attend to their own key set [R, K, C] (mask [R, K], True = key).

    Used for agent-lane interaction (Eq. 8): R agents, Q = 1 (history) or M modes (future, all
    modes of an agent share its lane set), K the agent's gathered lane embeddings. The keys
    are embeddings produced by an MLP and enter the K/V projections directly (no extra norm).
    A query without any key keeps its input unchanged.

    ``distance_bias`` (``FIMPConfig.lane_distance_bias``): the logits of head h get
    ``-softplus(w_h) * d / distance_scale`` for a key at distance d (``key_dist``), one learned w_h
    per head, initialised to slopes from 2 down to 1/8 per ``distance_scale`` (geometric over the
    heads, as ALiBi spreads its slopes): some heads start local, others broad.
    """

    def __init__(self, dim: int, heads: int, ffn_ratio: int, dropout: float, distance_bias: bool = False,
                 distance_scale: float = 10.0) -> None:
        super().__init__()
        self.heads = heads
        self.fast = False
        self.norm_q = LayerNorm(dim)
        self.q = Linear(dim, dim)
        self.kv = Linear(dim, 2 * dim)
        self.out = Linear(dim, dim)
        self.norm2 = LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)
        self.drop = Dropout(dropout)
        self.distance_scale = float(distance_scale)
        if distance_bias:
            frac = torch.arange(heads, dtype=torch.float32) / max(heads - 1, 1)
            slopes = 2.0 * (1.0 / 16.0) ** frac  # 2 ... 1/8
            self.distance_slope = nn.Parameter(torch.log(torch.expm1(slopes)))  # softplus^-1

    def logit_bias(self, key_dist: torch.Tensor | None) -> torch.Tensor | None:
        """Additive logit bias [R, heads, K] for keys at distances ``key_dist`` [R, K] (metres), or
        None without the distance bias (or without distances)."""
        if key_dist is None or not hasattr(self, "distance_slope"):
            return None
        slope = F.softplus(self.distance_slope)  # [heads], > 0: a farther key never gains
        return key_dist[:, None, :] * (slope[:, None] * (-1.0 / self.distance_scale))

    def forward(
        self, x: torch.Tensor, keys: torch.Tensor | None = None, key_mask: torch.Tensor | None = None,
        key_proj: nn.Linear | None = None, key_dist: torch.Tensor | None = None, *, lanes=None,
        region: str | None = None,
    ) -> torch.Tensor:
        """Args: x [R, Q, C] queries, keys [R, K, C_k] key inputs, key_mask [R, K].

        ``key_proj``: when given, ``keys`` are the hidden layer of the key MLP and ``key_proj``
        its last Linear (the key embedding is ``key_proj(keys)``). ``key_dist`` [R, K]: distance of
        every key, used by the distance bias (ignored without it).

        Or ``lanes`` (a :class:`fimp.model.lanes.LaneSet`) and its ``region`` ("history" /
        "future") instead of the four: the fast path then attends over the region's key chunks
        (:meth:`~fimp.model.lanes.LaneSet.chunks`, no padding to the batch's largest key set),
        the plain path (and a trace) over the padded layout. Same function.
        """
        if lanes is not None:
            if self.fast and not torch.jit.is_tracing():
                return self._chunked(x, lanes.chunks(region), lanes.proj)
            keys, key_mask, key_proj, key_dist = lanes.region(region)
        r, nq, c = x.shape
        h = self.heads
        has = key_mask.any(-1)  # [R]
        # rows without keys attend to everything (finite result) and are then discarded
        mask = (key_mask | ~has[:, None])[:, None, None, :]
        bias = self.logit_bias(key_dist)
        if bias is not None:  # float mask: the bias on the keys, -inf on the masked ones
            mask = bias[:, :, None, :].masked_fill(~mask, float("-inf"))  # [R, heads, 1, K]
        q = self.q(self.norm_q(x))
        if self.fast:
            o = self._absorbed(q, keys, mask, key_proj)
        else:
            emb = keys if key_proj is None else key_proj(keys)  # Eq. 7 lane embedding L
            k, v = self.kv(emb).chunk(2, dim=-1)
            o = _merge_heads(_attend(_split_heads(q, h), _split_heads(k, h), _split_heads(v, h), mask))
        y = self.drop.residual(x, self.out(o))
        y = self.drop.residual(y, self.ffn(self.norm2(y)))
        return torch.where(has[:, None, None], y, x)

    def _chunked(self, x: torch.Tensor, chunks, key_proj: nn.Linear | None) -> torch.Tensor:
        """Fast path over key chunks (:class:`fimp.model.lanes.KeyChunks`): per chunk the
        attention of :meth:`_absorbed` over its own padded width, the outputs put back in row order.
        Under autograd on CPU without the distance bias, all chunks in one :class:`_ChunkedKeyAttention`."""
        if not chunks.parts:
            return x  # no query has a key
        q = _on_rows(lambda t: self.q(self.norm_q(t)), x)
        if (chunks.joined is not None and self.logit_bias(chunks.parts[0].dist) is None
                and _blocked_key_attention(q, chunks.joined)):
            o = self._absorbed_chunks(q, chunks, key_proj)
        else:
            outs = []
            for part in chunks.parts:
                mask = part.mask[:, None, None, :]
                bias = self.logit_bias(part.dist)
                if bias is not None:
                    mask = bias[:, :, None, :].masked_fill(~mask, float("-inf"))
                outs.append(self._absorbed(q.index_select(0, part.rows), part.keys, mask, key_proj))
            o = (outs[0] if len(outs) == 1 else torch.cat(outs)).index_select(0, chunks.inv)
        y = self.drop.residual(x, _on_rows(self.out, o))
        y = self.drop.residual(y, self.ffn(self.norm2(y)))
        return _keep_rows(chunks.has[:, None, None], y, x)

    def _kv_folded(self, key_proj: nn.Linear | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The K/V projection (weight [2C, C_k], bias [2C]) with the key MLP's last Linear folded in."""
        w, bias = self.kv.weight, self.kv.bias
        if key_proj is not None:
            kp = key_proj
            w, bias = _folded(self, "kv", (w, bias, kp.weight, kp.bias),
                              lambda: (w @ kp.weight, w @ kp.bias + bias))
        return w, bias

    def _absorbed_chunks(self, q: torch.Tensor, chunks, key_proj: nn.Linear | None) -> torch.Tensor:
        """:meth:`_absorbed` of every chunk at once: the query-side projections on all rows in one
        einsum each, the attention of all chunks in one :class:`_ChunkedKeyAttention` over the
        chunks' joined keys (no per-chunk row gathers, no join of the chunks' outputs or key
        gradients). Rows without keys get 0 (the caller keeps their input)."""
        qt, value_out = self._absorbed_ends(q, key_proj)
        plan = [(p.rows, p.mask) for p in chunks.parts]
        scale = 1.0 / math.sqrt(q.shape[-1] // self.heads)
        return value_out(_ChunkedKeyAttention.apply(qt, chunks.joined, plan, scale))

    def _absorbed_ends(self, q: torch.Tensor, key_proj: nn.Linear | None):
        """The two ends of the absorbed attention (:meth:`_absorbed`): the queries moved into the key
        space, ``qt`` [R, heads * Q, C_k], and the map from the attention's output there back to the
        message [R, Q, C] (the value projection and its bias)."""
        r, nq, c = q.shape
        h, d = self.heads, c // self.heads
        w, bias = self._kv_folded(key_proj)
        ck = w.shape[1]
        wk, wv = w[:c].reshape(h, d, ck), w[c:].reshape(h, d, ck)
        qt = torch.einsum("rqhd,hdk->rhqk", q.reshape(r, nq, h, d), wk).reshape(r, h * nq, ck)

        def value_out(ctx: torch.Tensor) -> torch.Tensor:
            return torch.einsum("rhqk,hdk->rqhd", ctx.reshape(r, h, nq, ck), wv).reshape(r, nq, c) + bias[c:]

        return qt, value_out

    def _absorbed(self, q: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor, key_proj: nn.Linear | None) -> torch.Tensor:
        """Fast path: the same attention with the K/V projections absorbed into the queries.

        The key MLP's last Linear is folded into the K/V projection (``W_kv (W x + b) =
        (W_kv W) x + W_kv b``), then per head ``q.(W_k l + b_k) = (W_k^T q).l + const`` (the
        constant cancels in the softmax) and ``sum_j a_j (W_v l_j + b_v) = W_v (sum_j a_j l_j) +
        b_v``. No [R, K, 2C] key/value tensor is built: with Q = 1..6 queries and hundreds of
        lanes per agent this is several times cheaper in time and memory.
        """
        r, nq, c = q.shape
        h, d = self.heads, c // self.heads
        qt, value_out = self._absorbed_ends(q, key_proj)
        if mask.dtype != torch.bool:  # per-head float mask [R, h, 1, K] -> the [R, h * Q, K] rows of qt
            mask = mask.expand(r, h, nq, mask.shape[-1]).reshape(r, h * nq, mask.shape[-1])
        else:
            mask = mask.reshape(r, 1, mask.shape[-1])
        return value_out(key_attention(qt, keys, mask, 1.0 / math.sqrt(d)))


#: floats of one block's gathered keys and values in :func:`listed_attention` (rows x k x 2C): about
#: the 1 MB L2 cache of the dev CPU. Measured on its 1-thread AMD EPYC (forward + backward of the
#: future interaction's attention on SUMO demo batches, 6 000 rows, k = 10, median of 15 paired
#: runs against the gathered tensors): at C = 64 blocks of 128 / 256 / 512 / 1 024 / 2 048 rows
#: gave 1.31x / 1.56x / 1.43x / 1.19x / 1.02x, at C = 32 0.87x / 1.07x / 1.10x / 1.00x / 0.93x
LISTED_BLOCK_FLOATS = 5 << 16


class PairAttentionBlock(nn.Module):
    """Agent-agent message passing with pair-dependent keys (Eqs. 9-10 and 13).

    Agent i attends to partners j with key/value inputs
    ``X_ij = MLP_src(X_j) + MLP_rel([p_ij, cos th_ij, sin th_ij])``, i.e. ``K_ij = W_k X_ij``,
    ``V_ij = W_v X_ij``, then the pre-norm residual shape of Eqs. 5-6. Attention runs densely over
    the N agents of a scene with a boolean mask. A query without partners keeps its input.

    Shapes: x [B, G, N, C] (G groups: 1 for history, M*Z for the future), rel [B, N, N, 4],
    mask [B, G or 1, N, N] (i attends to j), bias [B, G, N, N] additive logit bias or None.

    Fast path (``fast``): since the K/V projection is linear, ``W X_ij = W MLP_src(X_j) +
    W MLP_rel(...)``: the first term is computed once per agent j, the second once per pair and
    shared by every mode and zone, so no [pairs x groups x C] tensor is built; the last Linear
    of both MLPs is folded into W. Same function.
    """

    def __init__(self, dim: int, heads: int, ffn_ratio: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.fast = False
        self.bag_rows = 1024  # rows per block of _listed_bags (temporaries ~5 MB at C = 128, k = 10)
        self.blocked = True  # under autograd: listed_attention (False: the plain gathered tensors)
        self.listed_rows: int | None = None  # rows per block of listed_attention (None: its default)
        self.norm_q = LayerNorm(dim)
        self.q = Linear(dim, dim)
        self.src = MLP(dim, dim)
        self.rel = MLP(4, dim)
        self.kv = Linear(dim, 2 * dim)
        self.out = Linear(dim, dim)
        self.norm2 = LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio, dropout)
        self.drop = Dropout(dropout)

    def _src_kv(self) -> tuple[torch.Tensor, torch.Tensor]:
        """K/V projection with the source MLP's last Linear folded in: weight [2C, C], bias [2C]."""
        w, out, b = self.kv.weight, self.src.net[-1], self.kv.bias
        return _folded(self, "src", (w, b, out.weight, out.bias), lambda: (w @ out.weight, w @ out.bias + b))

    def _rel_kv(self) -> tuple[torch.Tensor, torch.Tensor]:
        """K/V projection of the pair MLP's hidden features (its last Linear folded in, no K/V bias)."""
        w, out = self.kv.weight, self.rel.net[-1]
        return _folded(self, "rel", (w, out.weight, out.bias), lambda: (w @ out.weight, w @ out.bias))

    def forward(
        self, x: torch.Tensor, rel: torch.Tensor, mask: torch.Tensor | None = None, bias: torch.Tensor | None = None,
        partners: PartnerList | None = None,
    ) -> torch.Tensor:
        """Dense: x [B, G, N, C] with ``mask`` (and ``bias``); listed: rows x [R, C] with ``partners``
        (:meth:`forward_listed`). Calling the module (not the method) keeps forward hooks working."""
        if partners is not None:
            return self.forward_listed(x, rel, partners)
        b, g, n, c = x.shape
        h, d = self.heads, c // self.heads
        q = self.q(self.norm_q(x))  # [B, G, N, C]
        has = mask.any(-1)  # [B, G|1, N]
        # rows without partners attend to everything (finite result) and are then discarded
        allowed = mask | ~has[..., None]  # [B, G|1, N, N]
        if self.fast:
            msg = self._decomposed(q, x, rel, allowed, bias)
        else:
            x_ij = self.src(x)[:, :, None, :, :] + self.rel(rel)[:, None]  # [B, G, N(i), N(j), C]
            k, v = self.kv(x_ij).chunk(2, dim=-1)
            logits = torch.einsum("bgihd,bgijhd->bghij", q.reshape(b, g, n, h, d), k.reshape(b, g, n, n, h, d))
            logits = logits / math.sqrt(d)
            if bias is not None:
                logits = logits + bias[:, :, None]
            att = torch.softmax(logits.masked_fill(~allowed[:, :, None], float("-inf")), dim=-1)
            msg = torch.einsum("bghij,bgijhd->bgihd", att, v.reshape(b, g, n, n, h, d)).reshape(b, g, n, c)
        y = self.drop.residual(x, self.out(msg))
        y = self.drop.residual(y, self.ffn(self.norm2(y)))
        return torch.where(has[..., None], y, x)

    def _decomposed(
        self, q: torch.Tensor, x: torch.Tensor, rel: torch.Tensor, allowed: torch.Tensor, bias: torch.Tensor | None
    ) -> torch.Tensor:
        """Fast path of the attention: per-agent and per-pair key terms, MLP last layers folded."""
        b, g, n, c = x.shape
        h, d = self.heads, c // self.heads
        qh = _split_heads(q, h)  # [B, G, h, N, d]
        kv_src = linear(self.src.hidden(x), *self._src_kv())
        ks, vs = (_split_heads(t, h) for t in kv_src.chunk(2, dim=-1))  # [B, G, h, N, d]
        rel_h = self.rel.hidden(rel)  # [B, N, N, C_r] hidden layer of the pair MLP
        if g * h <= self.rel.net[-1].in_features:
            return self._absorbed_pairs(qh, ks, vs, rel_h, allowed, bias)
        kv_rel = linear(rel_h, *self._rel_kv())
        kr, vr = (t.reshape(b, n, n, h, d) for t in kv_rel.chunk(2, dim=-1))  # [B, N, N, h, d]
        if not torch.is_grad_enabled():
            # in place, the mask as -inf in the (small, per-pair) bias: one pass over the logits
            # less (the future interaction's [B, M * Z, heads, N, N] logits at 30 agents: ~0.35 ms)
            add = torch.zeros_like(allowed, dtype=q.dtype) if bias is None else bias
            add = add.masked_fill(~allowed, float("-inf"))[:, :, None]
            logits = torch.matmul(qh, ks.transpose(-1, -2))
            logits.add_(torch.einsum("bghid,bijhd->bghij", qh, kr)).mul_(1.0 / math.sqrt(d)).add_(add)
            att = torch.softmax(logits, dim=-1)
            msg = att @ vs
            return _merge_heads(msg.add_(torch.einsum("bghij,bijhd->bghid", att, vr)))
        logits = qh @ ks.transpose(-1, -2) + torch.einsum("bghid,bijhd->bghij", qh, kr)
        logits = logits * (1.0 / math.sqrt(d))
        if bias is not None:
            logits = logits + bias[:, :, None]
        att = torch.softmax(logits.masked_fill(~allowed[:, :, None], float("-inf")), dim=-1)
        msg = att @ vs + torch.einsum("bghij,bijhd->bghid", att, vr)  # [B, G, h, N, d]
        return _merge_heads(msg)

    def _absorbed_pairs(
        self, qh: torch.Tensor, ks: torch.Tensor, vs: torch.Tensor, rel_h: torch.Tensor, allowed: torch.Tensor,
        bias: torch.Tensor | None,
    ) -> torch.Tensor:
        """The per-pair key / value terms with their projections absorbed into queries and outputs.

        Per head ``q.(W_k r_ij + b_k) = (W_k^T q).r_ij + const`` (the constant cancels in the
        softmax) and ``sum_j a_ij (W_v r_ij + b_v) = W_v (sum_j a_ij r_ij) + b_v`` for the pair
        MLP's hidden features r_ij (its last Linear folded into W). Per pair this costs
        2 * G * heads * C_r multiply-adds instead of 2 * C * C_r, so it is used where G * heads <= C_r
        (history interaction, G = 1): no [B, N, N, 2C] pair key / value tensor is built.
        """
        b, g, h, n, d = qh.shape
        c = h * d
        wr, br = self._rel_kv()  # [2C, C_r], [2C]
        cr = wr.shape[1]
        wk, wv = wr[:c].view(h, d, cr), wr[c:].view(h, d, cr)
        bv = br[c:].view(h, 1, d)
        hid = rel_h.reshape(b * n, n, cr)  # pair (i, j) hidden features, rows i
        qt = torch.einsum("bghid,hdk->bighk", qh, wk).reshape(b * n, g * h, cr)
        rel_logits = torch.bmm(qt, hid.transpose(1, 2)).view(b, n, g, h, n).permute(0, 2, 3, 1, 4)
        logits = (qh @ ks.transpose(-1, -2) + rel_logits) * (1.0 / math.sqrt(d))  # [B, G, h, N, N]
        if bias is not None:
            logits = logits + bias[:, :, None]
        att = torch.softmax(logits.masked_fill(~allowed[:, :, None], float("-inf")), dim=-1)
        ctx = torch.bmm(att.permute(0, 3, 1, 2, 4).reshape(b * n, g * h, n), hid)  # [B * N, G * h, C_r]
        msg_rel = torch.einsum("bighk,hdk->bghid", ctx.view(b, n, g, h, cr), wv)
        return _merge_heads(att @ vs + msg_rel + bv)

    def forward_listed(self, x: torch.Tensor, rel: torch.Tensor, partners: PartnerList) -> torch.Tensor:
        """Fast path over partner lists: the same block for rows [R, C] of real agents.

        ``x`` holds one row per (real agent i, group g); ``partners`` lists the k partners of
        every row (:class:`PartnerList`). K/V of pair (i, j) = per-row term of j + per-pair term
        of (i, j) (MLP last layers folded in, as in the dense fast path), gathered for the k
        listed partners only (the pair MLP on the distinct listed pairs only), so cost and
        memory grow with R * k instead of B * G * N * N, and padded agent slots cost nothing.
        Without autograd, where the listed pairs are shared by few rows (:meth:`_absorb_listed`),
        the per-pair K/V projection is absorbed into the queries and outputs instead (as in
        :meth:`_absorbed_pairs`). Rows without partners are returned unchanged.
        """
        r, c = x.shape
        h, d = self.heads, c // self.heads
        k = partners.valid.shape[1]
        q = self.q(self.norm_q(x))  # [R, C]
        kv_src = linear(self.src.hidden(x), *self._src_kv())  # [R, 2C]
        # the pair MLP runs only on the distinct listed pairs, not on all B * N * N
        rel_h = self.rel.hidden(rel.reshape(-1, rel.shape[-1]).index_select(0, partners.pairs))  # [P, C_r]
        heads = _head_indicator(c, h, x)
        if self._absorb_listed(r, k, rel_h.shape[0]):
            msg = self._listed_absorbed(q, kv_src, rel_h, partners, heads)
        elif not torch.is_grad_enabled() and not torch.jit.is_tracing():
            msg = self._listed_bags(q, kv_src, linear(rel_h, *self._rel_kv()), partners)
        elif self.blocked and not torch.jit.is_tracing():
            msg = listed_attention(q, kv_src, linear(rel_h, *self._rel_kv()), partners, heads, self.listed_rows)
        else:
            kv_rel = linear(rel_h, *self._rel_kv())  # [P, 2C]
            # keys and values gathered separately from the small [R, C] / [P, C] tables: no
            # [R * k, 2C] tensor whose split's backward would copy both gradients into one
            keys, vals = (
                (s.index_select(0, partners.src_rows)
                 + (t if partners.pair_of is None else t.index_select(0, partners.pair_of))).view(r, k, c)
                for s, t in zip(kv_src.split(c, dim=-1), kv_rel.split(c, dim=-1), strict=True)
            )  # [R, k, C] each
            # per-head dot products q_h . k_h: channel products summed per head by one [C, h] 0/1 matrix
            logits = ((keys * q[:, None, :]).view(r * k, c) @ heads).view(r, k, h) * (1.0 / math.sqrt(d))
            if partners.bias is not None:
                logits = logits + partners.bias[..., None]
            att = torch.softmax(logits.masked_fill(~partners.keep[..., None], float("-inf")), dim=1)  # [R, k, h]
            msg = ((att.view(r * k, h) @ heads.t()).view(r, k, c) * vals).sum(1)  # each channel weighted by its head
        y = self.drop.residual(x, self.out(msg))
        y = self.drop.residual(y, self.ffn(self.norm2(y)))
        return _keep_rows(partners.has[:, None], y, x)

    def _listed_bags(
        self, q: torch.Tensor, kv_src: torch.Tensor, kv_rel: torch.Tensor, partners: PartnerList
    ) -> torch.Tensor:
        """Listed attention message [R, C] without autograd, the per-slot sums done by ``embedding_bag``.

        The same maths as the per-pair K/V branch of :meth:`forward_listed`, but no [R * k, 2C]
        gathered copies of both tables and their sum: the key of slot (r, s) is one bag of two
        rows (per-row term of j, per-pair term of (i, j)) of the stacked key table, and the
        message of (row r, head h) is one bag of the 2k value rows of head h weighted by the
        attention, so the gathered values are never stored (their product with the weights and
        the sum over slots happen inside the bag). Index tables are built once per list; rows run
        in blocks of :attr:`bag_rows`.
        """
        r, c = q.shape
        h, d = self.heads, c // self.heads
        k = partners.valid.shape[1]
        key_bags, val_bags = partners.bags(kv_src.shape[0], h)
        keys_table = torch.cat([kv_src[:, :c], kv_rel[:, :c]])
        vals = torch.cat([kv_src[:, c:], kv_rel[:, c:]]).view(-1, d)  # row (table row, head)
        # blocks of rows: every temporary stays a few MB (cache-resident, and below glibc's 32 MB
        # mmap threshold, past which each one is page-faulted afresh); rows are independent
        out = []
        for r0 in range(0, r, self.bag_rows):
            r1 = min(r0 + self.bag_rows, r)
            n = r1 - r0
            keys = F.embedding_bag(key_bags[r0 * k:r1 * k], keys_table, mode="sum")  # [n * k, C]
            logits = (keys.view(n, k, c) * q[r0:r1, None, :]).view(n, k, h, d).sum(-1) * (1.0 / math.sqrt(d))
            if partners.bias is not None:
                logits = logits + partners.bias[r0:r1, :, None]
            att = torch.softmax(logits.masked_fill(~partners.keep[r0:r1, :, None], float("-inf")), dim=1)  # [n, k, h]
            # weight of slot s for both of its rows (per-row and per-pair value), bag order (r, h, s, term)
            w = att.transpose(1, 2)[..., None].expand(n, h, k, 2).reshape(n * h, 2 * k)
            out.append(F.embedding_bag(val_bags[r0 * h:r1 * h], vals, per_sample_weights=w, mode="sum").view(n, c))
        return out[0] if len(out) == 1 else torch.cat(out)

    def _absorb_listed(self, rows: int, k: int, pairs: int) -> bool:
        """Listed attention with absorbed per-pair projections (True) or per-pair K/V (False).

        Per-pair K/V cost 2C * C_r multiply-adds per distinct pair; absorbed, 2C * C_r per row
        (query and output maps) plus 2 * heads * C_r per listed slot. Only without autograd: the
        training path keeps the per-pair K/V (its backward is the measured fast one).
        """
        if torch.is_grad_enabled():
            return False
        c = self.q.out_features
        return rows * (c + self.heads * k) < pairs * c

    def _listed_absorbed(
        self, q: torch.Tensor, kv_src: torch.Tensor, rel_h: torch.Tensor, partners: PartnerList, heads: torch.Tensor
    ) -> torch.Tensor:
        """Listed attention message [R, C] with the pair MLP's last Linear and the K/V projection
        absorbed: ``q_h . (W_k r + b_k) = (W_k^T q_h) . r + const`` and ``sum_j a_j (W_v r_j + b_v)
        = W_v (sum_j a_j r_j) + b_v`` over the pair hidden features r (see :meth:`_absorbed_pairs`)."""
        r, c = q.shape
        h, d = self.heads, c // self.heads
        k = partners.valid.shape[1]
        wr, br = self._rel_kv()  # [2C, C_r], [2C]
        cr = wr.shape[1]
        wk, wv = wr[:c].view(h, d, cr), wr[c:].view(h, d, cr)
        hid = rel_h if partners.pair_of is None else rel_h.index_select(0, partners.pair_of)
        hid = hid.view(r, k, cr)  # pair hidden features of every listed slot
        qt = torch.einsum("rhd,hdk->rhk", q.view(r, h, d), wk)  # [R, h, C_r]
        logits = torch.bmm(hid, qt.transpose(1, 2))  # [R, k, h]
        am = partners.agent_mask
        if am is None:
            src = kv_src.index_select(0, partners.src_rows).view(r, k, 2 * c)
            keys, vals = src[..., :c], src[..., c:]
            logits = logits + ((keys * q[:, None, :]).view(r * k, c) @ heads).view(r, k, h)
        else:
            # one group per row: the per-agent key term as one [N, N] matmul per scene and head,
            # read at the listed slots (8 numbers per pair instead of gathering 2C per slot)
            b, n = am.shape
            qs, kvs = (t.new_zeros(b, n, t.shape[-1]).index_put_((am,), t) for t in (q, kv_src))
            ks, vs = (_split_heads(t, h) for t in kvs.split(c, dim=-1))  # [B, h, N, d]
            at = partners.rel_rows + (partners.rel_rows // (n * n)) * ((h - 1) * n * n)  # slot (b, 0, i, j)
            at = (at[:, None] + torch.arange(h, device=at.device) * (n * n)).view(-1)  # [R * k * h] of (b, h, i, j)
            scene_logits = _split_heads(qs, h) @ ks.transpose(-1, -2)  # [B, h, N, N]
            logits = logits + scene_logits.reshape(-1).index_select(0, at).view(r, k, h)
        logits = logits * (1.0 / math.sqrt(d))
        if partners.bias is not None:
            logits = logits + partners.bias[..., None]
        att = torch.softmax(logits.masked_fill(~partners.keep[..., None], float("-inf")), dim=1)  # [R, k, h]
        if am is None:
            msg = ((att.view(r * k, h) @ heads.t()).view(r, k, c) * vals).sum(1)
        else:
            # the weights scattered into the scene's [N, N] pattern (empty slots point at (i, i)
            # and carry weight 0 there, or belong to rows returned unchanged), one matmul per head
            dense = att.new_zeros(b * h * n * n).index_add_(0, at, att.reshape(-1))
            msg = _merge_heads(dense.view(b, h, n, n) @ vs)[am]
        ctx = torch.bmm(att.transpose(1, 2), hid)  # [R, h, C_r]
        msg_rel = torch.einsum("rhk,hdk->rhd", ctx, wv).reshape(r, c)
        return msg + msg_rel + br[c:]


@dataclass(eq=False)
class PartnerList:
    """Partners of every row (real agent i, group g) for :meth:`PairAttentionBlock.forward_listed`.

    Attributes:
        src_rows: long [R * k], row of partner j (same group) in the [R, C] row table.
        rel_rows: long [R * k], row of the pair (i, j) in the flattened [B * N * N] pair table.
        pairs: long [P], the distinct ``rel_rows`` (sorted): the only pairs whose keys are built.
        pair_of: long [R * k], position of every ``rel_rows`` entry in ``pairs``; None when
            ``pairs`` is ``rel_rows`` itself (every pair listed once, as in history interaction).
        valid: bool [R, k], the slot holds a partner.
        keep: bool [R, k], slot attended (the valid partners; every slot for rows without any).
        has: bool [R], the row has at least one partner.
        bias: [R, k] additive logit bias of every listed pair, or None.
        agent_mask: bool [B, N] when every row is one real agent (``agent_mask`` order, one
            group: history interaction) and ``rel_rows`` its (scene, i, j) pairs; lets the
            no-autograd path compute the per-agent key term per scene. None otherwise.
    """

    src_rows: torch.Tensor
    rel_rows: torch.Tensor
    pairs: torch.Tensor
    pair_of: torch.Tensor | None
    valid: torch.Tensor
    keep: torch.Tensor
    has: torch.Tensor
    bias: torch.Tensor | None = None
    agent_mask: torch.Tensor | None = None
    _bags: dict = field(default_factory=dict, repr=False)

    def bags(self, rows: int, heads: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Index tables of :meth:`PairAttentionBlock._listed_bags` for a row table of ``rows`` rows
        stacked over the pair table: key bags [R * k, 2] (row of j, ``rows`` + pair (i, j)) and
        value bags [R * heads, 2k] into the same stack split per head. Built once, shared by layers."""
        key = (rows, heads)
        if key not in self._bags:
            # pair_of None: the pair table holds the listed pairs in slot order
            pair = torch.arange(self.rel_rows.numel(), device=self.rel_rows.device) if self.pair_of is None else self.pair_of
            rel = rows + pair
            kb = torch.stack([self.src_rows, rel], 1)  # [R * k, 2]
            r, k = self.valid.shape
            hs = torch.arange(heads, device=kb.device)
            vb = (kb.view(r, 1, 2 * k) * heads + hs[None, :, None]).view(r * heads, 2 * k)
            self._bags[key] = (kb, vb)
        return self._bags[key]


def listed_attention(
    q: torch.Tensor, kv_src: torch.Tensor, kv_rel: torch.Tensor, partners: PartnerList, heads: torch.Tensor,
    block_rows: int | None = None,
) -> torch.Tensor:
    """Attention message [R, C] of every row over its k listed partners, in blocks of rows.

    ``kv_src`` [R, 2C] holds the per-row keys and values, ``kv_rel`` [P, 2C] the per-pair ones.
    Key of slot (r, s) = ``ks[src_rows] + kr[pair]``, value ``vs[src_rows] + vr[pair]`` (per-row
    term of partner j plus per-pair term of (i, j); ``ks, vs = kv_src.split(C)``); logits per head ``q_h . k_h / sqrt(d)``
    (+ ``partners.bias``), softmax over the ``keep`` slots, message ``sum_s a_s v_s``. The same
    function as the gathered-tensor branch of :meth:`PairAttentionBlock.forward_listed`, with a
    hand-written backward: forward and backward run over blocks of ``block_rows`` rows (None:
    :data:`LISTED_BLOCK_FLOATS` floats of keys and values, about 1 MB) whose gathered keys and
    values stay in cache and are rebuilt in the backward instead of
    being stored, so no [R * k, C] tensor of keys, values, products or their gradients ever
    exists (on a 1-thread CPU those memory-bound passes were most of the training step's future
    agent-agent interaction). Only the attention weights [R, k, heads] are kept for the backward.
    Not twice differentiable. ``heads`` is the [C, heads] 0/1 channel-to-head matrix.
    """
    if block_rows is None and _use_listed_kernel(q, kv_src, kv_rel, partners, heads):
        return _ListedKernel.apply(q, kv_src, kv_rel, partners.bias, partners.src_rows, partners.pair_of,
                                   partners.keep, heads.shape[1])
    if block_rows is None:
        block_rows = max(1, LISTED_BLOCK_FLOATS // (partners.keep.shape[1] * kv_src.shape[1]))
    return _ListedAttention.apply(
        q, kv_src, kv_rel, partners.bias, partners.src_rows, partners.pair_of, partners.keep, heads, int(block_rows)
    )


def _use_listed_kernel(q: torch.Tensor, kv_src: torch.Tensor, kv_rel: torch.Tensor, partners: PartnerList,
                       heads: torch.Tensor) -> bool:
    """:func:`listed_attention` through the compiled C kernel (:mod:`fimp.model.kernels`): CPU,
    one float dtype (float32 or float64) throughout, long indices, heads of consecutive channels
    (:func:`_head_indicator`), and the kernel built (:func:`_use_kernel`: CPU, not traced)."""
    floats = (kv_src, kv_rel) + (() if partners.bias is None else (partners.bias,))
    if any(t.dtype != q.dtype for t in floats) or q.shape[1] % heads.shape[1]:
        return False
    if partners.src_rows.dtype != torch.long or (partners.pair_of is not None and partners.pair_of.dtype != torch.long):
        return False
    return _use_kernel("listed", q)


def _pair_table(t: torch.Tensor, pair: torch.Tensor | None, r0: int, k: int) -> int:
    """Address of the per-pair table ``t`` [P, 2C] as a kernel call over rows from ``r0`` reads it:
    with pair indices the whole table; without, its rows are in slot order, so from ``r0``'s first slot."""
    return t.data_ptr() if pair is not None else _off(t, r0, k * t.shape[1])


class _ListedKernel(torch.autograd.Function):
    """:func:`listed_attention` by the C kernel ``fimp/model/kernels/listed.c`` (forward and backward).

    Keys and values of a slot are read from the two tables inside the loops: nothing of size
    [R * k, C] is built, not even per block. Only the attention weights [R, k, heads] are kept.
    """

    @staticmethod
    def forward(ctx, q, kv_src, kv_rel, bias, src_rows, pair, keep, heads):  # type: ignore[override]
        r, c = q.shape
        k = keep.shape[1]
        scale = 1.0 / math.sqrt(c // heads)
        q, kv_src, kv_rel = q.contiguous(), kv_src.contiguous(), kv_rel.contiguous()
        bias = None if bias is None else bias.contiguous()
        src_rows = src_rows.contiguous()
        pair = None if pair is None else pair.contiguous()
        keep_u8 = keep.contiguous().view(torch.uint8)
        msg, att = q.new_empty(r, c), q.new_empty(r, k, heads)
        fn = _kernel_fn("listed", "fimp_listed_forward", q.dtype)
        if any(_run_chunks(lambda r0, r1: fn(
                _off(q, r0, c), kv_src.data_ptr(), _pair_table(kv_rel, pair, r0, k), _off(bias, r0, k), _off(src_rows, r0, k), _off(pair, r0, k),
                _off(keep_u8, r0, k), r1 - r0, k, c, heads, scale, _off(msg, r0, c), _off(att, r0, k * heads)),
                _kernel_chunks(r))):
            raise MemoryError("listed attention kernel: out of memory")
        ctx.save_for_backward(q, kv_src, kv_rel, src_rows, pair, keep_u8, att)
        ctx.has_bias, ctx.scale, ctx.heads = bias is not None, scale, heads
        return msg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        q, kv_src, kv_rel, src_rows, pair, keep_u8, att = ctx.saved_tensors
        r, c = q.shape
        k = att.shape[1]
        g = g.contiguous()
        d_q = torch.empty_like(q)
        d_src, d_rel = torch.zeros_like(kv_src), torch.zeros_like(kv_rel)
        d_bias = q.new_empty(r, k) if ctx.has_bias and ctx.needs_input_grad[3] else None
        fn, h = _kernel_fn("listed", "fimp_listed_backward", q.dtype), ctx.heads
        chunks = _kernel_chunks(r)
        # every chunk adds into rows of kv_src (and of kv_rel when pairs are shared) that other
        # chunks may touch too: each chunk but the first gets its own zeroed tables, summed after
        own_src = [d_src] + [torch.zeros_like(kv_src) for _ in chunks[1:]]
        own_rel = [d_rel] + ([torch.zeros_like(kv_rel) for _ in chunks[1:]] if pair is not None else [d_rel] * (len(chunks) - 1))
        index = {a: i for i, (a, _) in enumerate(chunks)}

        def run(r0: int, r1: int) -> int:
            i = index[r0]
            return fn(_off(g, r0, c), _off(q, r0, c), kv_src.data_ptr(), _pair_table(kv_rel, pair, r0, k),
                      _off(src_rows, r0, k), _off(pair, r0, k), _off(keep_u8, r0, k), _off(att, r0, k * h), r1 - r0, k,
                      c, h, ctx.scale, _off(d_q, r0, c), own_src[i].data_ptr(), _pair_table(own_rel[i], pair, r0, k),
                      _off(d_bias, r0, k))

        if any(_run_chunks(run, chunks)):
            raise MemoryError("listed attention kernel: out of memory")
        for extra in own_src[1:]:
            d_src.add_(extra)
        if pair is not None:
            for extra in own_rel[1:]:
                d_rel.add_(extra)
        return d_q, d_src, d_rel, d_bias, None, None, None, None


def _gather_pair_rows(src: torch.Tensor, src_rows: torch.Tensor, rel: torch.Tensor, pair: torch.Tensor | None,
                      s0: int, s1: int) -> torch.Tensor:
    """``src[src_rows[s0:s1]] + rel[pair[s0:s1]]`` ([s1 - s0, 2C]; ``pair`` None: rel's rows in slot order)."""
    out = src.index_select(0, src_rows[s0:s1])
    return out.add_(rel[s0:s1] if pair is None else rel.index_select(0, pair[s0:s1]))


def _scatter_pair_rows(grad: torch.Tensor, d_src: torch.Tensor, src_rows: torch.Tensor, d_rel: torch.Tensor,
                       pair: torch.Tensor | None, s0: int, s1: int) -> None:
    """Adjoint of :func:`_gather_pair_rows`: ``grad`` [s1 - s0, 2C] added into both tables' rows."""
    d_src.index_add_(0, src_rows[s0:s1], grad)
    if pair is None:
        d_rel[s0:s1].add_(grad)
    else:
        d_rel.index_add_(0, pair[s0:s1], grad)


class _ListedAttention(torch.autograd.Function):
    """Blocked listed attention with a recomputing backward (:func:`listed_attention`)."""

    @staticmethod
    def forward(ctx, q, kv_src, kv_rel, bias, src_rows, pair, keep, heads, block_rows):  # type: ignore[override]
        r, c = q.shape
        k = keep.shape[1]
        h = heads.shape[1]
        scale = 1.0 / math.sqrt(c // h)
        hs = heads.t()
        ones = q.new_ones(c // h, 1)
        kv_src, kv_rel = kv_src.contiguous(), kv_rel.contiguous()
        att = q.new_empty(r, k, h)
        msg = q.new_empty(r, c)
        for r0 in range(0, r, block_rows):
            r1 = min(r0 + block_rows, r)
            n, s0, s1 = r1 - r0, r0 * k, r1 * k
            # keys and values of the block's slots in one gather per table: [n * k, 2C]
            kv = _gather_pair_rows(kv_src, src_rows, kv_rel, pair, s0, s1)
            keys, vals = kv[:, :c].view(n, k, c), kv[:, c:].view(n, k, c)
            logits = _head_sums(keys * q[r0:r1, None, :], ones).view(n, k, h).mul_(scale)
            if bias is not None:
                logits.add_(bias[r0:r1, :, None])
            a = torch.softmax(logits.masked_fill_(~keep[r0:r1, :, None], float("-inf")), dim=1)
            att[r0:r1] = a
            msg[r0:r1] = ((a.view(n * k, h) @ hs).view(n, k, c).mul_(vals)).sum(1)
        ctx.save_for_backward(q, kv_src, kv_rel, src_rows, pair, heads, att)
        ctx.has_bias, ctx.block_rows, ctx.scale = bias is not None, block_rows, scale
        return msg

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        q, kv_src, kv_rel, src_rows, pair, heads, att = ctx.saved_tensors
        r, c = q.shape
        _, k, h = att.shape
        hs = heads.t()
        ones = q.new_ones(c // h, 1)
        d_q = torch.empty_like(q)
        d_src, d_rel = torch.zeros_like(kv_src), torch.zeros_like(kv_rel)
        d_bias = q.new_empty(r, k) if ctx.has_bias and ctx.needs_input_grad[3] else None
        g = g.contiguous()
        for r0 in range(0, r, ctx.block_rows):
            r1 = min(r0 + ctx.block_rows, r)
            n, s0, s1 = r1 - r0, r0 * k, r1 * k
            gb, qb, a = g[r0:r1, None, :], q[r0:r1, None, :], att[r0:r1]  # [n, 1, C], [n, 1, C], [n, k, h]
            kv = _gather_pair_rows(kv_src, src_rows, kv_rel, pair, s0, s1)
            keys, vals = kv[:, :c].view(n, k, c), kv[:, c:].view(n, k, c)
            d_kv = torch.empty_like(kv)  # gradients of the slots' keys | values, scattered at once
            d_keys, d_vals = d_kv[:, :c].view(n, k, c), d_kv[:, c:].view(n, k, c)
            d_att = _head_sums(vals * gb, ones).view(n, k, h)
            torch.mul((a.reshape(n * k, h) @ hs).view(n, k, c), gb, out=d_vals)
            # softmax backward; masked slots have weight 0, so their logit gradient is 0
            d_logits = d_att.sub_((a * d_att).sum(1, keepdim=True)).mul_(a)  # [n, k, h]
            if d_bias is not None:
                d_bias[r0:r1] = d_logits.sum(-1)
            dc = (d_logits.view(n * k, h) @ hs).view(n, k, c).mul_(ctx.scale)
            d_q[r0:r1] = (keys * dc).sum(1)
            torch.mul(dc, qb, out=d_keys)
            _scatter_pair_rows(d_kv, d_src, src_rows, d_rel, pair, s0, s1)
        return d_q, d_src, d_rel, d_bias, None, None, None, None, None
