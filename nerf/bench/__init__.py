"""The CPU benchmark: roofline, field throughput, time to quality and render speed.

One command (``nerf-bench``) measures on the current machine, in one run:

* **ceilings** (:mod:`nerf.bench.peaks`): the machine's fp32 FMA peak (one core, every thread),
  AMX bf16 peak (where the CPU has AMX) and sustained memory bandwidth, measured by kernels that
  do nothing else;
* **roofline** (:mod:`nerf.bench.roofline`, :mod:`nerf.bench.rounds`): PyTorch's fp32 and bf16
  matmul GFLOP/s at the shapes of the MLPs' own training products (the *library* rate), and
  each field's forward + backward throughput for every ``field.mlp.kernel`` this machine runs,
  each as a share of its roofline ``min(peak, intensity x bandwidth)`` from those ceilings;
* **repetition and noise** (:mod:`nerf.bench.repeat`): every figure the median and range of
  interleaved rounds in fresh processes, speed-ups from paired runs, and runs taken while the
  machine was busy flagged;
* **time to quality** (:mod:`nerf.bench.quality`): training wall time (evaluation excluded) to
  reach 25, 28 and 30 dB test PSNR on each dataset given, through ``nerf-train``'s own step
  (:func:`nerf.train.state.next_batch` and :func:`~nerf.train.state.train_step`), with the
  PSNR-vs-time curve, rays/s and samples/s;
* **rendering**: milliseconds per test frame.

:mod:`nerf.bench.configs` names the configurations (:data:`CONFIGS`): each one's training
preset, overrides, baseline (the speed-up rows of the report) and budget group.
:mod:`nerf.bench.report` writes ``bench.md`` and ``psnr_vs_time.png`` next to ``bench.json``.
The test suite only runs ``--quick`` on a tiny dataset; benchmarks are never timed tests.
"""

from __future__ import annotations

from nerf.bench.configs import BUDGET_GROUPS, CONFIGS, BenchConfig, bench_config
from nerf.bench.machine import machine_info
from nerf.bench.main import main
from nerf.bench.micro import (
    field_throughput,
    linear_flops,
    matmul_rates,
    time_call,
    training_matmuls,
)
from nerf.bench.peaks import hardware_ceilings
from nerf.bench.quality import THRESHOLDS_DB, QualityRun, prepare_run, time_to_quality
from nerf.bench.repeat import flag_busy, noise_probe, paired_ratios, schedule, spread
from nerf.bench.report import lever_speedups, markdown, psnr_at
from nerf.bench.roofline import attainable, bound, compute_ceiling, roofline_point
from nerf.bench.rounds import micro_benchmarks

__all__ = [
    "BUDGET_GROUPS",
    "CONFIGS",
    "THRESHOLDS_DB",
    "BenchConfig",
    "QualityRun",
    "attainable",
    "bench_config",
    "bound",
    "compute_ceiling",
    "field_throughput",
    "flag_busy",
    "hardware_ceilings",
    "lever_speedups",
    "linear_flops",
    "machine_info",
    "main",
    "markdown",
    "matmul_rates",
    "micro_benchmarks",
    "noise_probe",
    "paired_ratios",
    "prepare_run",
    "psnr_at",
    "roofline_point",
    "schedule",
    "spread",
    "time_call",
    "time_to_quality",
    "training_matmuls",
]
