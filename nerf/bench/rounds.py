"""The micro-benchmarks in interleaved rounds, and every figure held against its roofline.

A *configuration* here is one measurement: the hardware ceilings (:mod:`nerf.bench.peaks`),
PyTorch's matmul rates at every product shape (the "library" column), or one field variant's
forward + backward pass. :func:`micro_benchmarks` runs ``repetitions`` rounds of all of them,
each round in its own random order (:func:`nerf.bench.repeat.schedule`), each configuration in a
fresh process (``isolate``), between two noise probes. A configuration's figure is then the
median and range over rounds of its per-round median; speed-ups over the fp32 module pass of the
same network are ranges of per-round ratios (:func:`nerf.bench.repeat.paired_ratios`); every
pass and product gets its roofline point (:func:`nerf.bench.roofline.roofline_point`) against
the ceilings measured in the same benchmark.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

import torch

from nerf.bench.micro import field_throughput, matmul_rates, mlp_kernels, training_matmuls
from nerf.bench.peaks import hardware_ceilings, reference_loop
from nerf.bench.repeat import MIN_REPETITIONS, paired_ratios, run_schedule, schedule, spread
from nerf.bench.roofline import ITEMSIZE, compute_ceiling, pass_traffic, roofline_point
from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.mlp import NeRFField, NeRFFieldOptions
from nerf.runtime import native_bf16

__all__ = ["micro_benchmarks", "micro_jobs", "run_micro_job", "summarise"]


def _default_mlps(quick: bool, presets: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    if quick:
        return {"mlp 2x32": {"depth": 2, "width": 32, "skips": [], "head_width": 16}}
    from nerf.config import load_config

    mlps = {}
    for preset in presets:
        options = load_config(preset).field.mlp
        mlps[f"mlp {options.depth}x{options.width} ({preset})"] = dataclasses.asdict(options)
    return mlps


def micro_jobs(
    quick: bool, mlp_presets: tuple[str, ...] = ("paper", "cpu"), n_points: int | None = None
) -> dict[str, dict[str, Any]]:
    """Every configuration of the micro-benchmarks, by name: a plain-value job for
    :func:`run_micro_job` (so that it can be sent to a fresh process).

    Args:
        quick: tiny sizes and short measurements (for the test suite).
        mlp_presets: the training presets whose MLPs are timed (ignored under ``quick``).
        n_points: points per field pass (default: 65,536; 1,024 under ``quick``).
    """
    n = n_points or (1024 if quick else 65536)
    seconds = 0.005 if quick else 1.0
    mlps = _default_mlps(quick, mlp_presets)
    jobs: dict[str, dict[str, Any]] = {"ceilings": {"kind": "ceilings", "quick": quick}}
    shapes = set()
    for name, options in mlps.items():
        shapes |= set(training_matmuls(NeRFField(NeRFFieldOptions(**options)), n))
        for bf16, kernel in mlp_kernels():
            jobs[f"{name} | {'bf16' if bf16 else 'fp32'} | {kernel}"] = {
                "kind": "mlp",
                "name": name,
                "options": {**options, "kernel": kernel},
                "bf16": bf16,
                "n_points": n,
                "seconds": seconds,
            }
    res = 24 if quick else 128
    for bf16 in (False, True):
        jobs[f"grid {res}^3 | {'bf16' if bf16 else 'fp32'} | -"] = {
            "kind": "grid",
            "name": f"grid {res}^3",
            "resolution": res,
            "bf16": bf16,
            "n_points": n,
            "seconds": seconds,
        }
    jobs["matmuls"] = {
        "kind": "matmuls",
        "shapes": sorted(shapes),
        "seconds": 0.005 if quick else 0.2,
    }
    return jobs


def run_micro_job(job: dict[str, Any], threads: int | None = None) -> dict[str, Any]:
    """One configuration of :func:`micro_jobs`, measured in this process (``threads``: torch
    threads to set first)."""
    if threads is not None:
        torch.set_num_threads(threads)
    kind = job["kind"]
    if kind == "ceilings":
        return hardware_ceilings(job["quick"])
    if kind == "matmuls":
        return {"matmuls": matmul_rates([tuple(s) for s in job["shapes"]], job["seconds"])}
    if kind == "mlp":
        torch.manual_seed(0)  # the same weights for every variant
        module = NeRFField(NeRFFieldOptions(**job["options"]))
    else:
        r = job["resolution"]
        module = GridField(GridFieldOptions(initial_resolution=r, resolution=r, upsample_steps=[]))
    record = field_throughput(
        module, job["n_points"], bf16=job["bf16"], min_run_time=job["seconds"]
    )
    return {"name": job["name"], **record}


def _isolated(job: dict[str, Any], threads: int) -> dict[str, Any]:
    """:func:`run_micro_job` in a fresh interpreter (no allocator or cache state carried over)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(run_micro_job, (job, threads))


def _ceilings(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """The ceilings over every round: each one's median over rounds of the round's median, and
    the range of all its samples."""
    first_result = rounds[0]["result"]
    merged: dict[str, Any] = {
        "cores": first_result["cores"],
        "last_level_cache_bytes": first_result.get("last_level_cache_bytes"),
    }
    for key in ("fma_core", "fma_all", "amx", "bandwidth"):
        first = rounds[0]["result"][key]
        if "samples" not in first:
            merged[key] = first
            continue
        medians = [r["result"][key]["median"] for r in rounds]
        samples = [s for r in rounds for s in r["result"][key]["samples"]]
        whole = spread(samples)
        merged[key] = {
            **{k: v for k, v in first.items() if k not in ("samples", "median", "min", "max")},
            "median": spread(medians)["median"],
            "min": whole["min"],
            "max": whole["max"],
            "n": len(samples),
            "rounds": len(rounds),
        }
    return merged


def _busy(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    flagged = [r for r in rounds if r["busy"]]
    return {
        "busy_rounds": len(flagged),
        "busy_reasons": sorted({b for r in flagged for b in r["busy"]}),
    }


def summarise(records: list[dict[str, Any]], native: bool) -> dict[str, Any]:
    """The report's ``ceilings``, ``matmuls`` and ``fields`` from :func:`run_schedule`'s
    records of :func:`micro_jobs` (every configuration measured in every round).

    Args:
        records: the records.
        native: whether this CPU multiplies bf16 natively (:func:`nerf.runtime.native_bf16`).
    """
    by_name: dict[str, list[dict[str, Any]]] = {}
    for record in records:
        by_name.setdefault(record["name"], []).append(record)
    ceilings = {**_ceilings(by_name["ceilings"]), **_busy(by_name["ceilings"])}
    bandwidth = ceilings["bandwidth"]
    peaks = {d: compute_ceiling(d, ceilings, native) for d in ITEMSIZE}
    cache = ceilings["last_level_cache_bytes"]

    def in_cache(moved: float) -> bool:
        """Whether a kernel moving ``moved`` bytes fits the last-level cache (its repetitions
        then read cache, not memory: the bandwidth roof does not bound it)."""
        return cache is not None and moved <= cache

    matmuls = []
    rounds = by_name.get("matmuls", [])
    for i, first in enumerate(rounds[0]["result"]["matmuls"] if rounds else []):
        row: dict[str, Any] = {"shape": first["shape"], "rounds": len(rounds), **_busy(rounds)}
        for dtype in ITEMSIZE:
            seconds = spread(
                [r["result"]["matmuls"][i][f"{dtype}_seconds"]["median"] for r in rounds]
            )
            flops, moved = pass_traffic([tuple(first["shape"])], ITEMSIZE[dtype])
            row[dtype] = {
                "seconds": seconds,
                "in_cache": in_cache(moved),
                **roofline_point(flops, moved, seconds, peaks[dtype], bandwidth),
            }
        matmuls.append(row)

    fields = []
    times_by_name: dict[str, dict[int, float]] = {}
    for name, rounds in by_name.items():
        if name in ("ceilings", "matmuls"):
            continue
        first = rounds[0]["result"]
        times = {r["round"]: r["result"]["seconds"]["median"] for r in rounds}
        times_by_name[name] = times
        seconds = spread(list(times.values()))
        dtype = "bf16" if first["bf16"] else "fp32"
        flops, moved = pass_traffic([tuple(s) for s in first["products"]], ITEMSIZE[dtype])
        row = {
            "config": name,
            "name": first["name"],
            "bf16": first["bf16"],
            "kernel": first["kernel"],
            "n_points": first["n_points"],
            "seconds": seconds,
            "rounds": len(rounds),
            "points_per_second": first["n_points"] / seconds["median"],
            "ceiling_unit": peaks[dtype]["note"],
            **roofline_point(flops, moved, seconds, peaks[dtype], bandwidth),
            **_busy(rounds),
        }
        fields.append(row)
    for row in fields:  # speed-ups over the same network's fp32 module pass, round by round
        base = f"{row['name']} | fp32 | module" if row["kernel"] else f"{row['name']} | fp32 | -"
        if base != row["config"] and base in times_by_name:
            row["speedup_over"] = base.replace(" | ", " ")
            row["speedup"] = paired_ratios(times_by_name[base], times_by_name[row["config"]])
    return {"ceilings": ceilings, "peaks": peaks, "matmuls": matmuls, "fields": fields}


def micro_benchmarks(
    quick: bool,
    repetitions: int = MIN_REPETITIONS,
    isolate: bool = True,
    seed: int = 0,
    mlp_presets: tuple[str, ...] = ("paper", "cpu"),
    n_points: int | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """The ceilings, the library's matmul rates and the field passes, in ``repetitions``
    interleaved rounds (see the module docstring).

    Args:
        quick: tiny sizes and short measurements (for the test suite).
        repetitions: rounds (every configuration once each).
        isolate: every configuration of every round in a fresh process.
        seed: the seed of the rounds' orders.
        mlp_presets: the training presets whose MLPs are timed.
        n_points: points per field pass (default: 65,536; 1,024 under ``quick``).
        on_record: called with every job's record as it completes (progress, partial output).

    Returns:
        :func:`summarise`'s ``ceilings``, ``peaks``, ``matmuls`` and ``fields``, with
        ``schedule`` (the ``[round, name]`` order run) and ``records`` (every job's noise probes
        and busy flags, its measurement left out).
    """
    jobs = micro_jobs(quick, mlp_presets, n_points)
    order = schedule(list(jobs), repetitions, seed)
    threads = torch.get_num_threads()

    def measure(name: str) -> dict[str, Any]:
        job = jobs[name]
        return _isolated(job, threads) if isolate else run_micro_job(job)

    records = run_schedule(
        order, measure, reference_loop(0.005 if quick else 0.02), os.cpu_count() or 1, on_record
    )
    summary = summarise(records, native_bf16())
    summary["schedule"] = [list(job) for job in order]
    summary["records"] = [{k: v for k, v in r.items() if k != "result"} for r in records]
    return summary
