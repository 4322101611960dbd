"""The benchmark harness runs end to end on a tiny case (it is never a timed test)."""

from __future__ import annotations

import json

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
