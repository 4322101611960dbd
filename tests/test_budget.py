"""The memory estimate that refuses oversized configs before anything is allocated."""

from __future__ import annotations

import pytest
import torch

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
    with pytest.raises(ConfigError, match=r"over data\.max_memory_gb=8"):
        budget.check_training_memory(config)  # unknown memory: the configured limit still holds
    roomy = config_from_dict(
        {**small, "sampling": {"rays_per_batch": 2**20}, "data": {"max_memory_gb": 1000.0}}
    )
    budget.check_training_memory(roomy)  # unknown memory, a limit it fits: no refusal


def test_the_occupancy_cap_and_the_render_chunk_are_counted(monkeypatch):
    monkeypatch.setattr(budget, "available_memory_bytes", lambda: 2**30)
    config = config_from_dict({"occupancy": {"enabled": True, "grid": {"resolution": 1024}}})
    with pytest.raises(ConfigError, match=r"5\.00 GiB occupancy grid"):
        budget.check_training_memory(config)
    config = config_from_dict({"eval": {"chunk": 2**22}})
    with pytest.raises(ConfigError, match=r"eval\.chunk=4194304"):
        budget.check_render_memory(config)


def _allocated_field_bytes(state) -> int:
    """Bytes the fields and the optimiser hold after a step: parameters, gradients, the
    row-sparse tables' masks, and Adam's moments."""
    seen: set[int] = set()
    total = 0
    for p in state.parameters():
        for t in (p, p.grad, getattr(p, "touched_rows", None)):
            if t is not None and t.data_ptr() not in seen:
                seen.add(t.data_ptr())
                total += t.numel() * t.element_size()
    for param_state in state.optimizer.state.values():
        for t in param_state.values():
            if torch.is_tensor(t) and t.numel() > 1:
                total += t.numel() * t.element_size()
    return total


@pytest.mark.parametrize(
    "field",
    [
        {"kind": "hash", "hash": {"n_levels": 6, "log2_hashmap_size": 14, "finest_resolution": 96}},
        {"kind": "hash", "hash": {"n_levels": 4, "n_features": 4, "sparse_updates": False}},
        {"kind": "grid", "grid": {"resolution": 40, "initial_resolution": 40}},
        {"kind": "mlp", "mlp": {"depth": 3, "width": 64, "skips": []}},
        {"kind": "tensorf", "tensorf": {"resolution": 65, "upsample_progress": []}},
        {
            "kind": "tensorf",
            "tensorf": {"resolution": 33, "initial_resolution": 33, "sparse_updates": False},
        },
    ],
    ids=["hash", "hash-dense-adam", "grid", "mlp", "tensorf", "tensorf-dense-adam"],
)
def test_the_field_estimate_is_what_a_training_step_allocates(field, blob_dataset):
    """``field_bytes`` (stated in the config docs, checked before training) against the bytes
    the fields and Adam hold after a real step, within 10 %."""
    from nerf.data import load_split
    from nerf.train.state import create_state, next_batch, train_step

    config = config_from_dict(
        {
            "field": {"separate_fine": False, **field},
            "sampling": {"rays_per_batch": 64},
            "render": {"n_coarse": 8, "n_fine": 0, "near": 2.0, "far": 6.0},
        }
    )
    images = load_split(blob_dataset, "train")
    state = create_state(config)
    peak = {}
    zero_grad = state.optimizer.zero_grad

    def measured_zero_grad(*args, **kwargs):  # after the update, before dense grads are dropped
        peak["bytes"] = _allocated_field_bytes(state)
        return zero_grad(*args, **kwargs)

    state.optimizer.zero_grad = measured_zero_grad
    train_step(state, next_batch(state, images), lr=1e-3)
    estimate = budget.field_bytes(config)[0]
    allocated = peak["bytes"]
    assert abs(estimate - allocated) <= 0.1 * allocated, (estimate, allocated)


def test_fields_over_data_max_memory_gb_are_refused_before_training():
    config = config_from_dict(
        {"data": {"max_memory_gb": 0.1}, "field": {"kind": "hash", "separate_fine": False}}
    )
    with pytest.raises(ConfigError, match=r"fields with gradients.*over data\.max_memory_gb=0\.1"):
        budget.check_training_memory(config)
    budget.check_training_memory(config_from_dict({"field": {"kind": "hash"}}))
