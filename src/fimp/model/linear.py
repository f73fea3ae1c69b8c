"""Linear layers whose CPU matrix products may run on oneDNN or on fimp's own C kernel instead of MKL (same function).

PyTorch computes a float32 ``F.linear`` on the CPU with MKL's sgemm. On the 2-core AMD EPYC Zen 5
(AVX-512) dev machine MKL reaches about 60-90 GFLOP/s per core on the training step's products
([19 200, 64] x [64, 256] and similar shapes, one thread), while oneDNN, which PyTorch also ships and
which picks its kernels by the CPU's instruction sets, reaches about 150-190 GFLOP/s on the same
products (`benchmarks/results/train_throughput.md`, docs/model.md: Speed).

:func:`linear` is ``F.linear`` with the forward product and the input gradient on oneDNN
(``torch.ops.mkldnn._linear_pointwise``) where :func:`onednn_enabled` says so, and the weight
gradient as a sum of oneDNN products over blocks of rows where that is faster (:func:`_weight_grad`).
The results equal ``F.linear``'s up to float32 rounding (another summation order).

oneDNN compiles a kernel per problem shape (0.2-3 ms) and caches it, so products whose row count
changes from batch to batch would compile on every call: the rows are padded with zeros to one of
16 row counts per octave (:func:`bucket_rows`) or cut into blocks of :data:`BLOCKS` rows, and the
weight gradient is summed over fixed-size blocks. Layers narrower than :data:`MIN_MACS_PER_ROW`
stay on MKL, where padding and per-call costs outweigh oneDNN's faster products.

Where oneDNN is not used, products of at least :data:`GEMM_MIN_ROWS` rows may run on the C kernel
``kernels/gemm.c`` (:func:`kernel_product`, where :func:`gemm_enabled`, one torch thread): a 6 x 16
register-tile AVX2 product that reads the input where it lies. On the 1-thread AMD EPYC Zen 3 dev
CPU (AVX2, no AVX-512) MKL runs the step's products ([19 200, 64] x [64, 256] and similar) at about
40-60 GFLOP/s and this kernel at about 55-80, paired call by call: 1.18-1.76x on the forward and
input-gradient products. Its weight-gradient products were no faster (0.9-1.0x), so those stay on MKL.

:class:`Linear` is ``nn.Linear`` (same parameters, same state-dict keys) that calls :func:`linear`
when its ``fast`` flag is set (the model's fast path, :meth:`fimp.model.FIMP.set_fast_path`).
"""

from __future__ import annotations

import functools
import math
import os

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "BLOCKS", "GEMM_MIN_FEATURES", "GEMM_MIN_ROWS", "MIN_MACS_PER_ROW", "Linear", "bucket_rows", "feed_forward",
    "gemm_enabled", "kernel_product", "linear", "onednn_enabled", "onednn_product", "use_gemm", "use_onednn",
]

#: the fewest multiply-adds per row (in x out features) for oneDNN: narrower layers stay on MKL. On
#: SUMO batches whose size changes every step (measured after 40 warm-up steps, paired against MKL
#: throughout) oneDNN made the C = 64 step 1.13x faster but the C = 32 one 0.95x: there the padding
#: and per-call costs outweigh the faster products (at 32 x 128 and 32 x 96 the products are small)
MIN_MACS_PER_ROW = 64 * 128

#: the row counts of oneDNN's products, largest first (a row count outside these is cut into them)
BLOCKS = tuple(1 << j for j in range(14, 7, -1))  # 16 384 ... 256


def _cpu_vendor() -> str:
    """The CPU's vendor string (``AuthenticAMD``, ``GenuineIntel``, ...) from /proc/cpuinfo, or ""."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def _has_avx512() -> bool | None:
    """Whether PyTorch reports AVX-512 for this CPU (None where it cannot say)."""
    try:
        return torch.backends.cpu.get_cpu_capability() == "AVX512"
    except (AttributeError, RuntimeError):
        return None


def _eager_cpu(x: torch.Tensor) -> bool:
    """``x`` is on the CPU, outside tracing, autocast and ONNX export: where the products may leave
    ``F.linear`` (a trace or export records plain ops; autocast picks its own dtypes)."""
    return (x.device.type == "cpu" and not torch.jit.is_tracing() and not torch.is_autocast_enabled("cpu")
            and not torch.onnx.is_in_onnx_export())


def _wants_grad(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> bool:
    """Autograd records ``F.linear(x, w, b)`` (grad mode on and an input that requires a gradient)."""
    return torch.is_grad_enabled() and (x.requires_grad or w.requires_grad or (b is not None and b.requires_grad))


@functools.cache
def onednn_enabled() -> bool:
    """Whether :func:`linear` runs its products on oneDNN.

    ``FIMP_ONEDNN=0`` never, ``FIMP_ONEDNN=1`` wherever this PyTorch build has oneDNN's linear;
    unset (default): where it has it and the CPU is an AMD one with AVX-512, where it was measured
    faster than MKL (whose code path there is about half as fast). On Intel CPUs MKL is Intel's own
    and on CPUs without AVX-512 it was not measured, so MKL is kept. Read once per process.
    """
    flag = os.environ.get("FIMP_ONEDNN", "").strip()
    if flag == "0":
        return False
    available = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    if flag == "1" or not available:
        return available
    return _has_avx512() is True and _cpu_vendor() == "AuthenticAMD"


@functools.cache
def gemm_enabled() -> bool:
    """Whether products may run on the C kernel ``gemm.c`` (:func:`kernel_product`; module docstring).

    ``FIMP_GEMM=0`` never, ``FIMP_GEMM=1`` wherever it builds (AVX2 + FMA); unset (default): on AMD
    CPUs without AVX-512, where it was measured faster than MKL (with AVX-512 oneDNN runs the
    products; on Intel CPUs MKL is Intel's own). Either way only where ``FIMP_KERNELS`` allows the C
    kernels and the kernel built (:func:`use_gemm` checks that per call). Read once per process.
    """
    flag = os.environ.get("FIMP_GEMM", "").strip()
    if flag in ("0", "1"):
        return flag == "1"
    return _has_avx512() is False and _cpu_vendor() == "AuthenticAMD"


#: the fewest rows, and input and output features, of a product on :func:`kernel_product`: smaller
#: ones stay on MKL (the kernel is written for the step's tall products; a call costs its packing)
GEMM_MIN_ROWS, GEMM_MIN_FEATURES = 256, 16


def _gemm_fits(m: int, k: int, n: int, *tensors: torch.Tensor | None) -> bool:
    """Whether the [m, k] x [k, n] product of these (float32, CPU) tensors runs on :func:`kernel_product`."""
    if m < GEMM_MIN_ROWS or k < GEMM_MIN_FEATURES or n < GEMM_MIN_FEATURES or torch.get_num_threads() != 1:
        return False
    if any(t is not None and (t.dtype != torch.float32 or t.device.type != "cpu") for t in tensors):
        return False
    if not gemm_enabled():
        return False
    from fimp.model.kernels import kernel

    return kernel("gemm") is not None


def kernel_product(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None, relu: bool = False,
                   keep: torch.Tensor | None = None, colsum: torch.Tensor | None = None) -> torch.Tensor:
    """``a @ b (+ bias)`` (then ReLU where ``relu``) for float32 CPU matrices ``a`` [m, k], ``b`` [k, n]
    of any strides, by the C kernel ``gemm.c`` (which must have built: see :func:`use_gemm`); a new
    contiguous [m, n] tensor. The sum over k runs in order, in blocks of 256 (MKL's order may differ:
    the values agree up to float rounding).

    ``keep`` [m, n] (rows contiguous): the result zeroed where ``keep`` is not > 0 (a ReLU's backward
    by the ReLU's output), in the same pass; ``colsum`` [n] (float32, contiguous): the result's column
    sums added into it (a bias gradient), also in the pass."""
    from fimp.model.kernels import kernel

    (m, k), n = a.shape, b.shape[-1]
    if b.shape[0] != k or k < 1:
        raise ValueError(f"kernel_product: shapes {tuple(a.shape)} and {tuple(b.shape)} do not chain")
    if keep is not None and (keep.shape != (m, n) or keep.dtype != torch.float32 or keep.stride(1) != 1):
        raise ValueError(f"kernel_product: keep must be a float32 [{m}, {n}] matrix with contiguous rows")
    if colsum is not None and (colsum.shape != (n,) or colsum.dtype != torch.float32 or not colsum.is_contiguous()):
        raise ValueError(f"kernel_product: colsum must be a contiguous float32 [{n}] vector")
    out = a.new_empty(m, n)
    if bias is not None:
        bias = bias.contiguous()
    lib = kernel("gemm")
    if lib is None:
        raise RuntimeError("kernel_product: the C kernel gemm.c is unavailable here")
    if lib.fimp_gemm_f32(m, n, k, a.data_ptr(), a.stride(0), a.stride(1), b.data_ptr(), b.stride(0), b.stride(1),
                         out.data_ptr(), n, None if bias is None else bias.data_ptr(), int(relu),
                         None if keep is None else keep.data_ptr(), 0 if keep is None else keep.stride(0),
                         None if colsum is None else colsum.data_ptr()):
        raise MemoryError(f"kernel_product: no memory for the panels of a [{k}, {n}] matrix")
    return out


def _product(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None, relu: bool = False) -> torch.Tensor:
    """``a @ b (+ bias)`` (ReLU in place where ``relu``): on :func:`kernel_product` where the product fits
    it (:func:`_gemm_fits`), else on MKL."""
    if _gemm_fits(a.shape[0], a.shape[1], b.shape[1], a, b, bias):
        return kernel_product(a, b, bias, relu)
    out = torch.mm(a, b) if bias is None else torch.addmm(bias, a, b)
    return out.relu_() if relu else out


def onednn_product(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None, post: str = "none") -> torch.Tensor:
    """``x @ w.T + b`` by oneDNN in one call, with ``post`` (oneDNN's name of a pointwise op, e.g.
    ``"relu"``) fused into it (its kernel compiled once per shape: give ``x`` a row count from
    :func:`bucket_rows` to reuse it)."""
    return torch.ops.mkldnn._linear_pointwise(x, w, b, post, [], "")


def bucket_rows(m: int) -> int:
    """``m`` rounded up to a multiple of 2**(floor(log2 m) - 4) (at least 256): 16 row counts per
    octave, at most 1/16 more rows."""
    q = max(256, 1 << max(0, m.bit_length() - 5))
    return -(-m // q) * q


def _rows_product(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, view_ok: bool = False) -> torch.Tensor:
    """``x @ w.T + b`` for contiguous ``x`` [m, k], ``w`` [n, k] on oneDNN over a fixed set of row
    counts, so that its compiled kernels are reused from batch to batch.

    ``m`` on the set (:func:`bucket_rows`): one call. Else, with ``view_ok`` and k <= n, the rows are
    copied into :func:`bucket_rows` rows (the extra ones zero) and the result is a view of the first
    ``m`` rows; otherwise the rows are cut into blocks of :data:`BLOCKS` whose outputs are copied
    into place, and the remainder (under 256 rows) goes to MKL.
    """
    m, k = x.shape
    pad = bucket_rows(m)
    if pad == m:
        return onednn_product(x, w, b)
    if view_ok and k <= w.shape[0]:
        return onednn_product(F.pad(x, (0, 0, 0, pad - m)), w, b)[:m]
    out = x.new_empty(m, w.shape[0])
    i = 0
    for blk in BLOCKS:
        while m - i >= blk:
            out[i:i + blk].copy_(onednn_product(x[i:i + blk], w, b))
            i += blk
    if i < m:
        if b is None:
            torch.mm(x[i:], w.t(), out=out[i:])
        else:
            torch.addmm(b, x[i:], w.t(), out=out[i:])
    return out


#: the weight gradient's oneDNN blocks hold about this many multiply-adds (rows x k x n), so that the
#: per-call overhead stays small next to the product: 1 024 rows at 64 x 256, 4 096 at 32 x 128
#: (measured: ~120 against ~70 GFLOP/s for MKL on the whole rows at C = 64, ~60 against ~45 at C = 32)
WGRAD_BLOCK_MACS = 1 << 24
#: the narrowest and widest side from which oneDNN's blocks beat MKL there (at 32 x 32 or 16 x 64 they do not)
WGRAD_MIN_SIDE, WGRAD_MIN_WIDE = 32, 96


def _weight_grad(g: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``g.T @ x`` ([n, m] x [m, k]) for contiguous ``g`` [m, n], ``x`` [m, k]: summed over blocks of
    rows on oneDNN (each a fixed-shape product of about :data:`WGRAD_BLOCK_MACS` multiply-adds, a power
    of two from 1 024 to 8 192 rows), the remaining rows on MKL; one MKL product where oneDNN is no faster."""
    (m, n), k = g.shape, x.shape[1]
    bs = 1 << min(13, max(10, round(math.log2(WGRAD_BLOCK_MACS / (k * n)))))
    blocks = m // bs
    if min(k, n) < WGRAD_MIN_SIDE or max(k, n) < WGRAD_MIN_WIDE or blocks < 2:
        return torch.mm(g.t(), x)
    # the wider side as oneDNN's weight operand ([out, B] x [B, in] -> out x in): the faster layout
    a, c = (g, x) if k > n else (x, g)
    acc = onednn_product(a[:bs].t(), c[:bs].t())
    for i in range(1, blocks):
        acc.add_(onednn_product(a[i * bs:(i + 1) * bs].t(), c[i * bs:(i + 1) * bs].t()))
    if blocks * bs < m:
        acc.addmm_(a[blocks * bs:].t(), c[blocks * bs:])
    return acc if k > n else acc.t()


class _OneDNNLinear(torch.autograd.Function):
    """:func:`_rows_product` with its gradients: input by oneDNN, weight and bias by MKL / a sum.
    Its output is never a view (autograd forbids in-place changes of a custom Function's views)."""

    @staticmethod
    def forward(ctx, x, w, b):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.has_bias = b is not None
        return _rows_product(x, w, b)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        g = g.contiguous()
        d_x = _rows_product(g, w.t().contiguous(), None, view_ok=True) if ctx.needs_input_grad[0] else None
        d_w = _weight_grad(g, x) if ctx.needs_input_grad[1] else None
        d_b = g.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return d_x, d_w, d_b


class _KernelLinear(torch.autograd.Function):
    """``F.linear`` on rows [m, k] with the forward and input-gradient products on :func:`kernel_product`;
    the weight gradient on MKL (``g^T x``: the kernel was not faster there), the bias's a column sum."""

    @staticmethod
    def forward(ctx, x, w, b):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.has_bias = b is not None
        return kernel_product(x, w.t(), b)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        g = g.contiguous()
        d_x = _product(g, w) if ctx.needs_input_grad[0] else None
        d_w = torch.mm(g.t(), x) if ctx.needs_input_grad[1] else None
        d_b = g.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return d_x, d_w, d_b


def use_gemm(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> bool:
    """Whether :func:`linear` runs ``F.linear(x, w, b)`` by :class:`_KernelLinear` / :func:`kernel_product`
    (float32 on the CPU, one torch thread, not under autocast, tracing or ONNX export, the shape on
    :func:`_gemm_fits`)."""
    if x.dim() < 2 or x.dtype != torch.float32 or not _eager_cpu(x):
        return False
    k = x.shape[-1]
    return _gemm_fits(x.numel() // max(1, k), k, w.shape[0], x, w, b)


def use_onednn(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, min_macs: int = MIN_MACS_PER_ROW) -> bool:
    """Whether :func:`linear` puts ``F.linear(x, w, b)`` on oneDNN (its docstring says when;
    ``min_macs``: the fewest multiply-adds per row)."""
    if x.dim() < 2 or not _eager_cpu(x):
        return False
    if x.dtype != torch.float32 or w.dtype != torch.float32 or (b is not None and b.dtype != torch.float32):
        return False
    return x.numel() >= BLOCKS[-1] * x.shape[-1] and w.shape[0] * w.shape[1] >= min_macs and onednn_enabled()


#: layers with at most this many input features take :class:`_NarrowLinear` under autograd on the CPU
NARROW_IN_FEATURES = 8


class _NarrowLinear(torch.autograd.Function):
    """``F.linear`` on rows [m, k] with few input features (pose MLPs: k = 2 or 4), its weight
    gradient computed as ``(x^T g)^T`` instead of ``g^T x``: MKL runs the [n, m] x [m, k] product of
    autograd's order at about a tenth of its speed when k is this small (measured on the 1-thread
    Zen 3 dev CPU, 25 600 rows, 4 -> 64 features: 3.7 against 0.35 ms). Same values up to rounding."""

    @staticmethod
    def forward(ctx, x, w, b):  # type: ignore[override]
        ctx.save_for_backward(x, w)
        ctx.has_bias = b is not None
        return F.linear(x, w, b)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        x, w = ctx.saved_tensors
        g = g.contiguous()
        d_x = torch.mm(g, w) if ctx.needs_input_grad[0] else None
        d_w = torch.mm(x.t(), g).t().contiguous() if ctx.needs_input_grad[1] else None
        d_b = g.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return d_x, d_w, d_b


def _narrow(x: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether :func:`linear` takes :class:`_NarrowLinear` (CPU, autograd on the weight, no autocast / tracing)."""
    return (w.shape[1] <= NARROW_IN_FEATURES and torch.is_grad_enabled() and w.requires_grad and x.dtype == w.dtype
            and _eager_cpu(x))


def linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear(x, w, b)``; on the CPU in float32 with at least :data:`BLOCKS`\\ [-1] rows and
    :data:`MIN_MACS_PER_ROW` multiply-adds per row its products on oneDNN where :func:`onednn_enabled`
    (module docstring); layers of at most :data:`NARROW_IN_FEATURES` inputs under autograd by
    :class:`_NarrowLinear`. Not under autocast, tracing or ONNX export (plain ``F.linear`` there)."""
    if not use_onednn(x, w, b):
        if _narrow(x, w):
            rows = x.reshape(-1, x.shape[-1])
            return _NarrowLinear.apply(rows, w, b).view(*x.shape[:-1], w.shape[0])
        if use_gemm(x, w, b):
            rows = x.reshape(-1, x.shape[-1])
            y = _KernelLinear.apply(rows, w, b) if _wants_grad(x, w, b) else kernel_product(rows, w.t(), b)
            return y.view(*x.shape[:-1], w.shape[0])
        return F.linear(x, w, b)
    rows = x.reshape(-1, x.shape[-1]).contiguous()
    w = w.contiguous()
    m, n = rows.shape[0], w.shape[0]
    if not _wants_grad(x, w, b):
        return _rows_product(rows, w, b, view_ok=True).view(*x.shape[:-1], n)
    pad = bucket_rows(m)
    if pad != m and rows.shape[1] <= n:
        # zero rows up to a row count of the set (copying the narrower side, the input), sliced off
        # again outside the Function; their gradient rows are zero and drop out of the weight's
        y = _OneDNNLinear.apply(F.pad(rows, (0, 0, 0, pad - m)), w, b)[:m]
    else:
        y = _OneDNNLinear.apply(rows, w, b)
    return y.view(*x.shape[:-1], n)


class _OneDNNFeedForward(torch.autograd.Function):
    """``relu(x W1^T + b1) W2^T + b2`` on rows whose count is on :func:`bucket_rows`' set: both
    products (the ReLU fused into the first) and both input gradients on oneDNN, the weight
    gradients by :func:`_weight_grad`. The hidden layer never leaves the Function, so padded rows
    cost only copies of the narrow input and output."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2):  # type: ignore[override]
        hid = onednn_product(x, w1, b1, post="relu")
        ctx.save_for_backward(x, hid, w1, w2)
        return onednn_product(hid, w2, b2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        x, hid, w1, w2 = ctx.saved_tensors
        g = g.contiguous()
        d_hid = onednn_product(g, w2.t().contiguous())
        torch.ops.aten.threshold_backward.grad_input(d_hid, hid, 0, grad_input=d_hid)  # the ReLU's, in place
        d_x = onednn_product(d_hid, w1.t().contiguous()) if ctx.needs_input_grad[0] else None
        return d_x, _weight_grad(d_hid, x), d_hid.sum(0), _weight_grad(g, hid), g.sum(0)


class _FeedForward(torch.autograd.Function):
    """``relu(x W1^T + b1) W2^T + b2`` on rows [m, k] by MKL as one autograd node: the ReLU in place
    on the hidden layer, its backward in place on the hidden gradient, every gradient product in the
    order that needs no transposed copy. The same products as the three autograd nodes of
    ``F.linear -> F.relu -> F.linear``, without their copy and allocations of [m, 4C] tensors
    (measured at C = 64 on 19 200 rows, 1-thread Zen 3: forward + backward about 62 -> 60 ms).
    The forward and input-gradient products go to :func:`kernel_product` where they fit it
    (:func:`_product`; the first one's ReLU then in its tiles, and the hidden gradient's product also
    applies the ReLU's backward and sums the first bias's gradient in its tiles)."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2):  # type: ignore[override]
        hid = _product(x, w1.t(), b1, relu=True)
        ctx.save_for_backward(x, hid, w1, w2)
        return _product(hid, w2.t(), b2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):  # type: ignore[override]
        x, hid, w1, w2 = ctx.saved_tensors
        g = g.contiguous()
        if _gemm_fits(g.shape[0], g.shape[1], w2.shape[1], g, w2):
            # the ReLU's backward (by its output) and the first bias's gradient inside the product's pass
            d_b1 = g.new_zeros(w2.shape[1])
            d_hid = kernel_product(g, w2, keep=hid, colsum=d_b1)
        else:
            d_hid = torch.mm(g, w2)
            torch.ops.aten.threshold_backward.grad_input(d_hid, hid, 0, grad_input=d_hid)  # the ReLU's, in place
            d_b1 = d_hid.sum(0)
        d_x = _product(d_hid, w1) if ctx.needs_input_grad[0] else None
        return d_x, torch.mm(d_hid.t(), x), d_b1, torch.mm(g.t(), hid), g.sum(0)


def feed_forward(x: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """``F.linear(F.relu(F.linear(x, w1, b1)), w2, b2)`` (the transformer feed-forward); where
    :func:`use_onednn` allows (any width: the padding costs only the narrow input and output) as
    one oneDNN Function over :func:`bucket_rows` rows; else on the CPU under autograd (float32 /
    float64, no autocast or tracing) as one MKL Function (:class:`_FeedForward`); else those three calls."""
    if not use_onednn(x, w1, b1, min_macs=0) or b1 is None or b2 is None:
        if (b1 is not None and b2 is not None and torch.is_grad_enabled()
                and x.dtype in (torch.float32, torch.float64) and x.dtype == w1.dtype == w2.dtype and _eager_cpu(x)):
            rows = x.reshape(-1, x.shape[-1])
            return _FeedForward.apply(rows, w1, b1, w2, b2).view(*x.shape[:-1], w2.shape[0])
        return F.linear(F.relu(F.linear(x, w1, b1), inplace=True), w2, b2)  # in place: a fresh hidden layer
    rows = x.reshape(-1, x.shape[-1]).contiguous()
    m = rows.shape[0]
    pad = bucket_rows(m)
    if pad != m:  # zero rows, sliced off again: their output gradient is zero, so they add nothing
        rows = F.pad(rows, (0, 0, 0, pad - m))
    y = _OneDNNFeedForward.apply(rows, w1.contiguous(), b1, w2.contiguous(), b2)
    return (y[:m] if pad != m else y).view(*x.shape[:-1], w2.shape[0])


class Linear(nn.Linear):
    """``nn.Linear`` (same parameters and state-dict keys) that runs :func:`linear` when ``fast``."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.fast = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fast:
            return linear(x, self.weight, self.bias)
        return F.linear(x, self.weight, self.bias)
