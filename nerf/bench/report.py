"""The benchmark's report: markdown tables, speed-ups over each configuration's baseline, and
the PSNR-vs-time plot."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nerf.bench.quality import THRESHOLDS_DB
from nerf.bench.repeat import REFERENCE_SLOWDOWN
from nerf.io.atomic import atomic_write

__all__ = ["lever_speedups", "markdown", "plot_curves", "psnr_at"]


def psnr_at(run: dict[str, Any], seconds: float) -> float | None:
    """The test PSNR of ``run``'s curve at ``seconds`` of training: its last evaluation at or
    before then (``None`` before the first one)."""
    done = [p for t, _, p in run.get("curve", []) if t <= seconds * (1 + 1e-9)]
    return done[-1] if done else None


def _last_evaluation(run: dict[str, Any]) -> float:
    return run["curve"][-1][0] if run.get("curve") else run["train_seconds"]


def lever_speedups(runs: Sequence[dict[str, Any]], db: float = THRESHOLDS_DB[0]) -> list[dict]:
    """Speed-up bounds to ``db`` of every run over its baseline on the same dataset.

    A run's baseline is its record's ``baseline`` (a configuration name, from
    :attr:`nerf.bench.configs.BenchConfig.baseline`), measured in the same round (``round``;
    a paired run); runs without one, or whose baseline was not measured on that dataset in
    that round, get no row. With the crossing of the run in ``(a, t]`` and
    the baseline's in ``(A, T]``, the speed-up lies in ``[A / t, T / a]`` (``high`` is ``None``
    for ``a = 0``); a baseline that never got there gives the lower bound ``(its last
    evaluation) / t`` only.

    Returns:
        One row per run with a measured baseline: ``dataset``, ``config``, ``baseline``,
        ``low``, ``high`` and ``equal_time`` (both PSNR curves at the run's last evaluation).
    """
    key = f"{db:g}"
    by_name = {(r["dataset"], r["config"], r.get("round", 0)): r for r in runs}
    rows = []
    for run in runs:
        base = by_name.get((run["dataset"], run.get("baseline"), run.get("round", 0)))
        if base is None or base is run:
            continue
        # Quality at equal wall time: both curves (the same test views) at the run's budget.
        seconds = _last_evaluation(run)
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
            low, high = _last_evaluation(base) / t, None
        else:
            big_t = base["time_to"][key]
            big_a = base.get("time_after", {}).get(key, 0.0) or 0.0
            low, high = big_a / t, (big_t / a if a > 0 else None)
        rows.append(
            {
                "dataset": run["dataset"],
                "config": run["config"],
                "round": run.get("round", 0),
                "busy": bool(run.get("busy") or base.get("busy")),
                "baseline": base["config"],
                "low": low,
                "high": high,
                "equal_time": equal,
            }
        )
    return rows


def _db(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _crossing(run: dict[str, Any], db: float) -> str:
    hit, after = run["time_to"][f"{db:g}"], run.get("time_after", {}).get(f"{db:g}")
    if hit is None:
        return "-"
    return f"{hit:.1f}" if after is None else f"{after:.1f}-{hit:.1f}"


def _range(spread: dict[str, float] | None, scale: float = 1.0, digits: int = 0) -> str:
    """``median (min-max)`` of a spread, times ``scale``."""
    if not spread:
        return "-"
    m, lo, hi = (scale * spread[k] for k in ("median", "min", "max"))
    return f"{m:.{digits}f} ({lo:.{digits}f}-{hi:.{digits}f})"


def _busy(row: dict[str, Any], rounds: int | None = None) -> str:
    count = row.get("busy_rounds", 0)
    return f"busy {count}/{rounds}" if count else ""


def _ceiling_lines(report: dict[str, Any]) -> list[str]:
    c = report["ceilings"]
    lines = [
        "## Hardware ceilings (measured by the bench)",
        "",
        "| ceiling | unit | threads | median | range | samples |",
        "|---|---|---|---|---|---|",
    ]
    names = {
        "fma_core": "FMA fp32 peak, one core (GFLOP/s)",
        "fma_all": "FMA fp32 peak, every thread (GFLOP/s)",
        "amx": "AMX bf16 peak (GFLOP/s)",
        "bandwidth": "memory bandwidth, triad (GB/s)",
    }
    for key, label in names.items():
        r = c[key]
        if "median" not in r:
            lines.append(f"| {label} | {r.get('unit', '-')} | - | {r['unavailable']} | - | - |")
            continue
        unit = r.get("unit") or f"3 x {r['n_bytes'] / 3 / 2**20:.0f} MiB"
        lines.append(
            f"| {label} | {unit} | {r['threads']} | {r['median']:.1f} "
            f"| {r['min']:.1f}-{r['max']:.1f} | {r['n']} in {r['rounds']} rounds |"
        )
    peak, bw = c["fma_all"].get("median"), c["bandwidth"].get("median")
    lines += [
        "",
        "Each ceiling: the median over rounds of each round's median, and the range of every",
        "sample. FMA: independent FMAs on vector registers, no memory traffic (the CPU's widest",
        "unit). Bandwidth: STREAM's triad a = b + s c over buffers far larger than the last-level",
        "cache, 16 bytes counted per element (write-allocate included).",
    ]
    if peak and bw:
        lines.append(f"Ridge point of the fp32 roofline: {peak / bw:.1f} FLOP/byte.")
    if c.get("busy_rounds"):
        lines.append(f"Busy rounds of the ceilings: {c['busy_rounds']}.")
    return lines


def _matmul_lines(report: dict[str, Any]) -> list[str]:
    peaks = report["peaks"]
    lines = [
        "## Matrix products: PyTorch's rate (library) against the roofline",
        "",
        f"fp32 ceiling: {peaks['fp32']['note']}; bf16 ceiling: {peaks['bf16']['note']}. "
        "GFLOP/s and % of the ceiling: median (range) over rounds.",
        "",
        "| M x K x N | dtype | FLOP/byte | bound | ceiling GFLOP/s | library GFLOP/s "
        "| % of ceiling | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cache = report["ceilings"].get("last_level_cache_bytes")
    if cache:
        lines[2] += (
            f" 'in cache': a bandwidth-bound product moving less than the {cache / 2**20:.0f} MiB"
            " last-level cache, which its repetitions read from cache -- the memory roof does"
            " not bound it (it may exceed 100 %)."
        )
    for r in report["matmuls"]:
        m, k, n = r["shape"]
        for dtype in ("fp32", "bf16"):
            p = r[dtype]
            ceiling = f"{p['ceiling']['median']:.0f}" if p["ceiling"] else "-"
            if p.get("in_cache") and p["bound"] == "bandwidth":
                ceiling += " (in cache)"
            lines.append(
                f"| {m} x {k} x {n} | {dtype} | {p['intensity']:.1f} | {p['bound'] or '-'} "
                f"| {ceiling} | {_range(p['gflops'])} | {_range(p['fraction'], 100)} "
                f"| {_busy(r, r.get('rounds'))} |"
            )
    return lines


def _field_lines(report: dict[str, Any]) -> list[str]:
    lines = [
        "## Field forward + backward against the roofline",
        "",
        "GFLOP/s count the matrix products the pass needs (forward, weight and hidden-input"
        " gradients); FLOP/byte counts each product reading its operands and writing its"
        " result once (`nerf.bench.roofline`). ms, GFLOP/s, % of the ceiling and the speed-up"
        " over the same network's fp32 module pass (per-round ratios): median (range) over"
        " rounds, each round a fresh process. Kernel: the MLP's `field.mlp.kernel`.",
        "",
        "| field | bf16 | kernel | points | ms | matmul GFLOP/s | FLOP/byte | ceiling "
        "| % of ceiling | speed-up | |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["fields"]:
        ceiling = f"{r['ceiling']['median']:.0f} ({r['bound']})" if r.get("ceiling") else "-"
        lines.append(
            f"| {r['name']} | {r['bf16']} | {r.get('kernel') or '-'} | {r['n_points']} "
            f"| {_range(r['seconds'], 1e3)} | {_range(r['gflops'])} | {r['intensity']:.0f} "
            f"| {ceiling} | {_range(r['fraction'], 100)} "
            f"| {_range(r.get('speedup'), 1, 2)} | {_busy(r, r['rounds'])} |"
        )
    lines += [
        "",
        f"Ceilings: fp32 {report['peaks']['fp32']['note']}; bf16 "
        f"{report['peaks']['bf16']['note']}.",
    ]
    return lines


def _noise_lines(report: dict[str, Any]) -> list[str]:
    flagged = [r for r in report.get("records", []) if r["busy"]]
    lines = [
        "## Noise",
        "",
        "Before and after every configuration the bench reads the load average, the other",
        "processes' runnable threads (`/proc/loadavg`) and times a reference FMA loop on every",
        "thread; a configuration is busy when other threads runnable exceed cores - 0.5 or the",
        f"reference ran > {100 * REFERENCE_SLOWDOWN:.0f} % slower than the benchmark's best.",
        f"Busy: {len(flagged)} of {len(report.get('records', []))} measurements.",
    ]
    for r in flagged:
        lines.append(f"- round {r['round']}, {r['name']}: {'; '.join(sorted(set(r['busy'])))}")
    return lines


def _training_lines(report: dict[str, Any]) -> list[str]:
    lines = [
        "## Training: time to quality (training seconds; evaluation excluded)",
        "",
        "| dataset | config | round | budget | steps | rays/s | samples/s | "
        + " | ".join(f"to {db:g} dB" for db in THRESHOLDS_DB)
        + " | final PSNR | depth RMSE | Chamfer | GT noise ceiling | setup s | render ms/frame "
        "| |",
        "|---|---|---|---|---|---|---|"
        + "---|" * len(THRESHOLDS_DB)
        + "---|---|---|---|---|---|---|",
    ]
    for run in report["runs"]:
        times = " | ".join(_crossing(run, db) for db in THRESHOLDS_DB)
        budget = (
            f"{run['budget_group']} {run['budget_seconds']:g} s" if "budget_group" in run else "-"
        )
        lines.append(
            f"| {run['dataset']} | {run['config']} | {run.get('round', 0)} | {budget} "
            f"| {run['steps']} "
            f"| {run['rays_per_second']:.0f} | {run['samples_per_second']:.0f} | {times} "
            f"| {run['final_psnr']:.2f} | {_geometry(run, 'depth_rmse')} "
            f"| {_geometry(run, 'chamfer')} | {_db(run.get('noise_ceiling_db'))} "
            f"| {run.get('setup_seconds', 0.0):.1f} | {run['render_ms_per_frame']:.0f} "
            f"| {'busy' if run.get('busy') else ''} |"
        )
    lines += [
        "",
        "Times to quality: the threshold was crossed between the two evaluations shown (the",
        "first one at or above it is the upper bound). GT noise ceiling: the PSNR a perfect model",
        "would score against the test images, whose own Monte Carlo error (`*_stderr.exr`) it",
        "cannot reproduce (`nerf.evaluate.noise_psnr_ceiling`; '-' for deterministic renders).",
        "Setup: seconds spent before the first step (carving the occupancy grid), counted in the",
        "training time. Busy: the machine was busy before or after the run (## Noise rule).",
        "Depth RMSE (expected ray distance against the ground truth's, on pixels",
        "both call opaque) and Chamfer distance (exported mesh against surfaces.ply), in scene",
        "units, of the final state (`nerf.geometry`); '-' where the dataset has no ground truth.",
    ]
    return lines


def _resolution_lines(report: dict[str, Any]) -> list[str]:
    """One row per run, sorted by image size: what a resolution costs and what it reaches."""
    runs = [r for r in report["runs"] if r.get("resolution")]
    lines = [
        "## Resolution: speed, time to quality and memory per image size",
        "",
        "| dataset | px | config | budget s | steps/s | "
        + " | ".join(f"to {db:g} dB" for db in THRESHOLDS_DB[1:])
        + " | final PSNR | peak RSS GB | |",
        "|---|---|---|---|---|" + "---|" * len(THRESHOLDS_DB[1:]) + "---|---|---|",
    ]
    for run in sorted(runs, key=lambda r: (r["resolution"][0] * r["resolution"][1], r["config"])):
        width, height = run["resolution"]
        px = f"{width}" if width == height else f"{width}x{height}"
        times = " | ".join(_crossing(run, db) for db in THRESHOLDS_DB[1:])
        rss = run.get("peak_rss_gb")
        lines.append(
            f"| {run['dataset']} | {px} | {run['config']} | {run.get('budget_seconds', 0):g} "
            f"| {run['steps_per_second']:.1f} | {times} | {run['final_psnr']:.2f} "
            f"| {'-' if not rss else f'{rss:.2f}'} | {'busy' if run.get('busy') else ''} |"
        )
    lines += [
        "",
        "Peak RSS: the high-water mark of the process that trained and evaluated the run (a",
        "fresh one per run unless --no-isolate).",
    ]
    return lines


def _geometry(run: dict[str, Any], key: str) -> str:
    value = (run.get("geometry") or {}).get(key)
    return "-" if value is None else f"{value:.4f}"


def _speedup_lines(speedups: list[dict]) -> list[str]:
    lines = [
        f"## Speed-up to {THRESHOLDS_DB[0]:g} dB over each configuration's baseline",
        "",
        "| dataset | config | baseline | round | speed-up | at equal time: s | PSNR "
        "| baseline PSNR | |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in speedups:
        low, high = row["low"], row["high"]
        if low is None:
            value = "- (never reached)"
        else:
            value = f"> {low:.1f}x" if high is None else f"{low:.1f}x - {high:.1f}x"
        equal = row["equal_time"]
        lines.append(
            f"| {row['dataset']} | {row['config']} | {row['baseline']} | {row['round']} "
            f"| {value} | {equal['seconds']:.0f} | {_db(equal['psnr'])} "
            f"| {_db(equal['baseline_psnr'])} | {'busy' if row['busy'] else ''} |"
        )
    lines += [
        "",
        "Each row pairs a config with its baseline from the same round (--quality-repeats).",
        "Bounds from the evaluation times on both sides; '> x' when the baseline never reached",
        "the threshold (its whole budget over the config's upper bound). At equal time: the",
        "PSNR curves (same test views) of the config and its baseline at the config's last",
        "evaluation.",
    ]
    return lines


def _renderer_lines(renderer: dict[str, Any]) -> list[str]:
    sphere = renderer["sphere"]
    lines = [
        f"## Reference renderer ({renderer['threads']} thread per process)",
        "",
        f"The sphere of issue 17, {sphere['resolution']}x{sphere['resolution']} px, "
        f"{sphere['spp']} spp, one path per random point of its pixel:",
        "",
        "| renderer | paths/s | variance per sample | efficiency 1/(var x s/path) |",
        "|---|---|---|---|",
    ]
    for row in sphere["rows"]:
        lines.append(
            f"| {row['renderer']} | {row['paths_per_second']:,} | "
            f"{row['variance_per_sample']:.4f} | {row['efficiency']:.3g} |"
        )
    if "ratio_to_mitsuba" in sphere:
        ratio, agree = sphere["ratio_to_mitsuba"], sphere["agreement_with_mitsuba"]
        lines += [
            "",
            f"Against Mitsuba: {ratio['paths_per_second']:.2f}x its paths/s, "
            f"{ratio['efficiency']:.2f}x its efficiency; per-pixel z-scores over "
            f"{agree['pixels']} pixel channels: std {agree['z_std']:.2f}, "
            f"{100 * agree['tail_3']:.2f} % beyond 3.",
        ]
    if renderer.get("crosschecks"):
        lines += [
            "",
            "The other scenes both renderers express (`nerf.bench.crosscheck`), same size and spp:",
            "",
            "| scene | renderer | paths/s | variance per sample | efficiency | ratio to Mitsuba "
            "(paths/s, efficiency) | per-pixel z std, beyond 3 |",
            "|---|---|---|---|---|---|---|",
        ]
        for check in renderer["crosschecks"]:
            ratio, agree = check["ratio_to_mitsuba"], check["agreement_with_mitsuba"]
            for k, row in enumerate(check["rows"]):
                extra = (
                    f"{ratio['paths_per_second']:.2f}x, {ratio['efficiency']:.2f}x | "
                    f"{agree['z_std']:.2f}, {100 * agree['tail_3']:.2f} %"
                    if k == 0
                    else " | "
                )
                lines.append(
                    f"| {check['scene']} | {row['renderer']} | {row['paths_per_second']:,} | "
                    f"{row['variance_per_sample']:.4f} | {row['efficiency']:.3g} | {extra} |"
                )
    lines += [
        "",
        "| preset | tracking | walks | px | spp | s per view | paths/s | mean stderr |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for view in renderer["presets"]:
        stderr = "-" if view["mean_stderr"] is None else f"{view['mean_stderr']:.4f}"
        lines.append(
            f"| {view['preset']} | {view.get('tracking') or '-'} | {view.get('walks', '-')} | "
            f"{view['resolution']} | {view['spp']} | "
            f"{view['seconds_per_view']:.2f} | {view['paths_per_second']:,} | {stderr} |"
        )
    return lines


def markdown(report: dict[str, Any]) -> str:
    """``bench.md``: the machine, its ceilings, the matmul and field rooflines, the noise
    flags, time to quality and the speed-ups of a report (the contents of ``bench.json``)."""
    m = report["machine"]
    lines = [
        "# nerf-bench",
        "",
        f"{m['cpu']}, {m['cores']} cores, {', '.join(m['isa'])}; torch {m['torch']}, "
        f"{m['threads']} threads; load average at start {m['load_average']}",
        "",
    ]
    if report.get("ceilings"):
        lines += [*_ceiling_lines(report), ""]
    if report.get("matmuls"):
        lines += [*_matmul_lines(report), ""]
    if report.get("fields"):
        lines += [*_field_lines(report), ""]
    if report.get("records"):
        lines += [*_noise_lines(report), ""]
    if report.get("renderer"):
        lines += [*_renderer_lines(report["renderer"]), ""]
    if report.get("runs") or not report.get("renderer"):
        lines += _training_lines(report)
    if any(run.get("resolution") for run in report["runs"]):
        lines += ["", *_resolution_lines(report)]
    speedups = lever_speedups(report["runs"])
    if speedups:
        lines += ["", *_speedup_lines(speedups)]
    return "\n".join(lines) + "\n"


def plot_curves(report: dict[str, Any], path: Path) -> Path | None:
    """The PSNR-vs-time curves of every run, on a log time axis, as a PNG (written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    try:
        return atomic_write(path, lambda temp: fig.savefig(temp, dpi=120))
    finally:
        plt.close(fig)
