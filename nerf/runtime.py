"""Process-wide settings that make CPU training faster.

:func:`set_memory_retention`: a training step allocates and frees the same multi-megabyte
activation buffers every step. glibc serves blocks that large with ``mmap`` and returns them to
the kernel on ``free``, so every step page-faults its activations in afresh (zeroed pages, one
fault per 4 KiB). Telling glibc to keep freed memory in its heap (``M_MMAP_MAX = 0``, no
trimming) lets later steps reuse warm pages. Measured on the 4 x 128 MLP's forward + backward
over 65,536 points (bf16, fused kernels, 2 cores): 47,000 page faults per step with glibc's own
dynamic thresholds, under 1 retained. The process's resident memory stays at its peak instead
of shrinking between steps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["set_memory_retention"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
# glibc's defaults (malloc/malloc.c): 128 KiB thresholds, up to 65536 mmapped blocks.
_DEFAULTS = {_M_MMAP_MAX: 65536, _M_TRIM_THRESHOLD: 128 * 1024, _M_MMAP_THRESHOLD: 128 * 1024}
_RETAIN = {_M_MMAP_MAX: 0, _M_TRIM_THRESHOLD: 2**31 - 1}
_retaining: bool | None = None  # None: this process never called mallopt


def _libc():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def set_memory_retention(retain: bool) -> bool:
    """Make glibc's ``malloc`` keep freed memory for reuse (``retain``), or leave it alone.

    ``retain=False`` changes nothing in a process that never retained: glibc keeps its own
    dynamic thresholds. After retention it sets glibc's documented initial values (128 KiB
    thresholds, mmap allowed) -- without the dynamic adjustment, which any ``mallopt`` call
    switches off for good; run comparisons in fresh processes (``nerf-bench`` does).

    Returns:
        Whether the setting is in effect (``False`` off glibc, e.g. on macOS or musl).
    """
    global _retaining
    libc = _libc()
    if libc is None:
        return False
    if not retain and not _retaining:
        return True
    settings = _RETAIN if retain else _DEFAULTS
    ok = all(libc.mallopt(option, value) == 1 for option, value in settings.items())
    _retaining = retain if ok else _retaining
    return ok
