"""The machine and the process: CPU features, versions, and settings that make training faster.

:func:`cpu_flags` is the one CPU-feature probe (``/proc/cpuinfo``); :func:`environment_info`
the versions and machine facts every run records.

:func:`set_memory_retention`: a training step allocates and frees the same multi-megabyte
activation buffers every step. glibc serves blocks that large with ``mmap`` and returns them to
the kernel on ``free``, so every step page-faults its activations in afresh (zeroed pages, one
fault per 4 KiB). Telling glibc to keep freed memory in its heap (``M_MMAP_MAX = 0``, no
trimming) lets later steps reuse warm pages (``tests/test_runtime.py`` counts the page faults).
The process's resident memory stays at its peak instead of shrinking between steps. The
reference renderer's workers retain too: a path-tracing bounce allocates and frees tensors of a
few MB, and the page faults cost a fifth of a surface view (``nerf.scene.workers``).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "available_memory_bytes",
    "cpu_flags",
    "cpu_model",
    "environment_info",
    "format_bytes",
    "native_bf16",
    "package_version",
    "peak_rss_bytes",
    "retaining_memory",
    "set_memory_retention",
]


def peak_rss_bytes() -> int:
    """This process's peak resident set size in bytes (``getrusage``: kilobytes on Linux, bytes
    on macOS); 0 where the platform has no ``resource`` module (Windows)."""
    try:
        import resource
    except ImportError:
        return 0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if platform.system() == "Darwin" else int(peak) * 1024


@functools.cache
def _cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = "", frozenset()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "Model", "cpu model") and not model:
                model = value.strip()
            elif key in ("flags", "Features") and not flags:
                flags = frozenset(value.split())
    return model or platform.processor() or platform.machine(), flags


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as the kernel reports them (``avx2``, ``avx512f``, ``amx_bf16``,
    ...; on ARM the ``Features`` line); empty where ``/proc/cpuinfo`` is not readable."""
    return _cpuinfo()[1]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what :mod:`platform` knows)."""
    return _cpuinfo()[0]


_ISAS_WITHOUT_BF16 = frozenset(
    {"sse41", "avx", "avx2", "avx2_vnni", "avx2_vnni_2", "avx512_core", "avx512_core_vnni"}
)
"""Values of ``ONEDNN_MAX_CPU_ISA`` that keep oneDNN off the bf16 instructions."""


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (oneDNN's own test: AVX512-BF16 or AMX on
    x86, the BF16 extension on ARM) and oneDNN may use it; elsewhere PyTorch emulates bf16
    products, several times slower than float32. PyTorch's probe reads the CPU's flags only, so
    a cap of oneDNN's instruction set (``ONEDNN_MAX_CPU_ISA=AVX2``, or the older
    ``DNNL_MAX_CPU_ISA``) below AVX512-BF16 is honoured here: oneDNN then refuses bf16 inner
    products outright."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or ""
    if cap.strip().lower() in _ISAS_WITHOUT_BF16:
        return False
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    if probe is not None and torch.backends.mkldnn.is_available():
        return bool(probe())
    return bool({"avx512_bf16", "amx_bf16", "bf16"} & cpu_flags())


def package_version() -> str:
    """The installed version of this package (its metadata; ``0+unknown`` run from a bare
    source tree)."""
    try:
        return importlib.metadata.version("nerf")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


def environment_info() -> dict[str, Any]:
    """Versions and machine facts recorded with every run."""
    return {
        "nerf": package_version(),
        "torch": str(torch.__version__),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "native_bf16": native_bf16(),
        "torch_threads": torch.get_num_threads(),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
    }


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


def retaining_memory() -> bool:
    """Whether :func:`set_memory_retention` is in effect in this process."""
    return _retaining


def available_memory_bytes() -> int | None:
    """Memory the process can still get without swapping (``MemAvailable`` of
    ``/proc/meminfo``, else the free physical pages), or ``None`` where neither is known."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def format_bytes(n_bytes: float) -> str:
    """``1.50 GiB`` / ``12.0 MiB``."""
    return f"{n_bytes / 2**30:.2f} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:.1f} MiB"
