"""Process-wide allocator setting for CPU work with large tensors (glibc only)."""

from __future__ import annotations

__all__ = ["tune_glibc_malloc"]


def tune_glibc_malloc() -> bool:
    """Keep freed large blocks in the process instead of returning them to the OS (glibc only).

    By default glibc serves every allocation above 32 MB with a fresh ``mmap`` and unmaps it on
    free, so a CPU training step page-faults (and the kernel zeroes) every large activation
    again on each step. Raising ``M_MMAP_THRESHOLD`` / ``M_TRIM_THRESHOLD`` removes most of
    that system time; it is what tcmalloc or jemalloc would give. Measured on the 2-core dev
    machine (1 thread, C = 32, batches of 16 `bench-dense` scenes, ~680 agents): 3.10 -> 2.58
    CPU s per training step. The price: memory freed after a peak stays mapped in the process.
    Returns True when applied (False off glibc).
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, 1 << 30) == 1
        # 1 GB each: mallopt takes a C int (a larger value wraps, and a trim threshold of 0 would
        # return every freed top block at once: the opposite of the intent)
        return bool(ok and libc.mallopt(m_trim_threshold, 1 << 30) == 1)
    except (OSError, AttributeError):
        return False
