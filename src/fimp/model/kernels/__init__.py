"""Optional C kernels for the CPU training path, compiled on first use with the system C compiler.

``listed.c``: the listed agent-agent attention (:func:`fimp.model.layers.listed_attention`);
``short.c``: the attention over the Z zones (:func:`fimp.model.layers.short_attention`);
``steps.c``: the masked attention over the motion encoder's history steps (:func:`fimp.model.layers.step_attention`);
``norm.c``: LayerNorm's forward and backward (:class:`fimp.model.layers.LayerNorm`; with the ReLU after it
fused in, :meth:`fimp.model.layers.MLP.hidden`);
``dropout.c``: dropout's mask, output and backward in one pass each (:class:`fimp.model.layers.Dropout`);
``gemm.c``: float32 matrix products of the linear layers on AVX2 + FMA (:func:`fimp.model.linear.kernel_product`;
it does not build on a CPU without them, and the layers then stay on MKL); ``keys.c``: the lane attention's
absorbed form over key chunks (:class:`fimp.model.layers._ChunkedKeyAttention`), forward and backward, on the
same tile (``tile.h``);
``gru.c``: the GRU gates of every step of :func:`fimp.model.future.zone_gru` under autograd, forward
and backward (its float sigmoid / tanh on the vectorizable exp of ``vexp.h``); ``softmax.h``: the
softmax backward shared by ``listed.c`` and ``short.c``. Plain C99 (no PyTorch headers, so each compiles in about a second), loaded
with :mod:`ctypes` and called on the tensors' memory. Where no compiler is found, a compile fails,
or ``FIMP_KERNELS=0`` is set, the model uses its PyTorch implementation of the same function;
nothing else changes.

The shared library is built with ``-O3 -march=native -fno-trapping-math`` into ``$FIMP_KERNEL_CACHE`` (default
``~/.cache/fimp/kernels``), under a name that hashes the source (with the headers), the flags, the compiler's version
and this CPU's feature flags, so a cache shared between machines never loads a binary built for
another CPU.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["KERNELS", "kernel", "kernel_failure", "kernels_enabled", "kernel_cache_dir", "KernelUnavailable"]

log = logging.getLogger(__name__)

_HERE = Path(__file__).resolve().parent
# -fno-trapping-math: the compiler may evaluate both sides of a float select (no FP traps are
# used), without which the exp of vexp.h does not vectorize
_FLAGS = ("-O3", "-march=native", "-fno-trapping-math", "-std=c99", "-shared", "-fPIC")


class KernelUnavailable(RuntimeError):
    """A kernel could not be built or loaded (the reason is the message)."""


def kernel_cache_dir() -> Path:
    """Where compiled kernels are kept: ``$FIMP_KERNEL_CACHE`` or ``~/.cache/fimp/kernels``."""
    env = os.environ.get("FIMP_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fimp" / "kernels"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _build(name: str) -> Path:
    """Compile ``<name>.c`` (once per source / flags / compiler / CPU) and return the library's path."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise KernelUnavailable("no C compiler (cc, gcc or clang) on PATH")
    # the headers it may include are part of its source (a changed header builds a new library)
    source = b"".join(p.read_bytes() for p in [_HERE / f"{name}.c", *sorted(_HERE.glob("*.h"))])
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as err:
        raise KernelUnavailable(f"{cc} --version failed: {err}") from err
    key = hashlib.sha256(b"\0".join([source, " ".join(_FLAGS).encode(), version.encode(), _cpu_flags().encode()]))
    out_dir = kernel_cache_dir()
    lib = out_dir / f"{name}-{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    try:
        res = subprocess.run([cc, *_FLAGS, str(_HERE / f"{name}.c"), "-o", tmp, "-lm"],
                             capture_output=True, text=True, timeout=300)
        if res.returncode != 0:
            raise KernelUnavailable(f"{cc} failed on {name}.c: {res.stderr.strip()[:500]}")
        os.replace(tmp, lib)  # atomic: concurrent builders (DDP ranks) never load a half-written file
    except (OSError, subprocess.SubprocessError) as err:
        raise KernelUnavailable(f"compiling {name}.c failed: {err}") from err
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


_P = ctypes.c_void_p
_I = ctypes.c_int64

#: argument types of every exported function, per kernel: (name, pointer / int / real pattern)
_SIGNATURES = {
    "listed": {"fimp_listed_forward": "PPPPPPPIIIIRPP", "fimp_listed_backward": "PPPPPPPPIIIIRPPPP"},
    "short": {"fimp_short_forward": "PIIIIRPP", "fimp_short_backward": "PPPIIIIRP"},
    "steps": {"fimp_steps_forward": "PIIPPIIPIIIIIRPP", "fimp_steps_backward": "PPIIPPIIPIIIIIRPPP"},
    "norm": {"fimp_norm_forward": "PPPRIIIPPP", "fimp_norm_backward": "PPPPPPIIPPP"},
    "dropout": {"fimp_dropout_forward": "PPPPIURUU", "fimp_dropout_backward": "PPIRP"},
    "gru": {"fimp_gru_forward": "PIPPIIIPIP", "fimp_gru_backward": "PIPPPIIIPPII"},
    "gemm": {"fimp_gemm": "IIIPIIPIIPIPIPIP"},
    "keys": {"fimp_keys_forward": "IIIIPPPPRPP", "fimp_keys_backward": "IIIIPPPPPPRPP"},
}
#: kernels built for float only (the others export an _f32 and an _f64 version of each function)
_FLOAT_ONLY = frozenset({"gemm", "keys"})
#: what each kernel computes, for the log line of a fallback
_WHAT = {"listed": "the listed attention", "short": "the zone attention", "steps": "the step attention", "norm": "LayerNorm", "dropout": "dropout", "gru": "the GRU gates",
         "gemm": "the linear layers' products", "keys": "the lane attention"}


def _declare(lib: ctypes.CDLL, name: str) -> ctypes.CDLL:
    for suf, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double))[:1 if name in _FLOAT_ONLY else 2]:
        for fn_name, pattern in _SIGNATURES[name].items():
            fn = getattr(lib, f"{fn_name}_{suf}")
            fn.argtypes = [{"P": _P, "I": _I, "U": ctypes.c_uint64, "R": real}[ch] for ch in pattern]
            fn.restype = ctypes.c_int
    return lib


#: the kernels, by name
KERNELS = tuple(_SIGNATURES)
_FAILURES: dict[str, str] = {}


def kernels_enabled() -> bool:
    """False where ``FIMP_KERNELS`` switches the kernels off (0 / false / no / off)."""
    return os.environ.get("FIMP_KERNELS", "1").strip().lower() not in ("0", "false", "no", "off")


def kernel_failure(name: str) -> str | None:
    """Why :func:`kernel` returned None for ``name`` (after it was called), or None."""
    return _FAILURES.get(name)


@functools.cache
def kernel(name: str) -> ctypes.CDLL | None:
    """The compiled kernel ``name`` (one of :data:`KERNELS`), or None (PyTorch fallback) where it is
    unavailable. Built at most once per process; a failure is logged once at INFO level, with its
    reason."""
    _FAILURES.pop(name, None)
    if not kernels_enabled():
        _FAILURES[name] = "switched off by FIMP_KERNELS"
        return None
    try:
        return _declare(ctypes.CDLL(str(_build(name))), name)
    except (KernelUnavailable, OSError, AttributeError) as err:
        _FAILURES[name] = str(err)
        log.info("fimp: C kernel for %s unavailable (%s); using the PyTorch version", _WHAT[name], err)
        return None

