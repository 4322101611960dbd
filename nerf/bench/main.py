"""``nerf-bench``: the command line, and one fresh process per measured configuration."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from nerf.bench.configs import (
    BUDGET_GROUPS,
    CONFIGS,
    EXPLICIT_FIELD_KINDS,
    BenchConfig,
    bench_config,
)
from nerf.bench.machine import machine_info
from nerf.bench.peaks import reference_loop
from nerf.bench.quality import measure
from nerf.bench.renderer import renderer_benchmarks
from nerf.bench.repeat import MIN_REPETITIONS, run_schedule, schedule
from nerf.bench.report import markdown, plot_curves
from nerf.bench.rounds import micro_benchmarks
from nerf.errors import DatasetError, UserError
from nerf.io import atomic_write_json, atomic_write_text
from nerf.resources import find_preset
from nerf.runtime import set_memory_retention

__all__ = ["main"]

PROG = "nerf-bench"
QUICK_SECONDS = 1.5
"""The budget of every configuration under ``--quick``."""
QUICK_REPEATS = 2
"""Rounds of the micro-benchmarks under ``--quick`` (the test suite's tiny case)."""
_DEFAULT_SECONDS = {"grid": 60.0, "mlp": 600.0}


def _positive(kind):
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


def _config_table() -> str:
    width = max(len(name) for name in CONFIGS)
    lines = [f"  {'name':<{width}}  {'preset':<6}  {'budget':<8}  {'baseline':<9}  what"]
    for name, bench in CONFIGS.items():
        lines.append(
            f"  {name:<{width}}  {bench.preset:<6}  {bench.budget:<8}  "
            f"{bench.baseline or '-':<9}  {bench.description}"
        )
    return "\n".join(lines)


_EPILOG = (
    "Any other --configs entry is a training preset or config file: no baseline, and the "
    "budget of its field kind's group (grid or mlp). Budgets are training seconds (evaluation "
    "excluded); --quick replaces them all. A configuration's speed-up is measured against its "
    "baseline on the same dataset; --configs must include the baseline."
)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Measure this machine's ceilings (FMA and AMX peaks, memory bandwidth), "
        "PyTorch's matmul rates and the field passes against their roofline, time to quality "
        "and render speed; writes bench.json, bench.md and psnr_vs_time.png into --out.",
        epilog="configurations (--configs):\n"
        + _config_table()
        + "\n\n"
        + textwrap.fill(_EPILOG, 88)
        + "\n\nexample:\n  nerf-bench data/blob data/solids --configs fast,mlp,mlp-plain \\\n"
        "      --grid-seconds 60 --mlp-seconds 600 --baseline-seconds 1200",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("datasets", nargs="*", type=Path, help="dataset folders (Blender layout)")
    p.add_argument(
        "--configs",
        default="fast,mlp,mlp-plain",
        metavar="NAMES",
        help="comma list of configuration names (below) or training config files "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("bench"),
        metavar="DIR",
        help="output folder (default: bench)",
    )
    budgets = p.add_argument_group("budgets (training seconds per budget group)")
    budgets.add_argument(
        "--grid-seconds",
        type=_positive(float),
        default=_DEFAULT_SECONDS["grid"],
        metavar="S",
        help="budget of the 'grid' group (default: %(default)g)",
    )
    budgets.add_argument(
        "--mlp-seconds",
        type=_positive(float),
        default=_DEFAULT_SECONDS["mlp"],
        metavar="S",
        help="budget of the 'mlp' group (default: %(default)g)",
    )
    budgets.add_argument(
        "--baseline-seconds",
        type=_positive(float),
        default=None,
        metavar="S",
        help="budget of the 'baseline' group (default: --mlp-seconds); a longer one turns a "
        "'> x' speed-up bound into a measured ratio",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"tiny sizes and {QUICK_SECONDS:g} s budgets for every group (for the test suite)",
    )
    p.add_argument(
        "--threads",
        type=_positive(int),
        default=None,
        metavar="N",
        help="torch threads of the micro-benchmarks and of every training run (train.threads; "
        "default: PyTorch's)",
    )
    p.add_argument(
        "--eval-every",
        type=_positive(float),
        default=None,
        metavar="S",
        help="training seconds between evaluations (default: a twelfth of the budget, >= 5)",
    )
    p.add_argument(
        "--eval-growth",
        type=float,
        default=0.0,
        metavar="G",
        help="space evaluations by max(--eval-every, GROWTH x elapsed): e.g. 0.1 for a 10 %% "
        "precision of the times to quality over long budgets",
    )
    p.add_argument(
        "--curve-views",
        type=_positive(int),
        default=None,
        metavar="N",
        help="evaluate the PSNR curve on the first N test views (the final PSNR uses all)",
    )
    p.add_argument(
        "--no-isolate",
        dest="isolate",
        action="store_false",
        help="measure every configuration in this process instead of a fresh one each",
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="N", help="the training seed (default: 0)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override applied to every config (repeatable), e.g. render.n_fine=32",
    )
    p.add_argument("--skip-micro", action="store_true", help="no ceilings, matmul or field timings")
    p.add_argument(
        "--repeats",
        type=_positive(int),
        default=None,
        metavar="N",
        help="rounds of the micro-benchmarks, every configuration once per round in a random "
        f"order (default: {MIN_REPETITIONS}; {QUICK_REPEATS} with --quick)",
    )
    p.add_argument(
        "--quality-repeats",
        type=_positive(int),
        default=1,
        metavar="N",
        help="rounds of the training runs, interleaved like --repeats (default: %(default)s)",
    )
    p.add_argument(
        "--micro-presets",
        default="paper,cpu",
        metavar="NAMES",
        help="training presets whose MLPs the micro-benchmarks time (default: %(default)s)",
    )
    p.add_argument(
        "--micro-points",
        type=_positive(int),
        default=None,
        metavar="N",
        help="points per field pass of the micro-benchmarks (default: 65536; 1024 with --quick)",
    )
    p.add_argument(
        "--renderer",
        action="store_true",
        help="measure the reference renderer: paths/s and efficiency on issue 17's sphere "
        "(against Mitsuba 3 when installed) and seconds per view of the scene presets",
    )
    p.add_argument(
        "--renderer-presets",
        default="solids,glossy,cloud",
        metavar="NAMES",
        help="scene presets timed by --renderer (default: %(default)s)",
    )
    return p


def _plan(args: argparse.Namespace) -> list[tuple[str, BenchConfig, list[str]]]:
    """Every ``--configs`` entry with its configuration (budget group settled) and overrides,
    each config loaded once here so that bad input fails before anything is measured."""
    from nerf.config import load_config

    names = [c.strip() for c in args.configs.split(",") if c.strip()]
    if not names:
        raise UserError("--configs names no configuration")
    extra = [*args.set, *([f"train.threads={args.threads}"] if args.threads else [])]
    plan = []
    for name in names:
        bench = bench_config(name)
        overrides = [*bench.overrides, *extra]
        config = load_config(bench.preset, overrides)
        if name not in CONFIGS:
            group = "grid" if config.field.kind in EXPLICIT_FIELD_KINDS else "mlp"
            bench = dataclasses.replace(bench, budget=group)
        plan.append((name, bench, overrides))
    for path in args.datasets:
        if not path.is_dir():
            raise DatasetError(f"{path}: dataset folder does not exist")
    return plan


def _run_isolated(job: dict[str, Any]) -> dict[str, Any]:
    """:func:`nerf.bench.quality.measure` in a fresh interpreter: no allocator, thread-pool or
    cache state carries over from the configurations measured before it (glibc's malloc
    thresholds in particular cannot be reset within a process, see :mod:`nerf.runtime`)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(measure, (job,))


def _run_renderer(job: tuple[bool, list[str]]) -> dict[str, Any]:
    """:func:`nerf.bench.renderer.renderer_benchmarks` in a fresh interpreter."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(renderer_benchmarks, job)


def _write(report: dict[str, Any], out: Path) -> None:
    atomic_write_json(out / "bench.json", report)


def _bench(args: argparse.Namespace) -> int:
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    plan = _plan(args)
    micro_presets = tuple(p.strip() for p in args.micro_presets.split(",") if p.strip())
    if not args.skip_micro:
        for preset in micro_presets:  # a bad name fails before anything is measured
            if not find_preset(preset, "train").is_file():
                raise UserError(f"--micro-presets: no training preset {preset!r}")
    presets = [p.strip() for p in args.renderer_presets.split(",") if p.strip()]
    if args.renderer:
        from nerf.scene.description import load_scene_description

        for preset in presets:  # a bad name or file fails before anything is measured
            load_scene_description(find_preset(preset, "scenes"))
    from nerf.evaluate import noise_psnr_ceiling

    seconds_of = {
        "grid": args.grid_seconds,
        "mlp": args.mlp_seconds,
        "baseline": args.baseline_seconds or args.mlp_seconds,
    }
    if args.quick:
        seconds_of = dict.fromkeys(BUDGET_GROUPS, QUICK_SECONDS)
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"machine": machine_info(), "matmuls": [], "fields": [], "runs": []}
    report["arguments"] = {k: str(v) for k, v in vars(args).items()}
    report["budgets"] = seconds_of
    if not args.skip_micro:
        set_memory_retention(True)  # as in training (train.retain_memory)

        def progress(record: dict[str, Any]) -> None:
            print(f"micro round {record['round']}: {record['name']}", file=sys.stderr)

        report.update(
            micro_benchmarks(
                args.quick,
                args.repeats or (QUICK_REPEATS if args.quick else MIN_REPETITIONS),
                # --quick: the test suite's tiny case, in this process (a fresh one per job
                # would cost more than the measurements).
                isolate=args.isolate and not args.quick,
                seed=args.seed,
                mlp_presets=micro_presets,
                n_points=args.micro_points,
                on_record=progress,
            )
        )
        _write(report, args.out)
    if args.renderer:
        job = (args.quick, presets)
        report["renderer"] = _run_renderer(job) if args.isolate else renderer_benchmarks(*job)
        _write(report, args.out)
    jobs = {}
    for data_path in args.datasets:
        ceiling = noise_psnr_ceiling(data_path)
        for name, bench, overrides in plan:
            jobs[f"{data_path}::{name}"] = (
                ceiling,
                bench,
                {
                    "name": name,
                    "preset": bench.preset,
                    "overrides": overrides,
                    "data_path": str(data_path),
                    "quick": args.quick,
                    "budget": seconds_of[bench.budget],
                    "seed": args.seed,
                    "eval_every": args.eval_every,
                    "max_views": 1 if args.quick else None,
                    "curve_views": args.curve_views,
                    "eval_growth": args.eval_growth,
                    "threads": torch.get_num_threads(),
                },
            )

    def train(key: str) -> dict[str, Any]:
        ceiling, bench, job = jobs[key]
        run = _run_isolated(job) if args.isolate else measure(job)
        run.update(
            baseline=bench.baseline,
            budget_group=bench.budget,
            budget_seconds=job["budget"],
            noise_ceiling_db=ceiling,
        )
        return run

    def done(record: dict[str, Any]) -> None:
        run = {**record["result"], "round": record["round"], "probes": record["probes"]}
        report["runs"].append(run)
        _write(report, args.out)  # after every run: an interrupted benchmark keeps it
        print(
            f"{run['dataset']} {run['config']} (round {run['round']}): {run['final_psnr']:.2f} dB "
            f"after {run['steps']} steps / {run['train_seconds']:.1f} s; time to {run['time_to']}",
            file=sys.stderr,
        )

    if jobs:
        order = schedule(list(jobs), args.quality_repeats, args.seed)
        records = run_schedule(order, train, reference_loop(), os.cpu_count() or 1, done)
        for run, record in zip(report["runs"], records, strict=True):
            run["busy"] = record["busy"]
    _write(report, args.out)
    atomic_write_text(args.out / "bench.md", markdown(report))
    if report["runs"]:
        plot_curves(report, args.out / "psnr_vs_time.png")
    print(markdown(report))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``nerf-bench`` entry point; returns the exit status (2 for bad input, with a one-line
    ``nerf-bench: error: ...`` on stderr)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:  # --help, or argparse's own usage error
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    try:
        return _bench(args)
    except UserError as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2
