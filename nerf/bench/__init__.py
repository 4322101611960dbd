"""The CPU benchmark: roofline, field throughput, time to quality and render speed.

One command (``nerf-bench``) measures on the current machine, in one run:

* **roofline** (:mod:`nerf.bench.micro`): fp32 and bf16 matmul GFLOP/s at the shapes of the
  MLPs' own training products, and each field's forward + backward throughput for every
  ``field.mlp.kernel`` this machine runs, as a fraction of the bf16 roofline;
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
    matmul_roofline,
    micro_benchmarks,
    time_call,
    training_matmuls,
)
from nerf.bench.quality import THRESHOLDS_DB, QualityRun, prepare_run, time_to_quality
from nerf.bench.report import lever_speedups, markdown, psnr_at

__all__ = [
    "BUDGET_GROUPS",
    "CONFIGS",
    "THRESHOLDS_DB",
    "BenchConfig",
    "QualityRun",
    "bench_config",
    "field_throughput",
    "lever_speedups",
    "linear_flops",
    "machine_info",
    "main",
    "markdown",
    "matmul_roofline",
    "micro_benchmarks",
    "prepare_run",
    "psnr_at",
    "time_call",
    "time_to_quality",
    "training_matmuls",
]
