"""Memory retention (nerf.runtime): a repeated training step stops page-faulting its buffers."""

import resource

import pytest
import torch
import torch.nn.functional as F

from nerf import NeRFField, NeRFFieldOptions
from nerf.runtime import set_memory_retention


def _faults_per_step(retain: bool, steps: int = 6) -> float:
    if not set_memory_retention(retain):
        pytest.skip("memory retention needs glibc")
    torch.manual_seed(0)
    field = NeRFField(NeRFFieldOptions(depth=3, width=64, skips=[1], head_width=32))
    positions = 3.0 * torch.rand(16384, 3) - 1.5
    directions = F.normalize(torch.randn(16384, 3), dim=-1)

    def step():
        rgb, sigma = field(positions, directions)
        (rgb.square().mean() + sigma.mean()).backward()
        field.zero_grad(set_to_none=True)

    step()
    step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        step()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / steps


def test_retention_stops_the_page_faults_of_a_repeated_step():
    try:
        default = _faults_per_step(False)
        retained = _faults_per_step(True)
    finally:
        set_memory_retention(False)
    # Each step allocates tens of MB of activations: with glibc's defaults they are mmapped and
    # faulted in afresh every step (4 KiB per fault); retained, they are reused.
    assert default > 1000
    assert retained < default / 4
