"""The benchmark harness runs end to end on a tiny case (it is never a timed test)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import time

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from nerf.bench import CONFIGS, BenchConfig, linear_flops, main, matmul_rates, training_matmuls
from nerf.fields import NeRFField, NeRFFieldOptions
from nerf.reference import embree_available, native_surfaces

needs_kernel_option = pytest.mark.skipif(
    not hasattr(NeRFFieldOptions(), "kernel"),
    reason="field.mlp.kernel has not landed yet (NeRFFieldOptions.kernel)",
)


def test_linear_flops_counts_every_layer():
    field = NeRFField(NeRFFieldOptions(depth=2, width=8, skips=[], head_width=4))
    flops, shapes = linear_flops(field, 10)
    assert flops == sum(2 * m * k * n for m, k, n in shapes)
    assert len(shapes) == 2 + 1 + 1 + 1 + 1  # trunk, density, feature, colour hidden, colour out


@needs_kernel_option
def test_training_matmuls_are_the_products_autograd_runs():
    """Without concatenated inputs (no skips, no view head) autograd's forward + backward runs
    exactly the products training_matmuls lists: PyTorch's own FLOP counter is the reference."""
    field = NeRFField(
        NeRFFieldOptions(depth=3, width=16, skips=[], view_dependent=False, kernel="module")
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


def test_matmul_rates_report_both_dtypes_with_their_spread():
    (record,) = matmul_rates([(64, 32, 16)], min_run_time=1e-3)
    assert record["shape"] == [64, 32, 16]
    for dtype in ("fp32", "bf16"):
        seconds = record[f"{dtype}_seconds"]
        assert 0 < seconds["min"] <= seconds["median"] <= seconds["max"]
        assert seconds["runs"] >= 5  # at least five timed blocks after the warm-up
        assert record[f"{dtype}_gflops"] == pytest.approx(
            2 * 64 * 32 * 16 / seconds["median"] / 1e9
        )


def test_named_configs_name_their_baseline_and_budget():
    for name, bench in CONFIGS.items():
        assert bench.baseline is None or CONFIGS[bench.baseline].baseline is None, name
        assert bench.budget in ("grid", "mlp", "baseline"), name
    assert CONFIGS["mlp"].baseline == CONFIGS["mlp-occupancy"].baseline == "mlp-plain"
    assert CONFIGS["mlp-plain"].budget == "baseline"
    assert "field.mlp.kernel=module" in CONFIGS["mlp-plain"].overrides
    assert {n for n, b in CONFIGS.items() if b.budget == "grid"} == {
        *(n for n in CONFIGS if n.startswith("fast")),
        "hash",
        "tensorf",
    }
    with pytest.raises(ValueError, match="budget"):
        BenchConfig("cpu", budget="vanilla")


@needs_kernel_option
def test_quick_bench_writes_json_table_and_plot(tmp_path, blob_dataset):
    threads = torch.get_num_threads()
    try:
        status = main(
            [
                *(str(blob_dataset), "--quick", "--out", str(tmp_path)),
                *("--threads", "1", "--configs", "fast"),
            ]
        )
    finally:
        torch.set_num_threads(threads)
    assert status == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["machine"]["cores"] >= 1 and report["matmuls"] and report["fields"]
    assert report["ceilings"]["fma_all"]["n"] >= 5 or "unavailable" in report["ceilings"]["fma_all"]
    # Two rounds of every micro configuration, each round in its own order; every field pass
    # with its roofline point and the rounds' spread.
    assert sorted(name for _, name in report["schedule"]) == sorted(
        [r["config"] for r in report["fields"]] * 2 + ["ceilings", "matmuls"] * 2
    )
    assert all(r["rounds"] == 2 and r["seconds"]["n"] == 2 for r in report["fields"])
    assert {r["kernel"] for r in report["fields"] if r["name"].startswith("mlp")} >= {
        "module",
        "torch",
    }
    (run,) = report["runs"]
    assert run["config"] == "fast" and run["steps"] > 0 and run["samples_per_second"] > 0
    assert run["budget_group"] == "grid" and run["baseline"] is None
    assert set(run["time_to"]) == {"25", "28", "30"}
    assert run["curve"][-1][1] == run["steps"]
    table = (tmp_path / "bench.md").read_text()
    assert "time to quality" in table and "Hardware ceilings" in table
    assert "bf16 roofline" not in table
    assert (tmp_path / "psnr_vs_time.png").stat().st_size > 0
    # The blob fixture carries no geometric ground truth: no depth or Chamfer, shown as '-'.
    assert run["geometry"]["depth_rmse"] is None and run["geometry"]["chamfer"] is None
    assert "| depth RMSE | Chamfer |" in table
    # The resolution section: the test images' size, steps per training second, the peak RSS
    # of the fresh process (at least the dataset's pixels it held), time to 28 and 30 dB.
    assert run["resolution"] == [24, 24]  # the fixture's test images
    assert run["steps_per_second"] == pytest.approx(run["steps"] / run["train_seconds"])
    assert 0.1 < run["peak_rss_gb"] < 8.0
    assert "## Resolution" in table and "| to 28 dB | to 30 dB |" in table


@pytest.mark.parametrize("configs", ["mlp-plane", "fast,nonsense"])
def test_unknown_config_exits_2_with_one_line(tmp_path, capsys, configs):
    out = tmp_path / "out"
    status = main(["--configs", configs, "--out", str(out), "--skip-micro"])
    assert status == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert err.startswith("nerf-bench: error: unknown config")
    if configs == "mlp-plane":
        assert "did you mean 'mlp-plain'" in err
    assert not out.exists()  # checked before anything is measured or written


def test_bad_override_exits_2_and_help_lists_every_config(tmp_path, capsys):
    status = main(["--configs", "fast", "--set", "train.nope=1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and "nope" in err
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in CONFIGS)
    assert "--grid-seconds" in out and "--mlp-seconds" in out and "--baseline-seconds" in out


def test_quality_bench_draws_the_training_loops_batches(tmp_path, blob_dataset, monkeypatch):
    """Same seed and config (with a centre pre-crop): the benchmark's step draws exactly the
    batches nerf.train.loop.train draws, pre-crop included."""
    import nerf.train.loop
    from nerf.bench import quality
    from nerf.config import load_config
    from nerf.train.state import create_state, next_batch

    # bf16 off: what is compared is the set-up and the draws, and bf16 is slow without AMX.
    precrop = ["sampling.precrop_steps=2", "sampling.precrop_fraction=0.5", "train.bf16=false"]
    config = quality.bench_training_config(
        "cpu", precrop, blob_dataset, budget=60.0, seed=3, quick=True
    )
    n_steps = 4

    def recording(draw, batches):
        def wrapped(*args, **kwargs):
            batch = draw(*args, **kwargs)
            batches.append(batch)
            return batch

        return wrapped

    # Both drive nerf.train.state.loop_step, which draws through nerf.train.state.next_batch:
    # what must agree is the set-up (config, dataset, state, generator) around it.
    import nerf.train.state

    draw = nerf.train.state.next_batch
    bench_batches, loop_batches = [], []
    monkeypatch.setattr(nerf.train.state, "next_batch", recording(draw, bench_batches))
    with quality.trainer_settings(config):
        run = quality.prepare_run(config)
        for i in range(n_steps):
            run.step(elapsed=0.1 * i)
    assert run.state.step == n_steps

    monkeypatch.setattr(nerf.train.state, "next_batch", recording(draw, loop_batches))
    loop_overrides = [
        *precrop,
        *quality.QUICK_OVERRIDES["mlp"],
        f"data.path={blob_dataset}",
        "seed=3",
        f"train.max_steps={n_steps}",
        "train.max_seconds=null",
        "logging.progress_bar=false",
        "logging.val_every_steps=0",
    ]
    nerf.train.loop.train(load_config("cpu", loop_overrides), tmp_path / "run", echo=print)

    assert len(bench_batches) == len(loop_batches) == n_steps
    for ours, theirs in zip(bench_batches, loop_batches, strict=True):
        torch.testing.assert_close(ours.rays.origins, theirs.rays.origins, rtol=0, atol=0)
        torch.testing.assert_close(ours.rays.directions, theirs.rays.directions, rtol=0, atol=0)
        torch.testing.assert_close(ours.rgb, theirs.rgb, rtol=0, atol=0)
    # The pre-crop matters: without it the first batch is drawn from other pixels.
    sampling = dataclasses.replace(run.config.sampling, precrop_steps=0)
    uncropped = dataclasses.replace(run.config, sampling=sampling)
    first = next_batch(create_state(uncropped, run.images), run.images)
    assert not torch.equal(first.rays.directions, bench_batches[0].rays.directions)


def _run(dataset, config, time_to, time_after, baseline=None, seconds=100.0):
    return {
        "dataset": dataset,
        "config": config,
        "baseline": baseline,
        "time_to": {"25": time_to},
        "time_after": {"25": time_after},
        "train_seconds": seconds,
        "curve": [[seconds - 5.0, 1, 20.0]],  # the last evaluation before the final one
    }


def test_lever_speedups_bound_the_ratio_from_both_evaluations():
    from nerf.bench import lever_speedups

    runs = [
        _run("blob", "mlp", 12.0, 10.0, baseline="mlp-plain"),
        _run("blob", "mlp-plain", 96.0, 80.0),
        _run("blob", "mlp-occupancy", 30.0, 0.0, baseline="mlp-plain"),
        _run("solids", "mlp", 50.0, 40.0, baseline="mlp-plain"),
        _run("solids", "mlp-plain", None, None, seconds=600.0),
        _run("solids", "fast", 5.0, 4.0),  # no baseline: no row
        _run("solids", "mlp-occupancy", 5.0, 4.0, baseline="mlp-plain"),
        _run("solids", "x", 5.0, 4.0, baseline="x-base"),  # its baseline was not measured here
        _run("blob", "x-base", 20.0, 15.0),
    ]
    rows = {(r["dataset"], r["config"]): r for r in lever_speedups(runs)}
    assert set(rows) == {
        ("blob", "mlp"),
        ("blob", "mlp-occupancy"),
        ("solids", "mlp"),
        ("solids", "mlp-occupancy"),
    }
    assert {r["baseline"] for r in rows.values()} == {"mlp-plain"}
    assert rows["blob", "mlp"]["low"] == 80.0 / 12.0
    assert rows["blob", "mlp"]["high"] == 96.0 / 10.0
    assert rows["blob", "mlp-occupancy"]["high"] is None  # reached at the first evaluation
    # The baseline never reached it: bounded below by its last evaluation, not its budget.
    assert rows["solids", "mlp"]["low"] == 595.0 / 50.0
    assert rows["solids", "mlp"]["high"] is None


def test_equal_time_quality_reads_both_curves_at_the_configs_last_evaluation():
    from nerf.bench import lever_speedups, psnr_at

    def run(config, curve, baseline=None):
        crossing = next(i for i, (_, _, p) in enumerate(curve) if p >= 25.0)
        return {
            "dataset": "solids",
            "config": config,
            "baseline": baseline,
            "curve": curve,
            "time_to": {"25": curve[crossing][0]},
            "time_after": {"25": curve[crossing - 1][0]},
            "train_seconds": curve[-1][0],
        }

    levered = run("mlp", [[10.0, 5, 24.0], [20.0, 10, 27.0]], baseline="mlp-plain")
    baseline = run("mlp-plain", [[10.0, 2, 15.0], [20.0, 4, 19.0], [40.0, 8, 25.5]])
    (row,) = lever_speedups([levered, baseline])
    assert row["equal_time"] == {"seconds": 20.0, "psnr": 27.0, "baseline_psnr": 19.0}
    assert (row["low"], row["high"]) == (20.0 / 20.0, 40.0 / 10.0)
    assert psnr_at(baseline, 5.0) is None
    assert psnr_at(baseline, 39.9) == 19.0


def test_time_to_quality_brackets_the_crossing_and_grows_its_spacing():
    """A fake run whose PSNR is its step count: the crossing of 25 dB lies between the two
    evaluations around step 25, evaluations thin out geometrically, and every step is given
    the training time so far (evaluations excluded)."""
    from nerf.bench import time_to_quality

    class Views:
        def __len__(self):
            return 1

        def rays(self, i):
            return None

        def image(self, i, background):
            return torch.zeros(2, 2, 3)

        def psnr(self, i, pred, background):  # as nerf.data.ImageSet.psnr without masks
            from nerf.metrics import psnr

            return float(psnr(pred, self.image(i, background)))

    given = []

    def step(elapsed):
        given.append(elapsed)
        end = time.perf_counter() + 2e-3
        while time.perf_counter() < end:
            pass

    def render(rays):
        # PSNR of a constant error e against zeros is -20 log10(e): pick e for PSNR = steps.
        return torch.full((2, 2, 3), 10.0 ** (-len(given) / 20.0))

    result = time_to_quality(
        step,
        render,
        Views(),
        budget_seconds=0.2,
        eval_every_seconds=0.004,
        eval_growth=0.5,
        max_steps=60,
        setup_seconds=0.01,
    )
    assert given[0] == 0.01 and len(given) == result["steps"]
    assert all(b - a >= 2e-3 for a, b in itertools.pairwise(given))
    times = [t for t, _, _ in result["curve"]][:-1]  # the last point is the final evaluation
    assert len(times) >= 3
    for a, b in itertools.pairwise(times):
        assert b - a >= max(0.004, 0.5 * a)
    crossed = [(t, s, p) for t, s, p in result["curve"] if p >= 25.0]
    before = [(t, s, p) for t, s, p in result["curve"] if p < 25.0]
    assert result["time_to"]["25"] == crossed[0][0]
    assert result["time_after"]["25"] == before[-1][0] < result["time_to"]["25"]


def test_renderer_section_reports_the_sphere_and_the_presets(tmp_path, capsys):
    # --quick --no-isolate: the sphere at 12 px, one 16 px view of a preset, in this process.
    argv = ["--renderer", "--renderer-presets", "solids", "--skip-micro", "--quick"]
    assert main([*argv, "--no-isolate", "--out", str(tmp_path)]) == 0
    renderer = json.loads((tmp_path / "bench.json").read_text())["renderer"]
    rows = {row["renderer"]: row for row in renderer["sphere"]["rows"]}
    native_off = "nerf (absorption=weight), volume walks in PyTorch"
    assert {"nerf (absorption=weight)", "nerf (absorption=event)", native_off} <= set(rows)
    for row in rows.values():
        # efficiency is 1 / (variance x seconds per path), from the row's own figures
        per_path = row["seconds"] / row["paths"]
        assert row["efficiency"] == pytest.approx(1 / (row["variance_per_sample"] * per_path), 1e-2)
    assert [v["preset"] for v in renderer["presets"]] == ["solids"]
    expected = (
        "native surfaces" if native_surfaces.available() and embree_available() else "pytorch"
    )
    assert renderer["presets"][0]["walks"] == expected  # surfaces only: the wavefront used
    assert "## Reference renderer" in (tmp_path / "bench.md").read_text()
    out = tmp_path / "bad"
    assert main(["--renderer", "--renderer-presets", "nope", "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err
    assert not out.exists()  # refused before anything is measured or written


def test_unknown_micro_preset_exits_2_before_measuring(tmp_path, capsys):
    out = tmp_path / "out"
    status = main(["--configs", "fast", "--micro-presets", "cpu,papr", "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1
    assert "--micro-presets: no training preset 'papr'" in err and not out.exists()
