"""The voxel-grid field: interpolation against grid_sample, upsampling, and fitting a known volume."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nerf.fields.grid import (
    GridField,
    GridFieldOptions,
    cauchy_sparsity,
    total_variation,
    trilinear_corners,
    trilinear_interpolate,
)

AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensors: one thread avoids OpenMP barriers (and a busy machine's scheduling)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _grid_sample_reference(table: torch.Tensor, res: int, positions: torch.Tensor):
    """F.grid_sample on the same vertices: grid_sample's (x, y, z) index (W, H, D)."""
    grid = table.reshape(res, res, res, -1).permute(3, 0, 1, 2)[None]  # (1, C, D=i, H=j, W=k)
    coords = positions.flip(-1).reshape(1, 1, 1, -1, 3)  # x -> k, y -> j, z -> i
    return F.grid_sample(grid, coords, align_corners=True).reshape(table.shape[1], -1).T


def test_interpolation_matches_grid_sample_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    res, channels = 9, 5
    table = torch.randn(res**3, channels, generator=g, requires_grad=True)
    positions = torch.rand(2000, 3, generator=g) * 2 - 1
    indices, weights, inside = trilinear_corners(positions, AABB, res)
    assert inside.all()
    torch.testing.assert_close(weights.sum(-1), torch.ones(2000))
    mine = trilinear_interpolate(table, indices, weights)
    ref = _grid_sample_reference(table, res, positions)
    torch.testing.assert_close(mine, ref, atol=1e-5, rtol=1e-5)
    upstream = torch.randn(2000, channels, generator=g)
    (grad,) = torch.autograd.grad((mine * upstream).sum(), table)
    (grad_ref,) = torch.autograd.grad((ref * upstream).sum(), table)
    torch.testing.assert_close(grad, grad_ref, atol=1e-5, rtol=1e-5)


def test_zero_density_outside_the_box_and_initial_opacity():
    field = GridField(
        GridFieldOptions(
            aabb=[-1, -1, -1, 1, 1, 1], initial_resolution=8, resolution=8, upsample_steps=[]
        )
    )
    sigma = field.density(torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, -1.01]]))
    assert sigma[1] == 0 and sigma[2] == 0
    alpha = 1 - torch.exp(-sigma[0] * field.options.initial_step)
    assert float(alpha.detach()) == pytest.approx(field.options.initial_alpha, rel=1e-3)


def test_upsampling_preserves_a_linear_field_and_follows_the_schedule():
    options = GridFieldOptions(
        aabb=[-1, -1, -1, 1, 1, 1], initial_resolution=8, resolution=32, upsample_steps=[10, 20]
    )
    field = GridField(options)
    assert [field.resolution_at(s) for s in (0, 9, 10, 19, 20, 99)] == [8, 8, 16, 16, 32, 32]
    with torch.no_grad():
        ticks = torch.linspace(-1, 1, 8)
        ijk = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
        field.density_grid.copy_(ijk @ torch.tensor([[1.0], [-2.0], [0.5]]))  # raw linear
    points = torch.rand(500, 3) * 2 - 1
    before = field.density(points)
    assert not field.maybe_upsample(5)
    assert field.maybe_upsample(10) and field.resolution == 16
    assert field.density_grid.shape == (16**3, 1)
    torch.testing.assert_close(field.density(points), before, atol=1e-4, rtol=1e-4)
    # A checkpoint of the upsampled field loads into a fresh one.
    fresh = GridField(options)
    fresh.load_state_dict(field.state_dict())
    torch.testing.assert_close(fresh.density(points), before, atol=1e-4, rtol=1e-4)


def _target(positions: torch.Tensor):
    """A Gaussian blob of density and a smooth colour field."""
    sigma = 20.0 * torch.exp(-((positions - 0.1) ** 2).sum(-1) / (2 * 0.3**2))
    rgb = 0.5 + 0.4 * torch.sin(2.0 * positions + torch.tensor([0.0, 1.0, 2.0]))
    return rgb, sigma


def test_fits_a_known_volume():
    torch.manual_seed(0)
    options = GridFieldOptions(
        aabb=[-1, -1, -1, 1, 1, 1],
        initial_resolution=12,
        resolution=24,
        upsample_steps=[150],
        n_features=6,
        mlp_width=32,
        view_dependent=True,
    )
    field = GridField(options)
    g = torch.Generator().manual_seed(1)

    def make_optimizer():
        return torch.optim.Adam(field.param_groups(1.0), eps=1e-8)

    optimizer = make_optimizer()
    for step in range(300):
        if field.maybe_upsample(step):
            optimizer = make_optimizer()
        positions = torch.rand(2048, 3, generator=g) * 2 - 1
        directions = F.normalize(torch.randn(2048, 3, generator=g), dim=-1)
        rgb_true, sigma_true = _target(positions)
        rgb, sigma = field(positions, directions)
        loss = F.mse_loss(rgb, rgb_true) + F.mse_loss(sigma / 20.0, sigma_true / 20.0)
        loss = loss + field.regularization()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    positions = torch.rand(20000, 3, generator=g) * 2 - 1
    directions = F.normalize(torch.randn(20000, 3, generator=g), dim=-1)
    rgb_true, sigma_true = _target(positions)
    with torch.no_grad():
        rgb, sigma = field(positions, directions)
    # Stated accuracy: density RMS error under 2% of its peak, colour RMS error under 0.02.
    assert ((sigma - sigma_true) ** 2).mean().sqrt() < 0.02 * 20.0
    assert ((rgb - rgb_true) ** 2).mean().sqrt() < 0.02


def test_regularisers():
    res = 6
    constant = torch.ones(res**3, 2)
    assert total_variation(constant, res) == 0
    ramp = torch.arange(res, dtype=torch.float32)[:, None, None].expand(res, res, res)
    assert total_variation(ramp.reshape(-1, 1), res) == pytest.approx(1.0)
    assert cauchy_sparsity(torch.zeros(10)) == 0
    assert cauchy_sparsity(torch.ones(10), scale=2.0) == pytest.approx(
        torch.log1p(torch.tensor(2.0))
    )
    with pytest.raises(ValueError, match="aabb"):
        GridFieldOptions(aabb=[0, 0, 0, 1, 1])


def test_exp_activation_initial_opacity_and_progress_schedule():
    opts = GridFieldOptions(
        aabb=[-1, -1, -1, 1, 1, 1],
        initial_resolution=8,
        resolution=32,
        upsample_steps=[1000, 2000],
        upsample_progress=[0.25, 0.5],
        density_activation="exp",
    )
    field = GridField(opts)
    sigma = field.density(torch.zeros(1, 3))
    alpha = 1 - torch.exp(-sigma[0] * opts.initial_step)
    assert float(alpha.detach()) == pytest.approx(opts.initial_alpha, rel=1e-3)
    assert [field.resolution_at(0, p) for p in (0.0, 0.3, 0.6)] == [8, 16, 32]
    assert field.resolution_at(1500) == 16  # without progress: the step schedule
    assert field.maybe_upsample(3, progress=0.3) and field.resolution == 16
    rgb = field.color(torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3))
    torch.testing.assert_close(
        rgb, field(torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3))[0]
    )
    with pytest.raises(ValueError):
        GridFieldOptions(density_activation="relu")
