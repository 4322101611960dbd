"""The benchmark's roofline: the measured ceilings, the model against synthetic kernels of known
intensity, and PyTorch's own matmul held under the FMA peak."""

from __future__ import annotations

import os
import statistics
import time

import pytest
import torch

from nerf.bench import peaks
from nerf.bench.repeat import spread
from nerf.bench.roofline import (
    attainable,
    bound,
    compute_ceiling,
    matmul_traffic,
    pass_traffic,
    roofline_point,
)

needs_peaks = pytest.mark.skipif(peaks.library() is None, reason="no C compiler / OpenMP torch")
needs_amx = pytest.mark.skipif(
    not {"amx_bf16", "amx_tile"} <= peaks.cpu_flags(), reason="no AMX-BF16 on this CPU"
)

_BUFFER_BYTES = 3 * 64 * 2**20  # twice this machine's 32 MiB L3 per buffer; past most LLCs


def test_attainable_is_the_lower_of_the_two_roofs():
    # Ridge point 100 / 20 = 5 FLOP/byte.
    assert attainable(1.0, 100.0, 20.0) == 20.0
    assert attainable(5.0, 100.0, 20.0) == 100.0
    assert attainable(50.0, 100.0, 20.0) == 100.0
    assert bound(4.9, 100.0, 20.0) == "bandwidth" and bound(5.1, 100.0, 20.0) == "compute"
    with pytest.raises(ValueError, match="must be > 0"):
        attainable(0.0, 100.0, 20.0)


def test_matmul_traffic_counts_each_operand_once():
    flops, moved = matmul_traffic(64, 32, 16, 4)
    assert flops == 2 * 64 * 32 * 16 and moved == 4 * (64 * 32 + 32 * 16 + 64 * 16)
    assert pass_traffic([(64, 32, 16), (64, 32, 16)], 2) == (2 * flops, moved)
    # A large square product is compute-heavy, a vector-matrix product is not: n / 6 against
    # about 1 / itemsize FLOP/byte.
    big = matmul_traffic(4096, 4096, 4096, 4)
    vec = matmul_traffic(1, 4096, 4096, 4)
    assert big[0] / big[1] == pytest.approx(4096 / 6)
    assert vec[0] / vec[1] == pytest.approx(0.5, rel=1e-3)


def _ceilings(fma=(100.0, 90.0, 110.0), amx=None, bandwidth=(20.0, 18.0, 22.0)):
    def rec(values, **extra):
        return dict(zip(("median", "min", "max"), values, strict=True), **extra)

    return {
        "fma_all": rec(fma, unit="avx2"),
        "amx": rec(amx, unit="amx") if amx else {"unit": "amx", "unavailable": "no AMX"},
        "bandwidth": rec(bandwidth),
    }


def test_each_dtype_is_held_against_the_unit_it_runs_on():
    without = _ceilings()
    assert compute_ceiling("fp32", without, native_bf16=False)["median"] == 100.0
    emulated = compute_ceiling("bf16", without, native_bf16=False)
    assert emulated["median"] == 100.0 and "emulated" in emulated["note"]
    assert compute_ceiling("bf16", without, native_bf16=True)["max"] == 220.0  # vdpbf16ps
    with_amx = _ceilings(amx=(5000.0, 4800.0, 5200.0))
    assert compute_ceiling("bf16", with_amx, native_bf16=True)["unit"] == "amx"
    assert compute_ceiling("fp32", with_amx, native_bf16=True)["median"] == 100.0
    with pytest.raises(ValueError, match="dtype"):
        compute_ceiling("fp16", without, native_bf16=False)


def test_a_roofline_point_carries_the_spreads_of_time_and_ceilings():
    c = _ceilings()
    peak = compute_ceiling("fp32", c, native_bf16=False)
    # 1 GFLOP over 0.5 GB (2 FLOP/byte, bandwidth-bound: 40 GFLOP/s) in 0.05 s median.
    point = roofline_point(
        1e9, 5e8, {"median": 0.05, "min": 0.04, "max": 0.1}, peak, c["bandwidth"]
    )
    assert point["bound"] == "bandwidth" and point["intensity"] == 2.0
    assert point["ceiling"] == {"median": 40.0, "min": 36.0, "max": 44.0}
    assert point["gflops"] == pytest.approx({"median": 20.0, "min": 10.0, "max": 25.0})
    assert point["fraction"] == pytest.approx({"median": 0.5, "min": 0.25, "max": 0.625})


def _measured_ceilings(repetitions=5):
    return {
        "fma_all": peaks.fma_peak(None, 0.05, repetitions),
        "bandwidth": peaks.triad_bandwidth(_BUFFER_BYTES, None, repetitions),
    }


def _merged(before, after):
    """The spread of a ceiling over both measurements (taken around the kernels)."""
    return {
        key: {**before[key], **spread(before[key]["samples"] + after[key]["samples"])}
        for key in before
    }


@needs_peaks
def test_synthetic_kernels_are_classified_and_stay_under_their_ceilings():
    """A triad (PyTorch's, 1/8 FLOP/byte), the streaming FMA kernel at 1/4 FLOP/byte over a
    buffer far larger than the cache, and the same kernel at 64 FLOP/byte on a block that stays
    in registers: the first two bandwidth-bound, the last compute-bound, none faster than its
    ceiling by more than the ceiling's own spread, and each within sight of it (a model with
    the wrong roof would put one of them far above or below)."""
    before = _measured_ceilings()
    n = _BUFFER_BYTES // 12
    a, b, c = torch.zeros(n), torch.ones(n), torch.ones(n)
    times = []
    torch.add(b, c, alpha=0.5, out=a)
    for _ in range(5):
        start = time.perf_counter()
        torch.add(b, c, alpha=0.5, out=a)
        times.append(time.perf_counter() - start)
    torch_triad = {
        "flops": 2.0 * n,
        "bytes": 16.0 * n,
        "samples": [2.0 * n / t / 1e9 for t in times],
    }
    del a, b, c
    streaming = peaks.stream_fma(_BUFFER_BYTES // 4 // 2, fmas=1)
    resident = peaks.stream_fma(1024, fmas=256, sweeps=4000)
    ceilings = _merged(before, _measured_ceilings())
    peak = compute_ceiling("fp32", ceilings, native_bf16=False)

    for name, kernel, expected in (
        ("torch triad", torch_triad, "bandwidth"),
        ("streaming fma", streaming, "bandwidth"),
        ("register fma", resident, "compute"),
    ):
        rates = spread(kernel["samples"])
        seconds = {k: kernel["flops"] / (v * 1e9) for k, v in rates.items() if k != "n"}
        seconds["min"], seconds["max"] = seconds["max"], seconds["min"]
        point = roofline_point(
            kernel["flops"], kernel["bytes"], seconds, peak, ceilings["bandwidth"]
        )
        assert point["bound"] == expected, (name, point)
        # No faster than the ceiling by more than the ceiling's own measured spread (PyTorch's
        # triad runs a few per cent faster than the C one at its best: the spread covers it).
        roof = point["ceiling"]
        assert point["gflops"]["median"] <= roof["median"] + roof["max"] - roof["min"], (
            name,
            point,
        )
        assert point["gflops"]["max"] >= 0.2 * point["ceiling"]["median"], (name, point)


@needs_peaks
def test_the_fma_peak_agrees_with_the_closed_form_and_tops_pytorchs_matmul():
    """Per core: lanes x 2 FLOPs x (1 or 2 FMA pipes) x a clock between 0.8 and 6 GHz. Every
    thread: at least the best fp32 rate PyTorch's matmul reaches (measured between two
    measurements of the peak), within the peak's own spread."""
    core = peaks.fma_peak(1, 0.05)
    lanes = core["lanes"]
    best_core = max(core["samples"])
    assert 0.8e9 * lanes * 2 <= best_core * 1e9 <= 6e9 * lanes * 2 * 2, core
    before = peaks.fma_peak(None, 0.05)
    x = torch.randn(768, 768)
    out = torch.empty(768, 768)
    torch.mm(x, x, out=out)
    rates = []
    for _ in range(5):
        start = time.perf_counter()
        torch.mm(x, x, out=out)
        rates.append(2 * 768**3 / (time.perf_counter() - start) / 1e9)
    after = peaks.fma_peak(None, 0.05)
    peak = spread(before["samples"] + after["samples"])
    assert statistics.median(rates) <= peak["max"], (rates, peak)
    threads = before["threads"]
    assert max(before["samples"] + after["samples"]) <= 6e9 * lanes * 4 * threads / 1e9


def test_amx_is_reported_unavailable_with_the_reason(monkeypatch):
    monkeypatch.setattr(peaks, "cpu_flags", lambda: frozenset({"avx2", "fma"}))
    record = peaks.amx_peak()
    assert record == {
        "unit": "amx",
        "unavailable": "not available on this CPU (no amx_bf16/amx_tile)",
    }
    assert peaks.fma_unit() == ("avx2", 8)
    monkeypatch.setattr(peaks, "cpu_flags", lambda: frozenset({"avx2", "fma", "avx512f"}))
    assert peaks.fma_unit() == ("avx512", 16)


@needs_peaks
@needs_amx
def test_the_amx_peak_tops_the_fma_peak_and_its_closed_form():
    """AMX-BF16: 1024 bf16 multiply-adds per cycle and core at most (2048 FLOPs), at 6 GHz at
    most; and it must beat the fp32 FMA units by far (16 x 16 x 32 products per instruction)."""
    amx = peaks.amx_peak(None, 0.05)
    assert "samples" in amx, amx
    fma = peaks.fma_peak(None, 0.05)
    assert min(amx["samples"]) > 2 * max(fma["samples"])
    assert max(amx["samples"]) <= 2048 * 6.0 * amx["threads"]


@needs_peaks
def test_hardware_ceilings_have_a_spread_and_say_why_one_is_missing():
    ceilings = peaks.hardware_ceilings(quick=True)
    assert ceilings["cores"] == os.cpu_count()
    for key in ("fma_core", "fma_all", "bandwidth"):
        r = ceilings[key]
        assert r["n"] == 5 and r["min"] <= r["median"] <= r["max"], key
    amx = ceilings["amx"]
    assert ("median" in amx) == ({"amx_bf16", "amx_tile"} <= peaks.cpu_flags())
    assert "median" in amx or amx["unavailable"]
