"""The memory estimate that refuses oversized configs before anything is allocated."""

from __future__ import annotations

import pytest

from nerf.config import config_from_dict
from nerf.errors import ConfigError
from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.mlp import NeRFField, NeRFFieldOptions
from nerf.train import budget


@pytest.mark.parametrize(
    "options",
    [
        NeRFFieldOptions(),
        NeRFFieldOptions(depth=3, width=64, skips=[], head_width=32),
        NeRFFieldOptions(depth=4, width=48, skips=[1, 3], view_dependent=False),
        NeRFFieldOptions(
            depth=2, width=16, skips=[], position_frequencies=0, direction_frequencies=0
        ),
    ],
)
def test_mlp_parameter_count_is_the_networks(options):
    assert options.parameter_count() == sum(p.numel() for p in NeRFField(options).parameters())


@pytest.mark.parametrize(
    "options",
    [
        GridFieldOptions(initial_resolution=6, resolution=6),
        GridFieldOptions(initial_resolution=5, resolution=9, view_dependent=False, mlp_depth=0),
        GridFieldOptions(initial_resolution=4, resolution=4, n_features=3, mlp_depth=3),
    ],
)
def test_grid_parameter_count_is_the_fields(options):
    field = GridField(options)
    assert options.parameter_count(options.initial_resolution) == sum(
        p.numel() for p in field.parameters()
    )


def test_field_bytes_count_value_gradient_and_two_moments_per_network():
    config = config_from_dict({"field": {"mlp": {"depth": 2, "width": 8, "skips": []}}})
    n = config.field.mlp.parameter_count()
    assert budget.field_bytes(config)[0] == 2 * 4 * 4 * n
    config = config_from_dict(
        {"field": {"separate_fine": False, "mlp": {"depth": 2, "width": 8, "skips": []}}}
    )
    assert budget.field_bytes(config)[0] == 4 * 4 * n


def test_an_oversized_step_is_refused_with_the_estimate_and_the_keys(monkeypatch):
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 2**30)
    small = {"field": {"mlp": {"depth": 2, "width": 32, "skips": []}}, "eval": {"chunk": 1024}}
    config = config_from_dict({**small, "sampling": {"rays_per_batch": 1024}})
    budget.check_training_memory(config)  # a small network's step fits in 1 GiB...
    config = config_from_dict({**small, "sampling": {"rays_per_batch": 2**20}})
    with pytest.raises(ConfigError) as info:  # ...a thousand times the rays do not
        budget.check_training_memory(config)
    message = str(info.value)
    samples = 64 + 128
    step = 2**20 * samples * budget.bytes_per_sample(config, backward=True)
    assert f"{step / 2**30:.2f} GiB a training step: sampling.rays_per_batch=1048576" in message
    assert "render.n_coarse=64 + render.n_fine=128" in message and "\n" not in message
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: None)
    budget.check_training_memory(config)  # unknown memory: no refusal


def test_the_occupancy_cap_and_the_render_chunk_are_counted(monkeypatch):
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 2**30)
    config = config_from_dict({"occupancy": {"enabled": True, "grid": {"resolution": 1024}}})
    with pytest.raises(ConfigError, match=r"5\.00 GiB occupancy grid"):
        budget.check_training_memory(config)
    config = config_from_dict({"eval": {"chunk": 2**22}})
    with pytest.raises(ConfigError, match=r"eval\.chunk=4194304"):
        budget.check_render_memory(config)
