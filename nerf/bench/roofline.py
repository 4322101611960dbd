"""The roofline model: each kernel against the machine's measured ceiling for its intensity.

A kernel doing ``F`` FLOPs while moving ``B`` bytes has the arithmetic intensity ``I = F / B``
and can run at most at

    ceiling(I) = min(peak, I x bandwidth)

where ``peak`` is the compute unit's measured peak and ``bandwidth`` the sustained memory
bandwidth (:mod:`nerf.bench.peaks`). Below the ridge point ``peak / bandwidth`` a kernel is
*bandwidth-bound*, above it *compute-bound*.

**Bytes** are the compulsory traffic: every operand read once and every result written once,
at its storage dtype's size -- for a matrix product ``(M, K) @ (K, N)`` that is
``(M K + K N + M N) x itemsize``, STREAM's way of counting (no write-allocate reads, no
re-reads for lack of cache). A field pass counts the products of its training pass
(:func:`nerf.bench.micro.training_matmuls`) as separate kernels, each reading and writing
memory: right for layer-by-layer code (its activations are far larger than the caches), an
over-count for the AMX tile pass, which keeps a tile's activations in L2 -- its intensity here
is a lower bound, which only matters below the ridge point. FLOPs are those of the products;
the elementwise work between them is not counted (it is the time the pass loses to them).

**Which peak**: fp32 products run on the FMA units (:func:`nerf.bench.peaks.fma_peak`); bf16
products on AMX where it was measured, at twice the FMA peak where the CPU has AVX512-BF16 but
no AMX (``vdpbf16ps``: two bf16 products per fp32 lane, a closed form from the measured FMA
peak), and at the fp32 FMA peak where bf16 is emulated (PyTorch widens bf16 to fp32 and
multiplies on the FMA units, so that is the honest ceiling, whatever the bf16 storage saves).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "ITEMSIZE",
    "attainable",
    "bound",
    "compute_ceiling",
    "matmul_traffic",
    "pass_traffic",
    "roofline_point",
]

ITEMSIZE = {"fp32": 4, "bf16": 2}
"""Bytes per element of the dtypes the benchmark measures."""


def matmul_traffic(m: int, k: int, n: int, itemsize: int) -> tuple[float, float]:
    """``(FLOPs, bytes)`` of ``(m, k) @ (k, n)``: ``2 m k n`` and ``(m k + k n + m n)
    itemsize`` (each operand read once, the result written once)."""
    if min(m, k, n, itemsize) < 1:
        raise ValueError(f"matmul shapes and itemsize must be positive, got {(m, k, n, itemsize)}")
    return 2.0 * m * k * n, float(m * k + k * n + m * n) * itemsize


def pass_traffic(shapes: Sequence[tuple[int, int, int]], itemsize: int) -> tuple[float, float]:
    """``(FLOPs, bytes)`` of a pass made of the products ``shapes``, each moving its own
    operands (:func:`matmul_traffic` summed)."""
    flops = moved = 0.0
    for m, k, n in shapes:
        f, b = matmul_traffic(m, k, n, itemsize)
        flops, moved = flops + f, moved + b
    return flops, moved


def attainable(intensity: float, peak: float, bandwidth: float) -> float:
    """``min(peak, intensity x bandwidth)``: GFLOP/s at FLOP/byte, GFLOP/s and GB/s."""
    if intensity <= 0 or peak <= 0 or bandwidth <= 0:
        raise ValueError(
            f"intensity, peak and bandwidth must be > 0, got {intensity}, {peak}, {bandwidth}"
        )
    return min(peak, intensity * bandwidth)


def bound(intensity: float, peak: float, bandwidth: float) -> str:
    """``"compute"`` at or above the ridge point ``peak / bandwidth``, else ``"bandwidth"``."""
    return "compute" if intensity * bandwidth >= peak else "bandwidth"


def compute_ceiling(dtype: str, ceilings: dict[str, Any], native_bf16: bool) -> dict[str, Any]:
    """The compute peak a ``dtype`` product is held against, from :func:`hardware_ceilings`
    records: ``{"unit", "median", "min", "max", "note"}`` (GFLOP/s), or ``None`` values where
    the FMA peak was not measured.

    Raises:
        ValueError: a dtype other than ``fp32`` / ``bf16``.
    """
    if dtype not in ITEMSIZE:
        raise ValueError(f"dtype must be one of {sorted(ITEMSIZE)}, got {dtype!r}")
    fma, amx = ceilings.get("fma_all", {}), ceilings.get("amx", {})
    unit = fma.get("unit", "fma")
    if dtype == "bf16" and "median" in amx:
        return {**_range(amx, 1.0), "unit": "amx", "note": "AMX bf16 peak"}
    if "median" not in fma:
        return {"unit": unit, "median": None, "min": None, "max": None, "note": "not measured"}
    if dtype == "fp32":
        return {**_range(fma, 1.0), "unit": unit, "note": f"{unit} FMA fp32 peak"}
    if native_bf16:
        note = f"2 x the {unit} FMA peak (AVX512-BF16 dot products, no AMX measured)"
        return {**_range(fma, 2.0), "unit": f"{unit} bf16", "note": note}
    note = f"{unit} FMA fp32 peak: bf16 is emulated in fp32 on this CPU"
    return {**_range(fma, 1.0), "unit": unit, "note": note}


def _range(record: dict[str, Any], factor: float) -> dict[str, float]:
    return {key: factor * record[key] for key in ("median", "min", "max")}


def roofline_point(
    flops: float,
    moved: float,
    seconds: dict[str, float],
    peak: dict[str, Any],
    bandwidth: dict[str, Any],
) -> dict[str, Any]:
    """A kernel on the roofline.

    Args:
        flops: its FLOPs per call.
        moved: its bytes per call (see the module's docstring for what is counted).
        seconds: the spread of its time per call (``median``, ``min``, ``max``).
        peak: its compute ceiling (:func:`compute_ceiling`), GFLOP/s.
        bandwidth: the memory bandwidth's spread, GB/s.

    Returns:
        ``intensity`` (FLOP/byte), ``gflops`` (median, min, max: from the median, slowest and
        fastest time), ``ceiling`` (median, min, max: from the ceilings' own spreads),
        ``bound`` (``compute`` / ``bandwidth``), and ``fraction`` (median, min, max of the
        achieved rate over the ceiling's median); ``None`` for the ceiling and fraction where a
        ceiling was not measured.
    """
    intensity = flops / moved
    gflops = {
        "median": flops / seconds["median"] / 1e9,
        "min": flops / seconds["max"] / 1e9,
        "max": flops / seconds["min"] / 1e9,
    }
    point: dict[str, Any] = {"intensity": intensity, "gflops": gflops}
    if peak.get("median") is None or bandwidth.get("median") is None:
        return {**point, "ceiling": None, "bound": None, "fraction": None}
    ceiling = {
        key: attainable(intensity, peak[key], bandwidth[key]) for key in ("median", "min", "max")
    }
    fraction = {key: value / ceiling["median"] for key, value in gflops.items()}
    kind = bound(intensity, peak["median"], bandwidth["median"])
    return {**point, "ceiling": ceiling, "bound": kind, "fraction": fraction}
