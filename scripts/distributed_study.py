"""One process against two ranks on this machine, and where data-parallel training stops scaling.

    python scripts/distributed_study.py --out bench/distributed [--repeats 2] [--quick]

Measures, each configuration in a fresh process (or a fresh ``torchrun`` job), the
configurations of one repetition interleaved:

- **dataset generation** of ``solids`` and ``cloud`` (``--views`` training views): one
  single-threaded process (``--workers 1``; the renderer runs one intra-op thread per process,
  measured faster than two), one process with two render workers (``--workers 2``) and a
  ``torchrun`` job of two ranks: wall time and rays per second;
- **training** of ``fast`` and ``cpu`` on a ``solids`` dataset for ``--seconds``: one process with
  two threads against two ranks of one thread each (the same global batch), and for ``fast``
  two ranks summing the grid tables' whole gradients (``NERF_SPARSE_SYNC=dense``) instead of
  the touched rows: steps per second and the seconds to reach 28 dB of training-batch PSNR
  (``None``: not reached);
- **all-reduce** cost of each config's gradient (``run.json``'s ``gradient_bytes_per_step``)
  over gloo on localhost, and from it a projection for ``N`` machines: a ring all-reduce moves
  ``2 (N - 1) / N`` times the gradient per rank per step, so at network bandwidth ``beta`` a
  step takes ``t_1 / N + 2 (N - 1) / N * bytes / beta + 2 (N - 1) * latency``.

Writes ``OUT/distributed.json`` and ``OUT/distributed.md``. Run it on an idle machine: a second
process on two cores changes every figure here.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from nerf.io import atomic_write_json, atomic_write_text

NETWORKS = {"1 GbE": 125e6, "10 GbE": 1.25e9, "100 GbE": 12.5e9}
"""Bandwidths (bytes/s) of the projection."""
LATENCY_S = 50e-6
"""Per-message latency assumed for the projection (one hop of a ring, TCP on a LAN)."""


def _torchrun(ranks: int) -> list[str]:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    return [*launcher, f"--nproc-per-node={ranks}", "--no-python"]


def _timed(command: list[str], env: dict[str, str] | None = None) -> float:
    start = time.perf_counter()
    done = subprocess.run(
        command, env={**os.environ, **(env or {})}, capture_output=True, text=True
    )
    if done.returncode != 0:
        sys.exit(f"failed: {' '.join(command)}\n{done.stderr[-2000:]}")
    return time.perf_counter() - start


def _checkpoint(out: Path, records: list[dict]) -> None:
    """The records so far (a study cut short keeps what it measured)."""
    atomic_write_json(out / "partial.json", records)


def _load() -> float:
    return os.getloadavg()[0]


def dataset_runs(out: Path, views: int, repeats: int) -> list[dict]:
    split_views = ["--train-views", str(views), "--val-views", "1", "--test-views", "2"]
    variants = {
        "1 process x 1 thread": (["--workers", "1"], None),
        "1 process, 2 workers x 1 thread": (["--workers", "2"], None),
        "torchrun 2 ranks x 1 thread": ([], 2),
    }
    records = []
    for repeat in range(repeats):
        for preset in ("solids", "cloud"):
            for name, (flags, ranks) in variants.items():
                target = out / "datasets" / f"{preset}-{repeat}"
                shutil.rmtree(target, ignore_errors=True)
                command = ["nerf-make-scene", preset, str(target), "--quiet", *split_views, *flags]
                if ranks:
                    command = _torchrun(ranks) + command
                load = _load()
                seconds = _timed(command)
                manifest = json.loads((target / "dataset.json").read_text())
                rays = sum(manifest["views"].values())
                records.append(
                    {
                        "preset": preset,
                        "variant": name,
                        "repeat": repeat,
                        "wall_s": round(seconds, 2),
                        "views": rays,
                        "rays_per_s": manifest["rays_per_s"],
                        "load_before": round(load, 2),
                    }
                )
                print(records[-1], file=sys.stderr)
                _checkpoint(out, records)
    return records


def _time_to(metrics: Path, psnr: float) -> float | None:
    for line in metrics.read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") == "train" and (record.get("psnr") or 0) >= psnr:
            return record["time"]
    return None


def training_runs(out: Path, data: Path, seconds: float, repeats: int) -> list[dict]:
    records = []
    for repeat in range(repeats):
        for config in ("fast", "cpu"):
            variants = [("1 process x 2 threads", None, {}), ("torchrun 2 ranks x 1 thread", 2, {})]
            if config == "fast":  # the grid's tables: the whole gradient instead of its rows
                dense = {"NERF_SPARSE_SYNC": "dense"}
                variants.append(("torchrun 2 ranks, dense table sums", 2, dense))
            for index, (name, ranks, env) in enumerate(variants):
                run = out / "runs" / f"{config}-{index}-{repeat}"
                shutil.rmtree(run, ignore_errors=True)
                threads = "train.threads=1" if ranks else "train.threads=2"
                command = ["nerf-train", config, "--out", str(run), f"data.path={data}"]
                command += [f"train.max_seconds={seconds}", "train.max_steps=null", threads]
                command += ["logging.progress_bar=false", "logging.val_every_steps=0"]
                if ranks:
                    command = _torchrun(ranks) + command
                load = _load()
                _timed(command, env)
                info = json.loads((run / "run.json").read_text())
                records.append(
                    {
                        "config": config,
                        "variant": name,
                        "repeat": repeat,
                        "steps": info["step"],
                        "steps_per_s": round(info["step"] / info["elapsed_seconds"], 2),
                        "seconds_to_28db": _time_to(run / "metrics.jsonl", 28.0),
                        "val_psnr": info["val_psnr"],
                        "gradient_bytes_per_step": info.get("gradient_bytes_per_step"),
                        "load_before": round(load, 2),
                    }
                )
                print(records[-1], file=sys.stderr)
                _checkpoint(out, records)
    return records


def projection(training: list[dict]) -> list[dict]:
    """Steps per second on ``N`` machines (one rank each, same global batch) from one machine's
    measured single-process step time and the gradient's size."""
    rows = []
    for config in sorted({r["config"] for r in training}):
        alone = [r for r in training if r["config"] == config and r["variant"].startswith("1")]
        ranked = [
            r
            for r in training
            if r["config"] == config
            and r["gradient_bytes_per_step"]
            and "dense" not in r["variant"]
        ]
        if not alone or not ranked:
            continue
        step_s = 1.0 / max(r["steps_per_s"] for r in alone)
        grad = max(r["gradient_bytes_per_step"] for r in ranked)
        for network, beta in NETWORKS.items():
            speedups = {}
            for n in (2, 4, 8, 16, 32):
                t = step_s / n + 2 * (n - 1) / n * grad / beta + 2 * (n - 1) * LATENCY_S
                speedups[n] = round(step_s / t, 2)
            rows.append(
                {"config": config, "network": network, "step_s": step_s, "bytes": grad, **speedups}
            )
    return rows


def markdown(result: dict) -> str:
    lines = ["# One process against two ranks", ""]
    lines += ["| dataset | variant | wall s (runs) | rays/s |", "|---|---|---|---|"]
    by = {}
    for r in result["datasets"]:
        by.setdefault((r["preset"], r["variant"]), []).append(r)
    for (preset, variant), rs in by.items():
        walls = sorted(r["wall_s"] for r in rs)
        rays = sorted(r["rays_per_s"] for r in rs)
        lines.append(
            f"| {preset} ({rs[0]['views']} views) | {variant} | "
            f"{' / '.join(f'{w:.1f}' for w in walls)} | {rays[0]:,.0f}-{rays[-1]:,.0f} |"
        )
    lines += ["", "| training | variant | steps/s (runs) | s to 28 dB | validation dB |"]
    lines += ["|---|---|---|---|---|"]
    by = {}
    for r in result["training"]:
        by.setdefault((r["config"], r["variant"]), []).append(r)
    for (config, variant), rs in by.items():
        lines.append(
            f"| {config} | {variant} | {' / '.join(str(r['steps_per_s']) for r in rs)} | "
            f"{' / '.join(str(r['seconds_to_28db']) for r in rs)} | "
            f"{' / '.join(format(r['val_psnr'], '.2f') for r in rs if r['val_psnr'])} |"
        )
    lines += ["", "| config | network | gradient MB/step | step s | x2 | x4 | x8 | x16 | x32 |"]
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    for r in result["projection"]:
        lines.append(
            f"| {r['config']} | {r['network']} | {r['bytes'] / 1e6:.2f} | {r['step_s']:.3f} | "
            + " | ".join(str(r[n]) for n in (2, 4, 8, 16, 32))
            + " |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--views", type=int, default=24, help="training views per dataset")
    parser.add_argument("--seconds", type=float, default=60.0, help="training budget per run")
    parser.add_argument("--skip-datasets", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    data = args.out / "solids-train"
    if not (data / "dataset.json").exists():
        subprocess.run(["nerf-make-scene", "solids", str(data), "--quiet"], check=True)
    result = {
        "datasets": [] if args.skip_datasets else dataset_runs(args.out, args.views, args.repeats),
        "training": training_runs(args.out, data, args.seconds, args.repeats),
    }
    result["projection"] = projection(result["training"])
    atomic_write_json(args.out / "distributed.json", result)
    atomic_write_text(args.out / "distributed.md", markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
