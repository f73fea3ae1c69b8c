"""fimp.model.linear: F.linear with its CPU products on oneDNN (same function up to float rounding)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from fimp.model import linear as lin

needs_onednn = pytest.mark.skipif(
    not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")),
    reason="this PyTorch build has no oneDNN linear (torch.ops.mkldnn._linear_pointwise)",
)


@pytest.fixture
def onednn(monkeypatch):
    """oneDNN on, whatever the CPU (FIMP_ONEDNN=1), for one test."""
    monkeypatch.setenv("FIMP_ONEDNN", "1")
    lin.onednn_enabled.cache_clear()
    yield
    lin.onednn_enabled.cache_clear()


def test_env_switch_turns_onednn_off(monkeypatch):
    monkeypatch.setenv("FIMP_ONEDNN", "0")
    lin.onednn_enabled.cache_clear()
    try:
        assert lin.onednn_enabled() is False
        x, w = torch.randn(3000, 64), torch.randn(32, 64)
        assert torch.equal(lin.linear(x, w), F.linear(x, w))  # the plain op itself, bitwise
    finally:
        lin.onednn_enabled.cache_clear()


def test_default_is_amd_with_avx512_only(monkeypatch):
    """Unset FIMP_ONEDNN: on only where oneDNN was measured faster (AMD with AVX-512), never on Intel."""
    monkeypatch.delenv("FIMP_ONEDNN", raising=False)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    available = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    try:
        for vendor, want in (("AuthenticAMD", available), ("GenuineIntel", False), ("", False)):
            monkeypatch.setattr(lin, "_cpu_vendor", lambda v=vendor: v)
            lin.onednn_enabled.cache_clear()
            assert lin.onednn_enabled() is want, vendor
        monkeypatch.setattr(lin, "_cpu_vendor", lambda: "AuthenticAMD")
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
        lin.onednn_enabled.cache_clear()
        assert lin.onednn_enabled() is False
    finally:
        lin.onednn_enabled.cache_clear()


def test_bucket_bounds_the_row_counts():
    for m in [1, 100, 255, 256, 257, 3840, 12800, 19200, 19201, 115200, 310174]:
        p = lin.bucket_rows(m)
        assert p >= m and p >= 256
        assert p <= max(m * (1 + 1 / 16), m + 255)  # 1/16 more, or under one block of 256
    # a batch whose rows drift between 10 000 and 20 000 compiles at most ~2 x 16 kernels per layer
    assert len({lin.bucket_rows(m) for m in range(10_000, 20_001)}) <= 34


@needs_onednn
@pytest.mark.parametrize("m", [100, 256, 3840, 5000, 19213])
@pytest.mark.parametrize("k,n", [(16, 64), (64, 256), (256, 64), (128, 64)])
def test_linear_equals_f_linear_with_gradients(onednn, m, k, n):
    torch.manual_seed(m + k)
    x = torch.randn(m, k, dtype=torch.float32, requires_grad=True)
    w = torch.randn(n, k, requires_grad=True)
    b = torch.randn(n, requires_grad=True)
    g = torch.randn(m, n)
    y = lin.linear(x, w, b)
    ref = F.linear(x, w, b)
    assert y.shape == ref.shape and y.is_contiguous()
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    got = torch.autograd.grad(y, (x, w, b), g)
    want = torch.autograd.grad(ref, (x, w, b), g)
    for a, e in zip(got, want, strict=True):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=2e-3)


@needs_onednn
def test_linear_without_bias_3d_input_and_inplace_use(onednn):
    """A 3-D input, no bias, and an in-place ReLU on the output (as nn.ReLU(inplace=True) does)."""
    torch.manual_seed(0)
    x = torch.randn(40, 123, 64, requires_grad=True)
    w = torch.randn(256, 64, requires_grad=True)  # 4 920 rows, padded to 5 120
    y = torch.relu_(lin.linear(x, w))
    ref = torch.relu(F.linear(x, w))
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    (y.square().sum()).backward()
    gx, gw = x.grad.clone(), w.grad.clone()
    x.grad = w.grad = None
    ref.square().sum().backward()
    torch.testing.assert_close(gx, x.grad, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(gw, w.grad, rtol=1e-4, atol=1e-2)
    with torch.no_grad():
        torch.testing.assert_close(lin.linear(x, w), F.linear(x, w), rtol=1e-5, atol=1e-4)


@needs_onednn
def test_linear_keeps_plain_path_where_it_must(onednn):
    """float64, autocast, few rows and narrow layers stay on F.linear (bitwise the same)."""
    x64, w64 = torch.randn(3000, 64, dtype=torch.float64), torch.randn(128, 64, dtype=torch.float64)
    assert torch.equal(lin.linear(x64, w64), F.linear(x64, w64))
    x, w = torch.randn(10, 64), torch.randn(128, 64)
    assert torch.equal(lin.linear(x, w), F.linear(x, w))
    narrow = torch.randn(128, 32)  # 32 x 128 < MIN_MACS_PER_ROW: the C = 32 feed-forward stays on MKL
    xn = torch.randn(3000, 32)
    assert 32 * 128 < lin.MIN_MACS_PER_ROW and torch.equal(lin.linear(xn, narrow), F.linear(xn, narrow))
    xb = torch.randn(3000, 64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert lin.linear(xb, w).dtype == torch.bfloat16


def test_linear_module_is_nn_linear_with_the_same_keys():
    torch.manual_seed(0)
    a, plain = lin.Linear(8, 4), nn.Linear(8, 4)
    plain.load_state_dict(a.state_dict())
    assert isinstance(a, nn.Linear) and list(a.state_dict()) == ["weight", "bias"]
    x = torch.randn(5, 8)
    assert torch.equal(a(x), plain(x))  # fast off: F.linear itself
    a.fast = True
    torch.testing.assert_close(a(x), plain(x))


@needs_onednn
@pytest.mark.parametrize("rows", [256, 300])  # 300: the state padded to 512 rows for oneDNN
def test_gru_kernel_with_onednn_state_products_equals_nn_gru(onednn, monkeypatch, rows):
    """The GRU-gate kernel with its hidden-state products on oneDNN (float32) gives nn.GRU's outputs
    and gradients, and that path ran."""
    from fimp.model import future, kernels

    if kernels.kernel("gru") is None:
        pytest.skip("no C compiler here: the GRU loop runs its PyTorch version")
    used = []
    real = future.use_onednn
    monkeypatch.setattr(future, "use_onednn", lambda *a: used.append(real(*a)) or used[-1])
    torch.manual_seed(3)
    gru = torch.nn.GRU(64, 64, batch_first=True)  # [192, 64] state weights: on oneDNN
    x = torch.randn(rows, 2, 64, requires_grad=True)
    h0 = torch.randn(rows, 64, requires_grad=True)
    got = future.zone_gru(gru, x, h0, 3, fast=True)
    assert used == [True]
    want = gru(x.repeat_interleave(3, 1), h0[None])[0]
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    g = torch.randn(want.shape)
    inputs = (x, h0, *gru.parameters())
    for a, b in zip(torch.autograd.grad((got * g).sum(), inputs), torch.autograd.grad((want * g).sum(), inputs),
                    strict=True):
        assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max())


@needs_onednn
@pytest.mark.parametrize("rows", [300, 4096, 19200])  # padded to 304 / on the set / padded to 19 456
def test_feed_forward_equals_linear_relu_linear(onednn, rows):
    """The fused feed-forward (both products and input gradients on oneDNN, the ReLU fused, the
    hidden layer kept inside one Function) gives F.linear(relu(F.linear(x))): output, input
    gradient and all four parameter gradients, also with zero-padded rows and a 3-D input."""
    g = torch.Generator().manual_seed(rows)
    w1, b1 = torch.randn(128, 32, generator=g) / 6, torch.randn(128, generator=g)
    w2, b2 = torch.randn(32, 128, generator=g) / 11, torch.randn(32, generator=g)
    params = [p.requires_grad_() for p in (w1, b1, w2, b2)]
    x = torch.randn(rows // 4, 4, 32, generator=g, requires_grad=True)
    weight = torch.randn(rows // 4, 4, 32, generator=g)
    out = lin.feed_forward(x, *params)
    assert type(out.grad_fn).__name__ != "AddmmBackward0"  # the oneDNN Function ran
    ref = F.linear(F.relu(F.linear(x, w1, b1)), w2, b2)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-5, rtol=1e-5)
    grads = torch.autograd.grad((out * weight).sum(), [x, *params])
    refs = torch.autograd.grad((ref * weight).sum(), [x, *params])
    for name, got, want in zip(["x", "w1", "b1", "w2", "b2"], grads, refs, strict=True):
        assert torch.allclose(got, want, atol=1e-3, rtol=1e-4), name


def test_feed_forward_stays_plain_where_onednn_does_not_run(monkeypatch):
    monkeypatch.setenv("FIMP_ONEDNN", "0")
    monkeypatch.setattr(lin, "gemm_enabled", lambda: False)  # MKL's products: bitwise F.linear's (the kernel's: below)
    lin.onednn_enabled.cache_clear()
    try:
        x, w1, b1, w2, b2 = torch.randn(3000, 16), torch.randn(64, 16), torch.randn(64), torch.randn(16, 64), torch.randn(16)
        assert torch.equal(lin.feed_forward(x, w1, b1, w2, b2), F.linear(F.relu(F.linear(x, w1, b1)), w2, b2))
    finally:
        lin.onednn_enabled.cache_clear()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(300, 4), (6, 7, 2), (50, 8)])
def test_narrow_input_linear_equals_f_linear_with_gradients(dtype, shape, monkeypatch):
    """Layers of at most NARROW_IN_FEATURES inputs run _NarrowLinear under autograd (its weight
    gradient in the other product order): the same output and gradients as F.linear; wider
    layers, and the same layer without autograd, stay on F.linear."""
    monkeypatch.setenv("FIMP_ONEDNN", "0")
    lin.onednn_enabled.cache_clear()
    try:
        torch.manual_seed(0)
        calls = []
        orig = lin._NarrowLinear.apply
        monkeypatch.setattr(lin._NarrowLinear, "apply", lambda *a: calls.append(1) or orig(*a))
        x = torch.randn(*shape, dtype=dtype, requires_grad=True)
        w = torch.randn(64, shape[-1], dtype=dtype, requires_grad=True)
        b = torch.randn(64, dtype=dtype, requires_grad=True)
        g = torch.randn(*shape[:-1], 64, dtype=dtype)
        y = lin.linear(x, w, b)
        assert calls == [1] and y.shape == (*shape[:-1], 64)
        got = torch.autograd.grad(y, (x, w, b), g)
        want_y = F.linear(x, w, b)
        want = torch.autograd.grad(want_y, (x, w, b), g)
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(y, want_y, atol=tol, rtol=tol)
        for a, e in zip(got, want, strict=True):
            torch.testing.assert_close(a, e, atol=tol * 10, rtol=tol)
        with torch.no_grad():
            lin.linear(x, w, b)
        lin.linear(torch.randn(30, 16, dtype=dtype), torch.randn(8, 16, dtype=dtype, requires_grad=True))
        assert calls == [1]
        assert torch.autograd.gradcheck(lambda a, c: lin.linear(a, c), (x.detach()[:3].double().requires_grad_(),
                                                                      w.detach().double().requires_grad_()))
    finally:
        lin.onednn_enabled.cache_clear()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mkl_feed_forward_equals_linear_relu_linear_with_gradients(dtype, monkeypatch):
    """Without oneDNN, under autograd, feed_forward is one MKL Function (_FeedForward): the same
    output, input gradient and four parameter gradients as F.linear(relu(F.linear(x))), on a 3-D
    input with hidden units that are exactly 0 (their gradient must not pass); without autograd
    it is the plain ops."""
    monkeypatch.setenv("FIMP_ONEDNN", "0")
    lin.onednn_enabled.cache_clear()
    try:
        g = torch.Generator().manual_seed(5)
        w1, b1 = torch.randn(64, 16, generator=g, dtype=dtype), torch.randn(64, generator=g, dtype=dtype)
        w1[:8] = 0.0
        b1[:8] = 0.0  # hidden units 0..7 are exactly 0 for every row: the ReLU's gradient there is 0
        w2, b2 = torch.randn(16, 64, generator=g, dtype=dtype), torch.randn(16, generator=g, dtype=dtype)
        params = [p.requires_grad_() for p in (w1, b1, w2, b2)]
        x = torch.randn(20, 7, 16, generator=g, dtype=dtype, requires_grad=True)
        weight = torch.randn(20, 7, 16, generator=g, dtype=dtype)
        out = lin.feed_forward(x, *params)
        assert type(out.grad_fn).__name__ == "ViewBackward0"
        assert "FeedForward" in type(out.grad_fn.next_functions[0][0]).__name__
        ref = F.linear(F.relu(F.linear(x, w1, b1)), w2, b2)
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(out, ref, atol=tol, rtol=tol)
        grads = torch.autograd.grad((out * weight).sum(), [x, *params])
        refs = torch.autograd.grad((ref * weight).sum(), [x, *params])
        for name, got, want in zip(["x", "w1", "b1", "w2", "b2"], grads, refs, strict=True):
            torch.testing.assert_close(got, want, atol=tol * 100, rtol=tol, msg=name)
        assert torch.all(grads[1][:8] == 0) and torch.all(grads[2][:8] == 0)
        with torch.no_grad():
            plain = lin.feed_forward(x, *params)
        assert plain.grad_fn is None and torch.equal(plain, F.linear(F.relu(F.linear(x, w1, b1)), w2, b2))
    finally:
        lin.onednn_enabled.cache_clear()


# --- the C matrix kernel (kernels/gemm.c) --------------------------------------------------------


@pytest.fixture
def gemm(monkeypatch):
    """The C matrix kernel on, one torch thread (where it runs), for one test; skips where it cannot build."""
    from fimp.model import kernels

    if kernels.kernel("gemm") is None:
        pytest.skip(f"the C matrix kernel is unavailable on this machine: {kernels.kernel_failure('gemm')}")
    monkeypatch.setattr(lin, "gemm_enabled", lambda: True)
    monkeypatch.setenv("FIMP_ONEDNN", "0")
    lin.onednn_enabled.cache_clear()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    lin.onednn_enabled.cache_clear()


@pytest.mark.parametrize("m,k,n", [(1, 1, 1), (6, 16, 16), (7, 64, 40), (300, 64, 256), (257, 96, 20), (511, 300, 17),
                                   (97, 513, 33), (1000, 256, 64)])
def test_kernel_product_equals_the_float64_product(gemm, m, k, n):
    """a @ b (+ bias) (ReLU) for every layout the layers pass: b as the transposed weight (packed),
    as a row-major matrix (read in place where n is a multiple of 16), a contiguous, transposed or a
    column slice; edge tiles of rows (m % 6) and columns (n % 16); sums longer than one block (k > 256)."""
    g = torch.Generator().manual_seed(m * 31 + k)
    base = torch.randn(m, 2 * k, generator=g)
    w = torch.randn(n, k, generator=g)
    bias = torch.randn(n, generator=g)
    for a in (base[:, :k].contiguous(), base[:, ::2], torch.randn(k, m, generator=g).t()):
        for b in (w.t(), w.t().contiguous()):
            ref = a.double() @ b.double()
            scale = float(ref.abs().max()) + 1.0
            for bb, relu in ((None, False), (bias, False), (bias, True)):
                want = ref if bb is None else ref + bb.double()
                want = want.relu() if relu else want
                got = lin.kernel_product(a, b, bb, relu)
                assert got.shape == (m, n) and got.is_contiguous() and got.dtype == torch.float32
                assert float((got.double() - want).abs().max()) < 1e-6 * scale * max(1.0, k ** 0.5), (a.stride(), b.stride())
                if relu:
                    assert bool((got >= 0).all())
            # a ReLU's backward by a [m, n] output (0 entries cut too) and the column sums, in the same pass
            keep = torch.randn(m, n, generator=g).clamp_min_(0.0)
            keep[:, : n // 2 + 1] = keep[:, : n // 2 + 1].round()
            start = torch.randn(n, generator=g)
            colsum = start.clone()
            got = lin.kernel_product(a, b, keep=keep, colsum=colsum)
            want = torch.where(keep > 0, ref, torch.zeros((), dtype=torch.float64))
            assert float((got.double() - want).abs().max()) < 1e-6 * scale * max(1.0, k ** 0.5)
            assert bool((got[keep <= 0] == 0).all())
            torch.testing.assert_close(colsum.double(), start.double() + want.sum(0), rtol=1e-5,
                                       atol=1e-5 * scale * max(1.0, (k * m) ** 0.5))
    with pytest.raises(ValueError, match="do not chain"):
        lin.kernel_product(torch.randn(4, 3), torch.randn(5, 2))
    with pytest.raises(ValueError, match="keep must be"):
        lin.kernel_product(torch.randn(4, 3), torch.randn(3, 2), keep=torch.ones(2, 4).t())
    with pytest.raises(ValueError, match="colsum must be"):
        lin.kernel_product(torch.randn(4, 3), torch.randn(3, 2), colsum=torch.zeros(3))


@pytest.mark.parametrize("shape", [(300, 64), (7, 61, 96)])
def test_linear_on_the_kernel_equals_f_linear_with_gradients(gemm, shape, monkeypatch):
    """With the kernel on (one thread, float32, >= GEMM_MIN_ROWS rows) linear runs _KernelLinear:
    the same output and input / weight / bias gradients as F.linear; without autograd the kernel's
    product alone, the same values."""
    calls = []
    orig = lin.kernel_product
    monkeypatch.setattr(lin, "kernel_product", lambda *a, **kw: calls.append(a[0].shape) or orig(*a, **kw))
    torch.manual_seed(1)
    x = torch.randn(*shape, requires_grad=True)
    w = torch.randn(48, shape[-1], requires_grad=True)
    b = torch.randn(48, requires_grad=True)
    g = torch.randn(*shape[:-1], 48)
    y = lin.linear(x, w, b)
    assert type(y.grad_fn.next_functions[0][0]).__name__ == "_KernelLinearBackward"
    ref = F.linear(x, w, b)
    torch.testing.assert_close(y, ref, rtol=1e-5, atol=1e-4)
    for got, want in zip(torch.autograd.grad(y, (x, w, b), g), torch.autograd.grad(ref, (x, w, b), g), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-3)
    rows = x.numel() // shape[-1]
    assert calls == [(rows, shape[-1]), (rows, 48)]  # the forward product and the input gradient's
    with torch.no_grad():
        torch.testing.assert_close(lin.linear(x, w, b), ref, rtol=1e-5, atol=1e-4)
    assert len(calls) == 3


def test_kernel_stays_off_where_it_must(gemm, monkeypatch):
    """Two torch threads, float64, fewer than GEMM_MIN_ROWS rows or GEMM_MIN_FEATURES features, autocast:
    F.linear itself (bitwise); FIMP_GEMM and the CPU decide gemm_enabled."""
    x, w = torch.randn(3000, 64, requires_grad=True), torch.randn(64, 64, requires_grad=True)
    assert lin.use_gemm(x, w, None)
    for xx, ww in ((x[:100], w), (x[:, :8], w[:, :8]), (x.double(), w.double()), (x, w[:8])):
        assert not lin.use_gemm(xx, ww, None)
        assert torch.equal(lin.linear(xx, ww), F.linear(xx, ww))
    torch.set_num_threads(2)
    assert not lin.use_gemm(x, w, None) and torch.equal(lin.linear(x, w), F.linear(x, w))
    torch.set_num_threads(1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not lin.use_gemm(x, w, None) and lin.linear(x, w).dtype == torch.bfloat16
    monkeypatch.undo()  # the real gemm_enabled
    for flag, cap, vendor, want in (("0", "AVX2", "AuthenticAMD", False), ("1", "AVX512", "GenuineIntel", True),
                                    ("", "AVX2", "AuthenticAMD", True), ("", "AVX512", "AuthenticAMD", False),
                                    ("", "AVX2", "GenuineIntel", False)):
        monkeypatch.setenv("FIMP_GEMM", flag)
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda c=cap: c)
        monkeypatch.setattr(lin, "_cpu_vendor", lambda v=vendor: v)
        lin.gemm_enabled.cache_clear()
        assert lin.gemm_enabled() is want, (flag, cap, vendor)
    lin.gemm_enabled.cache_clear()


def test_feed_forward_on_the_kernel_equals_linear_relu_linear(gemm):
    """_FeedForward with its forward and input-gradient products on the kernel (the first ReLU in
    its tiles): the same output and gradients as the plain ops, dead hidden units passing none."""
    g = torch.Generator().manual_seed(3)
    w1, b1 = torch.randn(256, 64, generator=g) * 0.1, torch.randn(256, generator=g)
    w1[:8], b1[:8] = 0.0, -1.0  # hidden units 0..7 dead for every row
    w2, b2 = torch.randn(64, 256, generator=g) * 0.1, torch.randn(64, generator=g)
    params = [p.requires_grad_() for p in (w1, b1, w2, b2)]
    x = torch.randn(5, 131, 64, generator=g, requires_grad=True)
    weight = torch.randn(5, 131, 64, generator=g)
    assert lin._gemm_fits(5 * 131, 64, 256, x, w1)
    out = lin.feed_forward(x, *params)
    assert "_FeedForward" in type(out.grad_fn.next_functions[0][0]).__name__
    ref = F.linear(F.relu(F.linear(x, w1, b1)), w2, b2)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-4)
    grads = torch.autograd.grad((out * weight).sum(), [x, *params])
    refs = torch.autograd.grad((ref * weight).sum(), [x, *params])
    for name, got, want in zip(["x", "w1", "b1", "w2", "b2"], grads, refs, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3, msg=name)
    assert torch.all(grads[1][:8] == 0) and torch.all(grads[2][:8] == 0)
