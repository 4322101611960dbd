"""The machine a benchmark ran on: CPU, the ISA features the kernels care about, versions."""

from __future__ import annotations

import os
import platform
from typing import Any

import torch

from nerf.fields.kernels import native
from nerf.runtime import cpu_flags, cpu_model

__all__ = ["machine_info"]

_ISA_FLAGS = frozenset(
    {
        # x86: the vector and matrix units bf16 matmuls run on.
        "avx2",
        "avx512f",
        "avx512_bf16",
        "amx_bf16",
        "amx_tile",
        # ARM: their counterparts.
        "asimd",
        "sve",
        "bf16",
        "i8mm",
    }
)


def machine_info() -> dict[str, Any]:
    """CPU model, core count, the ISA flags relevant to bf16, torch version and threads, which
    kernels are available, and the load average when the benchmark started (other processes on
    a shared machine slow every figure down)."""
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "isa": sorted(cpu_flags() & _ISA_FLAGS),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "mkldnn": torch.backends.mkldnn.is_available(),
        "native_kernels": native.available(),
        "amx_tiles": native.amx_available(),
        "threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
