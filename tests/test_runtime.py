"""Memory retention (nerf.runtime): a repeated training step stops page-faulting its buffers."""

import resource
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from nerf import NeRFField, NeRFFieldOptions
from nerf.runtime import set_memory_retention


def _faults_per_step(retain: bool, steps: int = 8) -> float:
    """Median page faults per step (sporadic faults, e.g. the kernel reclaiming idle pages, do
    not move the median)."""
    if not set_memory_retention(retain):
        pytest.skip("memory retention needs glibc")
    torch.manual_seed(0)
    # 65,536 x 128 float32 activations are 32 MiB: above glibc's largest dynamic mmap threshold
    # (32 MiB on 64-bit), so by default every one of them is mmapped afresh each step.
    field = NeRFField(NeRFFieldOptions(depth=2, width=128, skips=[], head_width=32))
    positions = 3.0 * torch.rand(65536, 3) - 1.5
    directions = F.normalize(torch.randn(65536, 3), dim=-1)

    def step():
        rgb, sigma = field(positions, directions)
        (rgb.square().mean() + sigma.mean()).backward()
        field.zero_grad(set_to_none=True)

    for _ in range(5):  # the heap grows to its working size
        step()
    counts = []
    for _ in range(steps):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        step()
        counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return float(statistics.median(counts))


def _faults_in_fresh_process(retain: bool) -> float:
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_runtime; "
        f"print(test_runtime._faults_per_step({retain}))"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=120
    )
    return float(result.stdout.split()[-1])


def test_retention_stops_the_page_faults_of_a_repeated_step():
    """Each mode in a fresh interpreter: glibc's own dynamic thresholds cannot be restored once
    any mallopt call has been made, and the rest of the test session should not inherit either."""
    default = _faults_in_fresh_process(False)
    retained = _faults_in_fresh_process(True)
    # By default each 32 MiB activation is faulted in afresh every step (8192 faults of 4 KiB);
    # retained, the step reuses warm pages.
    assert default > 8192, default
    assert retained < default / 100, (retained, default)
