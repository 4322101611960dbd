"""The benchmark harness runs end to end on a tiny case (it is never a timed test)."""

from __future__ import annotations

import itertools
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from nerf.bench import linear_flops, main, matmul_roofline, training_matmuls
from nerf.fields import NeRFField, NeRFFieldOptions


def test_linear_flops_counts_every_layer():
    field = NeRFField(NeRFFieldOptions(depth=2, width=8, skips=[], head_width=4))
    flops, shapes = linear_flops(field, 10)
    assert flops == sum(2 * m * k * n for m, k, n in shapes)
    assert len(shapes) == 2 + 1 + 1 + 1 + 1  # trunk, density, feature, colour hidden, colour out


def test_training_matmuls_are_the_products_autograd_runs():
    """Without concatenated inputs (no skips, no view head) autograd's forward + backward runs
    exactly the products training_matmuls lists: PyTorch's own FLOP counter is the reference."""
    field = NeRFField(
        NeRFFieldOptions(depth=3, width=16, skips=[], view_dependent=False, fused=False)
    )
    positions = torch.rand(50, 3)
    with FlopCounterMode(display=False) as counter:
        rgb, sigma = field(positions, torch.zeros(50, 3))
        (rgb.sum() + sigma.sum()).backward()
    products = training_matmuls(field, 50)
    assert counter.get_total_flops() == sum(2 * m * k * n for m, k, n in products)
    # Five layers of three products each, less the first layer's input gradient (its input is
    # the encoding).
    assert len(products) == 14


def test_roofline_reports_both_dtypes():
    (record,) = matmul_roofline([(64, 32, 16)], reps=1)
    assert record["shape"] == [64, 32, 16]
    assert record["fp32_gflops"] > 0 and record["bf16_gflops"] > 0


def test_quick_bench_writes_json_table_and_plot(tmp_path, blob_dataset):
    threads = torch.get_num_threads()
    try:
        status = main(
            [
                str(blob_dataset),
                "--quick",
                "--out",
                str(tmp_path),
                "--threads",
                "1",
                "--configs",
                "fast",
            ]
        )
    finally:
        torch.set_num_threads(threads)
    assert status == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["machine"]["cores"] >= 1 and report["roofline"] and report["fields"]
    (run,) = report["runs"]
    assert run["config"] == "fast" and run["steps"] > 0 and run["samples_per_second"] > 0
    assert set(run["time_to"]) == {"25", "28", "30"}
    assert run["curve"][-1][1] == run["steps"]
    assert "time to quality" in (tmp_path / "bench.md").read_text()
    assert (tmp_path / "psnr_vs_time.png").stat().st_size > 0


def _run(dataset, config, time_to, time_after, seconds=100.0):
    return {
        "dataset": dataset,
        "config": config,
        "time_to": {"25": time_to},
        "time_after": {"25": time_after},
        "train_seconds": seconds,
        "curve": [[seconds - 5.0, 1, 20.0]],  # the last evaluation before the final one
    }


def test_lever_speedups_bound_the_ratio_from_both_evaluations():
    from nerf.bench import lever_speedups

    runs = [
        _run("blob", "vanilla", 12.0, 10.0),
        _run("blob", "vanilla-no-levers", 96.0, 80.0),
        _run("blob", "vanilla-occupancy", 30.0, 0.0),
        _run("solids", "vanilla", 50.0, 40.0),
        _run("solids", "vanilla-no-levers", None, None, seconds=600.0),
        _run("solids", "fast", 5.0, 4.0),  # no fast-no-levers baseline: no row
        _run("solids", "x-y", 5.0, 4.0),  # the longest family first: x-y-no-levers
        _run("solids", "x-y-no-levers", 20.0, 15.0),
        _run("solids", "x-no-levers", 90.0, 80.0),
    ]
    rows = {(r["dataset"], r["config"]): r for r in lever_speedups(runs)}
    assert set(rows) == {
        ("blob", "vanilla"),
        ("blob", "vanilla-occupancy"),
        ("solids", "vanilla"),
        ("solids", "x-y"),
    }
    assert rows["solids", "x-y"]["baseline"] == "x-y-no-levers"
    assert rows["blob", "vanilla"]["low"] == 80.0 / 12.0
    assert rows["blob", "vanilla"]["high"] == 96.0 / 10.0
    assert rows["blob", "vanilla-occupancy"]["high"] is None  # reached at the first evaluation
    # The baseline never reached it: bounded below by its last evaluation, not its budget.
    assert rows["solids", "vanilla"]["low"] == 595.0 / 50.0
    assert rows["solids", "vanilla"]["high"] is None


def test_equal_time_quality_reads_both_curves_at_the_configs_last_evaluation():
    from nerf.bench import lever_speedups, psnr_at

    def run(config, curve):
        crossing = next(i for i, (_, _, p) in enumerate(curve) if p >= 25.0)
        return {
            "dataset": "solids",
            "config": config,
            "curve": curve,
            "time_to": {"25": curve[crossing][0]},
            "time_after": {"25": curve[crossing - 1][0]},
            "train_seconds": curve[-1][0],
        }

    levered = run("vanilla", [[10.0, 5, 24.0], [20.0, 10, 27.0]])
    baseline = run("vanilla-no-levers", [[10.0, 2, 15.0], [20.0, 4, 19.0], [40.0, 8, 25.5]])
    (row,) = lever_speedups([levered, baseline])
    assert row["equal_time"] == {"seconds": 20.0, "psnr": 27.0, "baseline_psnr": 19.0}
    assert (row["low"], row["high"]) == (20.0 / 20.0, 40.0 / 10.0)
    assert psnr_at(baseline, 5.0) is None
    assert psnr_at(baseline, 39.9) == 19.0


def test_time_to_quality_brackets_the_crossing_and_grows_its_spacing():
    """A fake run whose PSNR is its step count: the crossing of 25 dB lies between the two
    evaluations around step 25, and evaluations thin out geometrically."""
    from nerf.bench import time_to_quality

    class Views:
        def __len__(self):
            return 1

        def rays(self, i):
            return None

        def image(self, i, background):
            return torch.zeros(2, 2, 3)

    steps = {"n": 0}

    def step(progress):
        steps["n"] += 1
        end = time.perf_counter() + 2e-3
        while time.perf_counter() < end:
            pass

    def render(rays):
        # PSNR of a constant error e against zeros is -20 log10(e): pick e for PSNR = steps.
        return torch.full((2, 2, 3), 10.0 ** (-steps["n"] / 20.0))

    result = time_to_quality(
        step,
        render,
        Views(),
        budget_seconds=0.2,
        eval_every_seconds=0.004,
        eval_growth=0.5,
        max_steps=60,
    )
    times = [t for t, _, _ in result["curve"]][:-1]  # the last point is the final evaluation
    assert len(times) >= 3
    for a, b in itertools.pairwise(times):
        assert b - a >= max(0.004, 0.5 * a)
    crossed = [(t, s, p) for t, s, p in result["curve"] if p >= 25.0]
    before = [(t, s, p) for t, s, p in result["curve"] if p < 25.0]
    assert result["time_to"]["25"] == crossed[0][0]
    assert result["time_after"]["25"] == before[-1][0] < result["time_to"]["25"]
