"""The CPU benchmark: roofline, training throughput, time to quality and render speed.

One command (``nerf-bench``, ``scripts/bench.py``) measures on the current machine, in one run:

* **roofline**: fp32 and bf16 matmul GFLOP/s at the shapes of the MLP's own layers;
* **throughput** per configuration: rays/s and samples/s of a training step and, for MLP fields,
  the achieved FLOP/s of the field's forward + backward as a fraction of the bf16 roofline;
* **time to quality**: training wall time (evaluation excluded) to reach 25, 28 and 30 dB test
  PSNR on each dataset given, with the PSNR-vs-time curve (JSON and a PNG plot);
* **rendering**: milliseconds per test frame.

It writes ``bench.json``, ``bench.md`` (tables) and ``psnr_vs_time.png`` into ``--out``. Timings
are medians over repeats where cheap (micro-benchmarks: the minimum, the figure least disturbed
by other processes on a shared machine; both are recorded). The test suite only runs
``--quick`` on a tiny dataset; benchmarks are never timed tests.

Every configuration runs through the training pipeline itself (``nerf.train.create_state`` and
``train_step``), so the figures are those of ``nerf-train``: ``--configs`` takes names of
:data:`CONFIGS` (``fast``: the voxel grid with occupancy marching; ``vanilla``: the CPU-sized MLP
with its levers; ``vanilla-no-levers``: the same network in fp32 with unfused Adam;
``vanilla-occupancy``: the same network marched through the occupancy grid; ``fast-no-carving``,
``fast-dense-adam``, ``fast-no-occupancy``, ``fast-no-deferred``: the fast config with one lever off, for ablations at
equal wall time) or config paths. Each dataset's table row also carries its ground-truth noise
ceiling (:func:`nerf.evaluate.noise_psnr_ceiling`): the PSNR a perfect model would score.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.kernels import native
from nerf.fields.mlp import NeRFField
from nerf.io import atomic_write_text
from nerf.resources import find_preset
from nerf.runtime import set_memory_retention

__all__ = [
    "CONFIGS",
    "field_throughput",
    "lever_speedups",
    "linear_flops",
    "machine_info",
    "main",
    "matmul_roofline",
    "time_to_quality",
    "training_matmuls",
]

THRESHOLDS_DB = (25.0, 28.0, 30.0)


# --------------------------------------------------------------------------------------------
# Machine and micro-benchmarks
# --------------------------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    """CPU model, core count, ISA flags relevant to bf16, torch version and threads."""
    model, flags = platform.processor() or "unknown", set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model in ("unknown", "x86_64", ""):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "isa": sorted(flags & {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "native_kernels": native.available(),
        "amx_tiles": native.amx_available(),
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def _time(fn: Callable[[], object], reps: int, warmup: int = 2) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"min": min(times), "median": statistics.median(times)}


def matmul_roofline(shapes: Sequence[tuple[int, int, int]], reps: int = 10) -> list[dict[str, Any]]:
    """GFLOP/s of ``(M, K) @ (K, N)`` in fp32 and bf16 (oneDNN; AMX tiles where available).

    Args:
        shapes: ``(M, K, N)`` triples.
        reps: timed repetitions per shape and dtype.

    Returns:
        One record per shape: ``fp32_gflops`` and ``bf16_gflops`` (best of ``reps``) and their
        medians.
    """
    records = []
    for m, k, n in shapes:
        flops = 2.0 * m * k * n
        record: dict[str, Any] = {"shape": [m, k, n]}
        for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
            a = torch.randn(m, k).to(dtype)
            b = torch.randn(k, n).to(dtype)
            out = torch.empty(m, n, dtype=dtype)
            t = _time(lambda a=a, b=b, out=out: torch.mm(a, b, out=out), reps)
            record[f"{name}_gflops"] = flops / t["min"] / 1e9
            record[f"{name}_gflops_median"] = flops / t["median"] / 1e9
        records.append(record)
    return records


def linear_flops(module: nn.Module, n_points: int) -> tuple[float, list[tuple[int, int, int]]]:
    """Forward FLOPs of the ``nn.Linear`` layers of ``module`` on ``n_points`` rows, and their
    ``(M, K, N)`` shapes (each layer counted once: fields call each layer once per point)."""
    shapes = [
        (n_points, m.in_features, m.out_features)
        for m in module.modules()
        if isinstance(m, nn.Linear)
    ]
    return float(sum(2 * m * k * n for m, k, n in shapes)), shapes


def training_matmuls(field: NeRFField, n_points: int) -> list[tuple[int, int, int]]:
    """The ``(M, K, N)`` matrix products of one forward + backward pass of a NeRF MLP over
    ``n_points`` points: per layer the forward ``X W^T`` ``(n, in, out)``, the weight gradient
    ``G^T X`` ``(out, n, in)`` and the input gradient ``G W`` ``(n, out, hidden)`` -- the latter
    only for the hidden-state part of the input, since the encodings need no gradient."""
    width = field.options.width
    layers = []  # (linear, hidden part of its input)
    for i, layer in enumerate(field.trunk):
        layers.append((layer, 0 if i == 0 else width))
    layers.append((field.density_head, width))
    if field.options.view_dependent:
        layers += [(field.feature, width), (field.color_hidden, width)]
        layers.append((field.color_out, field.color_out.in_features))
    else:
        layers.append((field.color_out, width))
    shapes = []
    for layer, hidden in layers:
        k, n = layer.in_features, layer.out_features
        shapes += [(n_points, k, n), (n, n_points, k)]
        if hidden:
            shapes.append((n_points, n, hidden))
    return shapes


def _autocast_factory(bf16: bool):
    if not bf16:
        return None
    return lambda: torch.autocast("cpu", dtype=torch.bfloat16)


def field_throughput(
    field_module: nn.Module,
    n_points: int = 65536,
    *,
    bf16: bool = False,
    reps: int = 5,
    aabb: Sequence[float] = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5),
) -> dict[str, Any]:
    """Forward + backward time of a field on ``n_points`` random points and its linear FLOP/s.

    The FLOPs counted are those of the matrix products the pass needs: for a NeRF MLP the
    products of :func:`training_matmuls`, otherwise ``3x`` the forward FLOPs of the linear
    layers (forward, input and weight gradients).
    """
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(aabb[:3]), torch.tensor(aabb[3:])
    positions = lo + (hi - lo) * torch.rand(n_points, 3, generator=g)
    directions = F.normalize(torch.randn(n_points, 3, generator=g), dim=-1)
    autocast = _autocast_factory(bf16)

    def step():
        with autocast() if autocast else contextlib.nullcontext():
            rgb, sigma = field_module(positions, directions)
        loss = rgb.float().square().mean() + sigma.float().mean()
        loss.backward()
        field_module.zero_grad(set_to_none=True)

    t = _time(step, reps, warmup=1)
    if isinstance(field_module, NeRFField):
        flops = sum(2.0 * m * k * n for m, k, n in training_matmuls(field_module, n_points))
    else:
        flops = 3 * linear_flops(field_module, n_points)[0]
    return {
        "n_points": n_points,
        "bf16": bf16,
        "fused": bool(getattr(getattr(field_module, "options", None), "fused", False)),
        "seconds": t["median"],
        "seconds_min": t["min"],
        "points_per_second": n_points / t["median"],
        "linear_gflops": flops / t["median"] / 1e9 if flops else None,
    }


# --------------------------------------------------------------------------------------------
# The lever trainer: occupancy marching + packed rendering (+ bf16, fused Adam)
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Time to quality
# --------------------------------------------------------------------------------------------


def _test_psnr(render_fn, test_images, max_views: int | None) -> float:
    from nerf.metrics import psnr

    white = torch.ones(3)
    n = len(test_images) if max_views is None else min(max_views, len(test_images))
    values = []
    for i in range(n):
        pred = render_fn(test_images.rays(i))
        values.append(float(psnr(pred, test_images.image(i, white).clamp(0, 1))))
    return sum(values) / len(values)


def time_to_quality(
    step_fn: Callable[[float], object],
    render_fn: Callable[[Any], torch.Tensor],
    test_images,
    *,
    budget_seconds: float,
    eval_every_seconds: float,
    max_steps: int | None = None,
    max_test_views: int | None = None,
    curve_views: int | None = None,
    eval_growth: float = 0.0,
    thresholds: Sequence[float] = THRESHOLDS_DB,
    setup_seconds: float = 0.0,
) -> dict[str, Any]:
    """Train until the budget and record test PSNR against training wall time.

    Only the time inside ``step_fn`` counts (plus ``setup_seconds`` spent before the first step
    for training, e.g. carving the occupancy grid); evaluations pause the clock.

    Args:
        step_fn: one training step, given the progress ``elapsed / budget`` (or steps).
        render_fn: rays ``(H, W)`` -> colour ``(H, W, 3)`` on white.
        test_images: the test :class:`~nerf.data.ImageSet`.
        budget_seconds: training seconds.
        eval_every_seconds: training seconds between evaluations.
        max_steps: optional step limit.
        max_test_views: evaluate on the first views only (``None``: all).
        curve_views: evaluate the curve (and so the times to quality) on the first views only,
            the final PSNR on ``max_test_views``; ``None``: the same views for both.
        eval_growth: space evaluations by ``max(eval_every_seconds, eval_growth * elapsed)``:
            a constant relative precision of the times to quality over long budgets.
        setup_seconds: training time already spent when the first step starts.

    Returns:
        ``{"curve": [[seconds, step, psnr], ...], "time_to": {"25": s or None, ...},
        "time_after": {"25": s, ...}, "final_psnr", "steps", "train_seconds",
        "render_ms_per_frame"}``. ``time_to`` is the first evaluation at or above the
        threshold; ``time_after`` the evaluation before it (the threshold was crossed in
        between), or ``0`` when the first evaluation already reached it.
    """
    if curve_views is None:
        curve_views = max_test_views
    elapsed, steps, next_eval = setup_seconds, 0, setup_seconds + eval_every_seconds
    curve = []
    while elapsed < budget_seconds and (max_steps is None or steps < max_steps):
        progress = elapsed / budget_seconds
        if max_steps is not None:
            progress = max(progress, steps / max_steps)
        start = time.perf_counter()
        step_fn(min(progress, 1.0))
        elapsed += time.perf_counter() - start
        steps += 1
        if elapsed >= next_eval:
            curve.append([elapsed, steps, _test_psnr(render_fn, test_images, curve_views)])
            next_eval = elapsed + max(eval_every_seconds, eval_growth * elapsed)
    start = time.perf_counter()
    final = _test_psnr(render_fn, test_images, max_test_views)
    n_views = len(test_images) if max_test_views is None else min(max_test_views, len(test_images))
    render_ms = 1e3 * (time.perf_counter() - start) / max(n_views, 1)
    if curve_views == max_test_views and (not curve or curve[-1][1] != steps):
        curve.append([elapsed, steps, final])
    time_to, time_after = {}, {}
    for db in thresholds:
        hit = next((i for i, (_, _, p) in enumerate(curve) if p >= db), None)
        time_to[f"{db:g}"] = None if hit is None else curve[hit][0]
        time_after[f"{db:g}"] = None if hit is None else (curve[hit - 1][0] if hit else 0.0)
    return {
        "curve": curve,
        "time_to": time_to,
        "time_after": time_after,
        "final_psnr": final,
        "steps": steps,
        "train_seconds": elapsed,
        "render_ms_per_frame": render_ms,
    }


# --------------------------------------------------------------------------------------------
# Configurations
# --------------------------------------------------------------------------------------------


CONFIGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "fast": ("fast", ()),
    # Lever ablations of the fast config at the same wall time.
    "fast-no-carving": ("fast", ("occupancy.grid.mask_carving=false",)),
    "fast-dense-adam": ("fast", ("field.grid.sparse_updates=false",)),
    "fast-no-occupancy": ("fast", ("occupancy.enabled=false",)),
    "fast-no-deferred": ("fast", ("occupancy.deferred_color=false",)),
    "vanilla": ("cpu", ()),
    # The same network with the levers off: fp32, unfused Adam, no empty-space skipping.
    "vanilla-no-levers": (
        "cpu",
        (
            "train.bf16=false",
            "optimiser.fused=false",
            "field.mlp.fused=false",
            "train.retain_memory=false",
        ),
    ),
    # The same network marched through the occupancy grid (one network, packed samples).
    "vanilla-occupancy": (
        "cpu",
        (
            "occupancy.enabled=true",
            "field.separate_fine=false",
            "render.n_fine=0",
            "occupancy.grid.resolution=64",
            "occupancy.grid.n_steps=256",
            "occupancy.grid.first_update=8",
            "occupancy.grid.update_every=16",
            "occupancy.grid.early_stop_eps=1e-3",
            "occupancy.deferred_color=false",
        ),
    ),
}
"""Named benchmark configurations: a training config of ``configs/train`` and overrides. Any
other ``--configs`` entry is taken as the path of a training config."""

_QUICK = {
    "grid": (
        "field.grid.resolution=24",
        "field.grid.initial_resolution=16",
        "field.grid.upsample_progress=null",
        "field.grid.upsample_steps=[10]",
        "field.grid.n_features=4",
        "field.grid.mlp_width=16",
        "occupancy.grid.resolution=16",
        "occupancy.grid.n_steps=128",
        "occupancy.grid.first_update=0",
        "occupancy.grid.warmup_steps=8",
        "occupancy.grid.update_every=4",
        "sampling.rays_per_batch=512",
    ),
    "mlp": ("sampling.rays_per_batch=256", "render.n_coarse=16", "render.n_fine=16"),
}


def _pipeline(
    name: str,
    data_path: Path,
    quick: bool,
    budget: float,
    seed: int,
    extra_overrides: Sequence[str] = (),
):
    """The training pipeline's own state, step and renderer for a named or given config."""
    from nerf.config import load_config, resolve_config
    from nerf.data import load_dataset
    from nerf.render.image import render_image
    from nerf.train.state import create_state, learning_rate, next_batch, train_step

    path, overrides = CONFIGS.get(name, (name, ()))
    config_path = find_preset(path, "train")
    overrides = [
        *overrides,
        *extra_overrides,
        f"data.path={data_path}",
        f"seed={seed}",
        "train.max_steps=null",
        f"train.max_seconds={budget}",
    ]
    config = load_config(config_path, overrides)
    if quick:
        config = load_config(config_path, [*overrides, *_QUICK.get(config.field.kind, ())])
    dataset = load_dataset(data_path, val_split=None, fallback_val_split=None)
    config = resolve_config(config, dataset)
    set_memory_retention(config.train.retain_memory)
    state = create_state(config, dataset.train)
    cameras = dataset.train.camera_tensor()

    def step(progress: float) -> None:
        batch = next_batch(state, dataset.train, cameras)
        # The trainer's clock: budget fractions drive the schedule and grid upsampling.
        state.elapsed = progress * budget
        train_step(state, batch, learning_rate(config, state.step, progress))

    def render(rays):
        out = render_image(
            state.coarse,
            state.fine,
            rays,
            config.render,
            background="white",
            bf16=config.train.bf16,
            occupancy=state.occupancy,
            marching=config.occupancy,
        )
        return out["rgb"]

    return state, step, render, config


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------


def _markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        "# nerf-bench",
        "",
        f"{m['cpu']}, {m['cores']} cores, {', '.join(m['isa'])}; torch {m['torch']}, "
        f"{m['threads']} threads; load average at start {m['load_average']}",
        "",
        "## Roofline (matmul GFLOP/s, best of repeats)",
        "",
        "| M x K x N | fp32 | bf16 | bf16 / fp32 |",
        "|---|---|---|---|",
    ]
    for r in report["roofline"]:
        m_, k, n = r["shape"]
        ratio = r["bf16_gflops"] / r["fp32_gflops"]
        lines.append(
            f"| {m_} x {k} x {n} | {r['fp32_gflops']:.0f} | {r['bf16_gflops']:.0f} | {ratio:.1f} |"
        )
    if report.get("fields"):
        lines += [
            "",
            "## Field forward + backward",
            "",
            "Matmul GFLOP/s count the products the pass needs (forward, weight and hidden-input"
            " gradients); the roofline is the time of those products at the best bf16 rate of"
            " each shape (table above). Times are medians (best in brackets).",
            "",
            "| field | bf16 | fused | kernels | points | ms | Mpoints/s | matmul GFLOP/s "
            "| % of bf16 roofline |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in report["fields"]:
            gf = r["linear_gflops"]
            frac = "-"
            if r.get("roofline_fraction"):
                frac = (
                    f"{100 * r['roofline_fraction']:.0f} ({100 * r['roofline_fraction_best']:.0f})"
                )
            lines.append(
                f"| {r['name']} | {r['bf16']} | {r.get('fused', False)} "
                f"| {r.get('kernels', '-')} | {r['n_points']} "
                f"| {1e3 * r['seconds']:.0f} ({1e3 * r['seconds_min']:.0f}) "
                f"| {r['points_per_second'] / 1e6:.2f} | {f'{gf:.0f}' if gf else '-'} | {frac} |"
            )
    lines += [
        "",
        "## Training: time to quality (training seconds; evaluation excluded)",
        "",
        "| dataset | config | steps | rays/s | samples/s | "
        + " | ".join(f"to {db:g} dB" for db in THRESHOLDS_DB)
        + " | final PSNR | GT noise ceiling | setup s | render ms/frame |",
        "|---|---|---|---|---|" + "---|" * len(THRESHOLDS_DB) + "---|---|---|---|",
    ]
    for run in report["runs"]:
        times = " | ".join(_crossing(run, db) for db in THRESHOLDS_DB)
        lines.append(
            f"| {run['dataset']} | {run['config']} | {run['steps']} | {run['rays_per_second']:.0f} "
            f"| {run['samples_per_second']:.0f} | {times} | {run['final_psnr']:.2f} | "
            f"{_db(run.get('noise_ceiling_db'))} | {run.get('setup_seconds', 0.0):.1f} | "
            f"{run['render_ms_per_frame']:.0f} |"
        )
    lines += [
        "",
        "Times to quality: the threshold was crossed between the two evaluations shown (the",
        "first one at or above it is the upper bound). GT noise ceiling: the PSNR a perfect model",
        "would score against the test images, whose own Monte Carlo error (`*_stderr.exr`) it",
        "cannot reproduce (`nerf.evaluate.noise_psnr_ceiling`; '-' for deterministic renders).",
        "Setup: seconds spent before the first step (carving the occupancy grid), counted in the",
        "training time.",
    ]
    speedups = lever_speedups(report["runs"])
    if speedups:
        lines += [
            "",
            f"## Speed-up to {THRESHOLDS_DB[0]:g} dB over the same network with its levers off",
            "",
            "| dataset | config | baseline | speed-up | at equal time: s | PSNR | baseline PSNR |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in speedups:
            low, high = row["low"], row["high"]
            if low is None:
                value = "- (never reached)"
            else:
                value = f"> {low:.1f}x" if high is None else f"{low:.1f}x - {high:.1f}x"
            equal = row["equal_time"]
            lines.append(
                f"| {row['dataset']} | {row['config']} | {row['baseline']} | {value} "
                f"| {equal['seconds']:.0f} | {_db(equal['psnr'])} | {_db(equal['baseline_psnr'])} |"
            )
        lines += [
            "",
            "Bounds from the evaluation times on both sides; '> x' when the baseline never reached",
            "the threshold (its whole budget over the config's upper bound). At equal time: the",
            "PSNR curves (same test views) of the config and its baseline at the config's last",
            "evaluation.",
        ]
    return "\n".join(lines) + "\n"


def _crossing(run: dict[str, Any], db: float) -> str:
    hit, after = run["time_to"][f"{db:g}"], run.get("time_after", {}).get(f"{db:g}")
    if hit is None:
        return "-"
    return f"{hit:.1f}" if after is None else f"{after:.1f}-{hit:.1f}"


def lever_speedups(runs: Sequence[dict[str, Any]], db: float = THRESHOLDS_DB[0]) -> list[dict]:
    """Speed-up bounds to ``db`` of every run over its levers-off baseline on the same dataset.

    The baseline of ``NAME`` and ``NAME-*`` configs is ``NAME-no-levers`` (the longest such
    ``NAME``). With the crossing of the run in ``(a, t]`` and the baseline's in ``(A, T]``, the
    speed-up lies in ``[A / t, T / a]`` (``high`` is ``None`` for ``a = 0``); a baseline that
    never got there gives the lower bound ``(its last evaluation) / t`` only.
    """
    key = f"{db:g}"
    baselines = {
        (r["dataset"], r["config"].removesuffix("-no-levers")): r
        for r in runs
        if r["config"].endswith("-no-levers")
    }
    rows = []
    for run in runs:
        parts = run["config"].split("-")
        families = ["-".join(parts[:i]) for i in range(len(parts), 0, -1)]
        base = next(
            (baselines[run["dataset"], f] for f in families if (run["dataset"], f) in baselines),
            None,
        )
        if base is None or base is run:
            continue
        # Quality at equal wall time: both curves (the same test views) at the run's budget.
        seconds = run["curve"][-1][0] if run.get("curve") else run["train_seconds"]
        equal = {
            "seconds": seconds,
            "psnr": psnr_at(run, seconds),
            "baseline_psnr": psnr_at(base, seconds),
        }
        t = run["time_to"].get(key)
        a = run.get("time_after", {}).get(key, 0.0) or 0.0
        if t is None:  # the config itself never got there: no speed-up, only the equal time
            low = high = None
        elif base["time_to"].get(key) is None:
            last = base["curve"][-1][0] if base.get("curve") else base["train_seconds"]
            low, high = last / t, None
        else:
            big_t = base["time_to"][key]
            big_a = base.get("time_after", {}).get(key, 0.0) or 0.0
            low, high = big_a / t, (big_t / a if a > 0 else None)
        rows.append(
            {
                "dataset": run["dataset"],
                "config": run["config"],
                "baseline": base["config"],
                "low": low,
                "high": high,
                "equal_time": equal,
            }
        )
    return rows


def psnr_at(run: dict[str, Any], seconds: float) -> float | None:
    """The test PSNR of ``run``'s curve at ``seconds`` of training: its last evaluation at or
    before then (``None`` before the first one)."""
    done = [p for t, _, p in run.get("curve", []) if t <= seconds * (1 + 1e-9)]
    return done[-1] if done else None


def _db(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _plot(report: dict[str, Any], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for run in report["runs"]:
        curve = run["curve"]
        ax.plot(
            [c[0] for c in curve],
            [c[2] for c in curve],
            marker=".",
            label=f"{run['dataset']} / {run['config']}",
        )
    for db in THRESHOLDS_DB:
        ax.axhline(db, color="grey", lw=0.5, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("test PSNR (dB)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nerf-bench",
        description="Measure roofline, training throughput, time to quality and render speed.",
    )
    p.add_argument("datasets", nargs="*", type=Path, help="dataset folders (Blender layout)")
    p.add_argument("--out", type=Path, default=Path("bench"), help="output folder")
    p.add_argument("--quick", action="store_true", help="tiny sizes (for the test suite)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    p.add_argument("--fast-seconds", type=float, default=60.0, help="budget of 'fast'")
    p.add_argument(
        "--vanilla-seconds", type=float, default=600.0, help="budget of every other config"
    )
    p.add_argument(
        "--baseline-seconds",
        type=float,
        default=None,
        help="budget of the '*-no-levers' baselines (default: --vanilla-seconds); longer turns a "
        "'> x' speed-up bound into a measured ratio",
    )
    p.add_argument("--eval-every", type=float, default=None, help="training seconds per eval")
    p.add_argument(
        "--configs",
        default="fast,vanilla,vanilla-no-levers",
        help=f"comma list of names ({', '.join(CONFIGS)}) or training config paths",
    )
    p.add_argument(
        "--eval-growth",
        type=float,
        default=0.0,
        help="space evaluations by max(--eval-every, GROWTH x elapsed): e.g. 0.1 for a 10 %% "
        "precision of the times to quality over long budgets",
    )
    p.add_argument(
        "--curve-views",
        type=int,
        default=None,
        help="evaluate the PSNR curve on the first N test views (the final PSNR uses all)",
    )
    p.add_argument(
        "--no-isolate",
        dest="isolate",
        action="store_false",
        help="measure every configuration in this process instead of a fresh one each",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override applied to every config (repeatable), e.g. render.n_fine=32",
    )
    p.add_argument("--skip-micro", action="store_true", help="no roofline / field timings")
    return p


def _micro(quick: bool) -> tuple[list, list]:
    """Roofline at every matrix product the MLPs' training pass runs, and field timings."""
    from nerf.config import load_config
    from nerf.fields.mlp import NeRFFieldOptions

    n = 4096 if quick else 65536
    candidates = {
        "mlp 8x256 (paper)": NeRFFieldOptions(),
        "mlp 4x128 (cpu.yaml)": load_config("cpu").field.mlp,
    }
    if quick:
        candidates = {"mlp 2x32": NeRFFieldOptions(depth=2, width=32, skips=[], head_width=16)}
    torch.manual_seed(0)
    modules = {name: NeRFField(dataclasses.replace(opts)) for name, opts in candidates.items()}
    products = {name: training_matmuls(module, n) for name, module in modules.items()}
    shapes = sorted({shape for shapes_ in products.values() for shape in shapes_})
    roofline_before = matmul_roofline(shapes, reps=3 if quick else 10)
    fields = []
    # (bf16, fused, kernels): fp32 module code, bf16 autocast module code, the bf16 fused pass
    # layer by layer with PyTorch's elementwise ops and with the native kernels (where they
    # build), and tile by tile on AMX (where the CPU has it).
    variants = [(False, False, "-"), (True, False, "-"), (True, True, "torch ops")]
    if native.available():
        variants.append((True, True, "native"))
        if native.amx_available():
            variants.append((True, True, "AMX tiles"))
    for name, module in modules.items():
        for bf16, fused, kernels in variants:
            module.options.fused = fused
            module.options.tiled = "always" if kernels == "AMX tiles" else "never"
            with (
                native.enabled(kernels in ("native", "AMX tiles")),
                native.amx_enabled(kernels == "AMX tiles"),
            ):
                record = field_throughput(module, n, bf16=bf16, reps=2 if quick else 7)
            fields.append({"name": name, **record, "kernels": kernels})
    res = 24 if quick else 128
    grid = GridField(GridFieldOptions(initial_resolution=res, resolution=res, upsample_steps=[]))
    for bf16 in (False, True):
        fields.append({"name": f"grid {res}^3", **field_throughput(grid, n, bf16=bf16, reps=3)})
    # The roofline is measured twice, around the field timings, and each shape keeps its best
    # rate: on a shared machine one window can run a third slower than the next, which would
    # flatter the fractions below.
    roofline = matmul_roofline(shapes, reps=3 if quick else 10)
    for record, again in zip(roofline, roofline_before, strict=True):
        for key in ("fp32_gflops", "bf16_gflops", "fp32_gflops_median", "bf16_gflops_median"):
            record[key] = max(record[key], again[key])
    best = {tuple(r["shape"]): r["bf16_gflops"] for r in roofline}
    for record in fields:
        if record["name"] in products:
            # The roofline time of the pass: every product at the best bf16 rate of its shape.
            seconds = sum(
                2.0 * m * k * nn_ / (best[(m, k, nn_)] * 1e9)
                for m, k, nn_ in products[record["name"]]
            )
            record["roofline_seconds"] = seconds
            record["roofline_fraction"] = seconds / record["seconds"]
            record["roofline_fraction_best"] = seconds / record["seconds_min"]
    return roofline, fields


def _measure(job: dict[str, Any]) -> dict[str, Any]:
    """One configuration on one dataset: train against the clock, evaluate, return the record."""
    from nerf.data import load_split

    torch.set_num_threads(job["threads"])
    test = load_split(job["data_path"], "test")
    budget = job["budget"]
    state, step, render, config = _pipeline(
        job["name"], Path(job["data_path"]), job["quick"], budget, job["seed"], job["overrides"]
    )
    setup = state.elapsed
    every = job["eval_every"] or (1.0 if job["quick"] else max(budget / 12, 5.0))
    result = time_to_quality(
        step,
        render,
        test,
        budget_seconds=budget,
        eval_every_seconds=every,
        max_test_views=job["max_views"],
        curve_views=job["curve_views"],
        eval_growth=job["eval_growth"],
        setup_seconds=setup,
    )
    seconds = max(result["train_seconds"], 1e-9)
    return {
        "dataset": Path(job["data_path"]).name,
        "config": job["name"],
        "setup_seconds": setup,
        "rays_per_second": result["steps"] * config.sampling.rays_per_batch / seconds,
        "samples_per_second": state.samples / seconds,
        **result,
    }


def _run_isolated(job: dict[str, Any]) -> dict[str, Any]:
    """:func:`_measure` in a fresh interpreter: no allocator, thread-pool or cache state carries
    over from the configurations measured before it (glibc's malloc thresholds in particular
    cannot be reset within a process, see :mod:`nerf.runtime`)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(_measure, (job,))


def main(argv: Sequence[str] | None = None) -> int:
    """``nerf-bench`` entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from nerf.evaluate import noise_psnr_ceiling

    args.out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"machine": machine_info(), "roofline": [], "fields": [], "runs": []}
    report["arguments"] = {k: str(v) for k, v in vars(args).items()}
    if not args.skip_micro:
        set_memory_retention(True)  # as in training (train.retain_memory)
        report["roofline"], report["fields"] = _micro(args.quick)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    for data_path in args.datasets:
        ceiling = noise_psnr_ceiling(data_path)
        max_views = 1 if args.quick else None
        for name in configs:
            if args.quick:
                budget = 1.5
            elif name.startswith("fast"):
                budget = args.fast_seconds
            elif name.endswith("-no-levers") and args.baseline_seconds is not None:
                budget = args.baseline_seconds
            else:
                budget = args.vanilla_seconds
            job = {
                "name": name,
                "data_path": str(data_path),
                "quick": args.quick,
                "budget": budget,
                "seed": args.seed,
                "overrides": list(args.set),
                "eval_every": args.eval_every,
                "max_views": max_views,
                "curve_views": args.curve_views,
                "eval_growth": args.eval_growth,
                "threads": torch.get_num_threads(),
            }
            run = _run_isolated(job) if args.isolate else _measure(job)
            run["noise_ceiling_db"] = ceiling
            seconds = max(run["train_seconds"], 1e-9)
            report["runs"].append(run)
            # After every run, so that an interrupted benchmark keeps what it measured.
            atomic_write_text(args.out / "bench.json", json.dumps(report, indent=2) + "\n")
            print(
                f"{run['dataset']} {name}: {run['final_psnr']:.2f} dB after "
                f"{run['steps']} steps / {seconds:.1f} s; time to {run['time_to']}",
                file=sys.stderr,
            )
    atomic_write_text(args.out / "bench.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(args.out / "bench.md", _markdown(report))
    if report["runs"]:
        _plot(report, args.out / "psnr_vs_time.png")
    print(_markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
