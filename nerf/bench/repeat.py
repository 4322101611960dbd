"""Repeated measurements: interleaved rounds, the spread of every figure, paired speed-ups and
the flags of runs taken while the machine was busy.

* :func:`schedule`: ``repetitions`` rounds, each running every configuration once in an order
  shuffled per round (seeded), so a slow stretch of a shared machine hits all configurations
  rather than one;
* :func:`spread`: median and range (min - max) of a figure's samples;
* :func:`paired_ratios`: a speed-up as the range of the per-round ratios of two configurations
  measured in the same round, not the ratio of two single runs;
* :func:`noise_probe` / :func:`flag_busy`: the load average, the other processes' runnable
  threads and a reference timing (a fixed fp32 FMA loop on every thread) before and after each
  configuration; a run is *busy* when other processes kept more than ``cores - 0.5`` threads
  runnable, or the reference ran more than :data:`REFERENCE_SLOWDOWN` slower than the best
  reference of the whole benchmark.

The 1-minute load average is recorded as the OS reports it, but the flag does not read it: it
counts the benchmark's own threads for a minute after they stop (on 2 cores it sits near 2 with
the benchmark alone). The instantaneous count of runnable threads (``/proc/loadavg``'s fourth
field), sampled while no measurement runs, less the sampling thread itself, is the other
processes' load.
"""

from __future__ import annotations

import os
import random
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

__all__ = [
    "MIN_REPETITIONS",
    "REFERENCE_SLOWDOWN",
    "flag_busy",
    "noise_probe",
    "paired_ratios",
    "run_schedule",
    "schedule",
    "spread",
]

MIN_REPETITIONS = 5
"""The fewest repetitions a figure of the report is the median and range of."""

REFERENCE_SLOWDOWN = 0.15
"""A reference timing more than 15 % slower than the benchmark's best marks the run busy."""


def spread(samples: Sequence[float]) -> dict[str, float]:
    """``{"median", "min", "max", "n"}`` of ``samples``.

    Raises:
        ValueError: no samples.
    """
    if not samples:
        raise ValueError("spread of no samples")
    return {
        "median": float(statistics.median(samples)),
        "min": float(min(samples)),
        "max": float(max(samples)),
        "n": len(samples),
    }


def schedule(names: Sequence[str], repetitions: int, seed: int = 0) -> list[tuple[int, str]]:
    """``(round, name)`` jobs: ``repetitions`` rounds of every name once, each round in its
    own random order (``random.Random(seed)``).

    Raises:
        ValueError: duplicate names, or fewer than 1 repetition.
    """
    if len(set(names)) != len(names):
        raise ValueError(f"configuration names repeat: {list(names)}")
    if repetitions < 1:
        raise ValueError(f"repetitions must be >= 1, got {repetitions}")
    rng = random.Random(seed)
    jobs = []
    for round_ in range(repetitions):
        order = list(names)
        rng.shuffle(order)
        jobs += [(round_, name) for name in order]
    return jobs


def paired_ratios(
    rounds_a: dict[int, float], rounds_b: dict[int, float]
) -> dict[str, float] | None:
    """The spread of ``a / b`` over the rounds both were measured in (``{round: value}``);
    ``None`` when they share no round. For times, ``baseline / config`` is the speed-up."""
    shared = sorted(rounds_a.keys() & rounds_b.keys())
    if not shared:
        return None
    return spread([rounds_a[r] / rounds_b[r] for r in shared])


def _runnable_others(samples: int, interval: float, path: str = "/proc/loadavg") -> float | None:
    """Mean runnable threads of the whole machine less this sampling thread (``/proc/loadavg``
    field 4, ``running/total``); ``None`` where it cannot be read."""
    counts = []
    for _ in range(samples):
        try:
            with open(path, encoding="ascii") as f:
                running = int(f.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        counts.append(max(0, running - 1))
        time.sleep(interval)
    return sum(counts) / len(counts)


def noise_probe(reference: Callable[[], float] | None, samples: int = 10) -> dict[str, Any]:
    """The machine's state now: ``load_average`` (1, 5, 15 min), ``runnable_others`` (other
    threads runnable, mean over ``samples`` reads 5 ms apart) and ``reference_seconds`` (the
    best of three timed calls of ``reference``, or ``None``)."""
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    others = _runnable_others(samples, 0.005)
    seconds = None
    if reference is not None:
        times = []
        for _ in range(3):
            start = time.perf_counter()
            reference()
            times.append(time.perf_counter() - start)
        seconds = min(times)
    return {"load_average": load, "runnable_others": others, "reference_seconds": seconds}


def flag_busy(
    probes: Sequence[dict[str, Any]],
    cores: int,
    best_reference: float | None,
    slowdown: float = REFERENCE_SLOWDOWN,
) -> list[str]:
    """Why a run whose ``probes`` (before and after it) are these was taken on a busy machine:
    one reason per probe over a limit, empty for a quiet run.

    Args:
        probes: :func:`noise_probe` records.
        cores: the machine's cores.
        best_reference: the fastest reference time of the benchmark (``None``: not judged).
        slowdown: the reference's tolerated slowdown over ``best_reference``.
    """
    reasons = []
    for probe in probes:
        others = probe.get("runnable_others")
        if others is not None and others > cores - 0.5:
            reasons.append(f"{others:.1f} other threads runnable (> {cores - 0.5:g})")
        seconds = probe.get("reference_seconds")
        if seconds and best_reference and seconds > (1 + slowdown) * best_reference:
            reasons.append(
                f"reference {100 * (seconds / best_reference - 1):.0f} % slower than the best "
                f"(> {100 * slowdown:.0f} %)"
            )
    return reasons


def run_schedule(
    jobs: Sequence[tuple[int, str]],
    measure: Callable[[str], dict[str, Any]],
    reference: Callable[[], float] | None,
    cores: int,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``measure(name)`` for every job of :func:`schedule` between two noise probes, then
    flag the busy ones against the best reference time of all probes.

    Returns:
        One record per job: ``round``, ``name``, ``result`` (what ``measure`` returned),
        ``probes`` (before, after) and ``busy`` (the reasons; empty when quiet).
    """
    records = []
    for round_, name in jobs:
        before = noise_probe(reference)
        result = measure(name)
        after = noise_probe(reference)
        record = {"round": round_, "name": name, "result": result, "probes": [before, after]}
        records.append(record)
        if on_record is not None:
            on_record(record)
    times = [p["reference_seconds"] for r in records for p in r["probes"] if p["reference_seconds"]]
    best = min(times) if times else None
    for record in records:
        record["busy"] = flag_busy(record["probes"], cores, best)
    return records
