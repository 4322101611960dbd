"""The machine's ceilings, measured: fp32 FMA peak, AMX bf16 peak and memory bandwidth.

The kernels are C (``csrc/peaks.c``), compiled like the MLP kernels
(:func:`nerf.fields.kernels.build.compile_library`) and doing nothing but the one thing they
measure:

* **FMA peak** (fp32): a loop of independent FMAs on vector registers, no memory traffic, on the
  widest vector unit the CPU reports (AVX-512F, else AVX2 + FMA, else a generic 128-bit loop),
  on one core and on every thread;
* **AMX peak** (bf16): AMX's tile product on tiles loaded once, where the CPU has AMX-BF16
  (``cpu_flags()``), the build's compiler accepted the AMX targets and the kernel grants the
  tile state; elsewhere the record says why it is not measured;
* **memory bandwidth**: STREAM's triad ``a = b + s c`` over three buffers far larger than the
  last-level cache, every thread; bytes counted as memory moves them, 16 per element: the reads
  of ``b`` and ``c``, and ``a``'s line read before it is written (write-allocate: the triad's
  stores are ordinary ones) and written back. STREAM itself counts 12, which would put the
  ceiling below what a kernel that reads and writes the same buffer attains. Each sample is
  the better of the triad and an in-place sweep over one buffer (read and written back, 8 bytes
  per element), which sustains more than the triad on some machines.

A rate is taken from the time of one call, ``repetitions`` times after a warm-up call: the
records keep every sample, and :func:`nerf.bench.repeat.spread` gives median and range.
"""

from __future__ import annotations

import ctypes
import functools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from nerf.bench.repeat import spread
from nerf.fields.kernels import abi, build
from nerf.runtime import cpu_flags

__all__ = [
    "FUNCTIONS",
    "PEAKS_ABI_VERSION",
    "SOURCE",
    "amx_peak",
    "fma_peak",
    "fma_unit",
    "hardware_ceilings",
    "last_level_cache_bytes",
    "library",
    "reference_loop",
    "stream_fma",
    "triad_bandwidth",
]

SOURCE = Path(__file__).with_name("csrc") / "peaks.c"
"""The C source of the ceiling kernels."""

PEAKS_ABI_VERSION = 1
"""The ``NERF_PEAKS_ABI_VERSION`` of ``csrc/peaks.c`` this module calls."""

FUNCTIONS = frozenset(
    {
        "nerf_peaks_units",
        "nerf_peak_fma_generic",
        "nerf_peak_fma_avx2",
        "nerf_peak_fma_avx512",
        "nerf_peak_amx_init",
        "nerf_peak_amx_bf16",
        "nerf_triad_f32",
        "nerf_stream_fma_f32",
    }
)
"""The functions Python calls; the library's table must declare every one of them."""

_UNIT_AMX = 8  # UNIT_AMX of csrc/peaks.c: the build carries the AMX kernel
_ACCUMULATORS = 12  # ACCUMULATORS of csrc/peaks.c
_BLOCK = 64  # BLOCK of csrc/peaks.c
_AMX_FLOPS_PER_ITERATION = 4 * 2 * 16 * 16 * 32  # four TDPBF16PS of 16 x 16 x 32 multiply-adds
_AMX_PROBE = """#include <immintrin.h>
__attribute__((target("amx-tile,amx-bf16"))) void probe(void) { _tile_dpbf16ps(0, 1, 2); }
"""


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled ceiling kernels, their function table checked and declared; ``None`` where
    they cannot be built here (no C compiler, no OpenMP PyTorch)."""
    defines = ["-DNERF_PEAKS_AMX=1"] if build.compiler_accepts(_AMX_PROBE) else []
    try:
        lib, _ = build.compile_library(SOURCE, "peaks", defines)
    except build.BuildError:
        return None
    lib.nerf_peaks_abi_version.restype, lib.nerf_peaks_abi_version.argtypes = ctypes.c_int, []
    lib.nerf_peaks_functions.restype, lib.nerf_peaks_functions.argtypes = ctypes.c_char_p, []
    if lib.nerf_peaks_abi_version() != PEAKS_ABI_VERSION:
        return None
    table = abi.parse_functions(lib.nerf_peaks_functions().decode())
    if not FUNCTIONS <= table.keys():
        return None
    for name, (restype, argtypes) in table.items():
        function = getattr(lib, name)
        function.restype, function.argtypes = restype, argtypes
    return lib


def last_level_cache_bytes() -> int | None:
    """The size of the largest cache level of CPU 0 (Linux sysfs), or ``None`` where unknown.
    A kernel moving less than this may run from cache between repetitions: the memory
    bandwidth does not bound it."""
    levels = {}
    root = Path("/sys/devices/system/cpu/cpu0/cache")
    for index in root.glob("index*"):
        try:
            level = int((index / "level").read_text())
            text = (index / "size").read_text().strip()
        except (OSError, ValueError):
            continue
        scale = {"K": 2**10, "M": 2**20, "G": 2**30}.get(text[-1:], 1)
        digits = text.rstrip("KMG")
        if digits.isdigit():
            levels[level] = int(digits) * scale
    return levels[max(levels)] if levels else None


def fma_unit() -> tuple[str, int]:
    """The widest fp32 FMA vector unit this CPU reports and its lanes: ``("avx512", 16)``,
    ``("avx2", 8)`` or ``("generic", 4)`` (128-bit vectors: NEON, SSE)."""
    flags = cpu_flags()
    if "avx512f" in flags:
        return "avx512", 16
    if {"avx2", "fma"} <= flags:
        return "avx2", 8
    return "generic", 4


def _threads(threads: int | None) -> int:
    return torch.get_num_threads() if threads is None else threads


def _rates(call: Callable[[], float], work: float, repetitions: int) -> list[float]:
    """``work / seconds`` of ``repetitions`` timed calls, after one untimed warm-up call."""
    call()
    rates = []
    for _ in range(repetitions):
        start = time.perf_counter()
        call()
        rates.append(work / (time.perf_counter() - start))
    return rates


def _sized(call: Callable[[int], float], seconds: float) -> int:
    """The iteration count that makes ``call(iterations)`` last about ``seconds``. Callers size
    on one thread (a thread team's wake-up, milliseconds on a busy machine, would pass for
    work) and run the count on every thread: each does the same work."""
    iterations = 1024
    while True:
        elapsed = float("inf")
        for _ in range(3):  # the best of three: a busy moment would size it too small
            start = time.perf_counter()
            call(iterations)
            elapsed = min(elapsed, time.perf_counter() - start)
        if elapsed > seconds / 8 or iterations > 2**40:
            return max(1, int(iterations * seconds / max(elapsed, 1e-9)))
        iterations *= 4


def fma_peak(threads: int | None = None, seconds: float = 0.1, repetitions: int = 5) -> dict:
    """fp32 FMA GFLOP/s of :func:`fma_unit`'s unit on ``threads`` threads (default: torch's).

    Returns:
        ``{"unit", "lanes", "threads", "samples": [GFLOP/s, ...]}``, or ``{"unit",
        "unavailable": reason}`` where the kernels are not built.
    """
    unit, lanes = fma_unit()
    lib = library()
    if lib is None:
        return {"unit": unit, "unavailable": "the ceiling kernels do not build here"}
    kernel = getattr(lib, f"nerf_peak_fma_{unit}")
    n = _threads(threads)

    def run(iterations: int, threads: int = n) -> float:
        return kernel(iterations, 0.999999, 1e-6, threads)

    iterations = _sized(lambda i: run(i, 1), seconds)
    flops = 2.0 * lanes * _ACCUMULATORS * iterations * n
    samples = [r / 1e9 for r in _rates(lambda: run(iterations), flops, repetitions)]
    return {"unit": unit, "lanes": lanes, "threads": n, "samples": samples}


def amx_peak(threads: int | None = None, seconds: float = 0.1, repetitions: int = 5) -> dict:
    """AMX bf16 GFLOP/s (tile products on loaded tiles) on ``threads`` threads.

    Returns:
        ``{"unit": "amx", "threads", "samples"}``, or ``{"unit": "amx", "unavailable":
        reason}``: no AMX-BF16 on this CPU, a compiler without the AMX targets, or no
        permission from the kernel for the tile state.
    """
    if not {"amx_bf16", "amx_tile"} <= cpu_flags():
        return {"unit": "amx", "unavailable": "not available on this CPU (no amx_bf16/amx_tile)"}
    lib = library()
    if lib is None:
        return {"unit": "amx", "unavailable": "the ceiling kernels do not build here"}
    if not lib.nerf_peaks_units() & _UNIT_AMX:
        return {"unit": "amx", "unavailable": "the C compiler does not accept the AMX targets"}
    if lib.nerf_peak_amx_init() != 0:
        return {"unit": "amx", "unavailable": "the kernel refused the AMX tile state"}
    n = _threads(threads)

    def run(iterations: int, threads: int = n) -> float:
        return lib.nerf_peak_amx_bf16(iterations, threads)

    iterations = _sized(lambda i: run(i, 1), seconds)
    flops = float(_AMX_FLOPS_PER_ITERATION) * iterations * n
    samples = [r / 1e9 for r in _rates(lambda: run(iterations), flops, repetitions)]
    return {"unit": "amx", "threads": n, "samples": samples}


def triad_bandwidth(
    n_bytes: int = 3 * 256 * 2**20, threads: int | None = None, repetitions: int = 5
) -> dict:
    """Sustained memory bandwidth, GB/s: STREAM's triad over three fp32 buffers of
    ``n_bytes / 3`` each (16 bytes moved per element, write-allocate included), and an
    in-place sweep ``x = x m + c`` over one of them (8 bytes per element); each sample the
    better of the two, timed back to back.

    Returns:
        ``{"n_bytes", "threads", "samples": [GB/s, ...], "triad_samples", "update_samples"}``,
        or ``{"unavailable": reason}``.
    """
    lib = library()
    if lib is None:
        return {"unavailable": "the ceiling kernels do not build here"}
    n = max(_BLOCK, n_bytes // 12)  # three buffers of 4-byte floats
    a, b, c = torch.zeros(n), torch.full((n,), 1.0), torch.full((n,), 2.0)
    m = _threads(threads)

    def run() -> float:
        return lib.nerf_triad_f32(a.data_ptr(), b.data_ptr(), c.data_ptr(), 0.5, n, 1, m)

    triad = [r / 1e9 for r in _rates(run, 16.0 * n, repetitions)]
    # The same memory swept in place (x = x m + c: 8 bytes per element, no write-allocate):
    # on some machines (this project's EPYC) it sustains more than the triad, and a ceiling
    # that one streaming kernel beats is no ceiling.
    update = stream_fma(n, 1, 1, m, repetitions)["samples"]
    samples = [max(t, 4.0 * u) for t, u in zip(triad, update, strict=True)]  # GFLOP/s -> GB/s
    return {
        "n_bytes": 12 * n,
        "threads": m,
        "samples": samples,
        "triad_samples": triad,
        "update_samples": [4.0 * u for u in update],
    }


def stream_fma(
    n_floats: int,
    fmas: int,
    sweeps: int = 1,
    threads: int | None = None,
    repetitions: int = 5,
) -> dict:
    """A synthetic kernel of known arithmetic intensity: ``x = x m + c``, ``fmas`` times on
    every element of an fp32 buffer of ``n_floats``, swept ``sweeps`` times; ``2 fmas`` FLOPs
    per 8 bytes (each element read and written once per sweep), intensity ``fmas / 4``.

    Returns:
        ``{"flops", "bytes", "intensity", "samples": [GFLOP/s, ...]}``, or ``{"unavailable"}``.
    """
    lib = library()
    if lib is None:
        return {"unavailable": "the ceiling kernels do not build here"}
    if n_floats < _BLOCK or fmas < 1 or sweeps < 1:
        raise ValueError(
            f"need n_floats >= {_BLOCK}, fmas >= 1, sweeps >= 1; got {n_floats}, {fmas}, {sweeps}"
        )
    n = n_floats // _BLOCK * _BLOCK
    x = torch.full((n,), 1.0)
    m = _threads(threads)
    flops, moved = 2.0 * fmas * n * sweeps, 8.0 * n * sweeps

    def run() -> float:
        return lib.nerf_stream_fma_f32(x.data_ptr(), n, fmas, 0.999999, 1e-6, sweeps, m)

    samples = [r / 1e9 for r in _rates(run, flops, repetitions)]
    return {"flops": flops, "bytes": moved, "intensity": flops / moved, "samples": samples}


def reference_loop(seconds: float = 0.02) -> Callable[[], float] | None:
    """The noise probe's reference: a fixed FMA loop on every torch thread, sized now to take
    about ``seconds`` (a machine busier later takes longer); ``None`` without the kernels."""
    lib = library()
    if lib is None:
        return None
    kernel = getattr(lib, f"nerf_peak_fma_{fma_unit()[0]}")
    n = _threads(None)
    iterations = _sized(lambda i: kernel(i, 0.999999, 1e-6, 1), seconds)
    return lambda: kernel(iterations, 0.999999, 1e-6, n)


def hardware_ceilings(quick: bool = False, repetitions: int = 5) -> dict[str, Any]:
    """Every ceiling of this machine, each with its samples and :func:`spread`.

    Args:
        quick: short measurements and 3 x 32 MiB triad buffers (for the test suite; a large
            last-level cache then holds part of them, and the bandwidth reads high).
        repetitions: timed calls per ceiling, after a warm-up call.

    Returns:
        ``{"fma_core", "fma_all", "amx", "bandwidth"}``: the records of :func:`fma_peak` (one
        thread; every thread), :func:`amx_peak` (every thread) and :func:`triad_bandwidth`, each
        with ``median``, ``min`` and ``max`` added where measured; ``cores`` and
        ``last_level_cache_bytes``.
    """
    seconds = 0.02 if quick else 0.2
    records = {
        "fma_core": fma_peak(1, seconds, repetitions),
        "fma_all": fma_peak(None, seconds, repetitions),
        "amx": amx_peak(None, seconds, repetitions),
        "bandwidth": triad_bandwidth(
            3 * (32 if quick else 256) * 2**20, None, repetitions=repetitions
        ),
    }
    for record in records.values():
        if "samples" in record:
            record.update(spread(record["samples"]))
    records["cores"] = os.cpu_count()
    records["last_level_cache_bytes"] = last_level_cache_bytes()
    return records
