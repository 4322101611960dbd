"""The occupancy grid never culls density above its threshold; marching through it loses nothing."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.cameras import Rays
from nerf.occupancy import OccupancyGrid, OccupancyOptions, render_rays_occupancy
from nerf.packed import unpack
from nerf.render import render_from_samples

AABB = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
CENTERS = torch.tensor([[0.3, -0.2, 0.1], [-0.45, 0.4, -0.3]])
RADII = torch.tensor([0.35, 0.2])


def blob_density(positions: torch.Tensor) -> torch.Tensor:
    """Two compactly supported bumps: ``50 (1 - |x - c|^2 / r^2)^2`` inside radius ``r``, else 0."""
    d2 = ((positions[:, None, :] - CENTERS) ** 2).sum(-1) / RADII**2  # (N, 2)
    return 50.0 * ((1.0 - d2).clamp_min(0.0) ** 2).sum(-1)


def blob_field(positions: torch.Tensor, directions: torch.Tensor):
    rgb = torch.sigmoid(3.0 * positions + directions)
    return rgb, blob_density(positions)


def _rays(n: int, seed: int) -> Rays:
    g = torch.Generator().manual_seed(seed)
    eye = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    target = torch.rand(n, 3, generator=g) * 1.2 - 0.6
    return Rays(eye, torch.nn.functional.normalize(target - eye, dim=-1))


def _cell_maxima(grid: OccupancyGrid, density_fn, per_side: int = 5) -> torch.Tensor:
    """Maximum density in each cell over a (per_side + 1)^3 lattice including its faces."""
    res = grid.resolution
    ticks = torch.linspace(0.0, 1.0, per_side + 1)
    sub = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    ijk = torch.stack(torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = grid.aabb[:3] + (ijk[:, None, :] + sub) * grid.cell_size  # (cells, sub, 3)
    sigma = density_fn(points.reshape(-1, 3)).reshape(res**3, -1)
    return sigma.amax(dim=1).reshape(res, res, res)


@pytest.mark.parametrize("alpha_threshold", [1e-3, 0.05])
def test_never_culls_a_cell_above_threshold(alpha_threshold):
    options = OccupancyOptions(resolution=24, n_steps=256, alpha_threshold=alpha_threshold)
    grid = OccupancyGrid(AABB, options)
    g = torch.Generator().manual_seed(0)
    grid.update(blob_density, step=0, generator=g)  # warm-up: every cell and corner
    maxima = _cell_maxima(grid, blob_density)
    must_keep = maxima > grid.density_threshold
    assert must_keep.any()
    assert grid.occupied[must_keep].all()
    # Random partial updates after warm-up keep the guarantee (the stored maxima only decay
    # where a visit sees less, and the corners of a static density see the same value).
    for step in range(options.warmup_steps, options.warmup_steps + 64, options.update_every):
        grid.update(blob_density, step=step, generator=g)
        assert grid.occupied[must_keep].all()
    # And it does skip: most of the box is empty.
    assert grid.occupied_fraction < 0.35


def test_empty_field_culls_everything_and_updates_are_seeded():
    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=16))
    grid.update(lambda x: torch.zeros(x.shape[0]), step=0)
    assert grid.occupied_fraction == 0.0
    samples = grid.march(_rays(32, 1), 0.0, 10.0)
    assert len(samples) == 0

    a, b = (OccupancyGrid(AABB, OccupancyOptions(resolution=16)) for _ in range(2))
    for grid in (a, b):
        gen = torch.Generator().manual_seed(3)
        grid.update(blob_density, 0, generator=gen)
        grid.update(blob_density, 1000, generator=gen)
    assert torch.equal(a.occupied, b.occupied)
    assert torch.equal(a.cell_density, b.cell_density)


def test_two_level_march_equals_one_level_and_brute_force():
    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=32, n_steps=300, coarse_factor=4))
    grid.update(blob_density, step=0)
    rays = _rays(200, 2)
    g = torch.Generator().manual_seed(5)
    two = grid.march(rays, 0.5, 6.0, generator=g)
    one_level = OccupancyGrid(AABB, OccupancyOptions(resolution=32, n_steps=300, coarse_factor=1))
    one_level.load_state_dict(grid.state_dict())
    one_level._refresh_coarse()
    one = one_level.march(rays, 0.5, 6.0, generator=torch.Generator().manual_seed(5))
    assert torch.equal(two.ray_indices, one.ray_indices)
    assert torch.equal(two.t_starts, one.t_starts)

    # Brute force for a few rays: every constant-step interval, filtered by its midpoint.
    u = 1.0 - torch.rand(200, generator=torch.Generator().manual_seed(5))
    for r in (0, 17, 101, 199):
        ray = rays[r : r + 1]
        t0, t1 = grid._clip(ray, 0.5, 6.0)
        t0, t1 = float(t0), float(t1)
        edges = [t0]
        k = 0
        while t0 + (k + float(u[r])) * grid.step_size < t1:
            edges.append(t0 + (k + float(u[r])) * grid.step_size)
            k += 1
        edges.append(t1)
        e = torch.tensor(edges)
        mids = 0.5 * (e[1:] + e[:-1])
        keep = grid.is_occupied(ray.origins + mids[:, None] * ray.directions)
        mine = two.t_starts[two.ray_indices == r]
        torch.testing.assert_close(mine, e[:-1][keep], atol=1e-5, rtol=0)


def test_marched_render_equals_dense_render():
    """Empty space contributes nothing: culled intervals hold zero density."""
    options = OccupancyOptions(resolution=32, n_steps=400, alpha_threshold=1e-6, early_stop_eps=0)
    grid = OccupancyGrid(AABB, options)
    grid.update(blob_density, step=0)
    rays = _rays(256, 7)
    near, far = 0.5, 6.0

    dense_grid = OccupancyGrid(AABB, options)  # never updated: everything occupied
    dense = dense_grid.march(rays, near, far)
    starts, mask = unpack(dense.t_starts, dense)
    ends, _ = unpack(dense.t_ends, dense)
    # Pad short rays with zero-length intervals at their far end.
    last_end = ends.gather(1, (mask.sum(1, keepdim=True) - 1).clamp_min(0))
    ends = torch.where(mask, ends, last_end)
    starts = torch.where(mask, starts, last_end)
    t_edges = torch.cat([starts, ends[:, -1:]], dim=1)
    bg = torch.ones(256, 3)
    ref = render_from_samples(blob_field, rays, t_edges, bg)

    out = render_rays_occupancy(blob_field, rays, grid, near, far, background="white")
    torch.testing.assert_close(out.rgb, ref.rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.opacity, ref.opacity, atol=1e-5, rtol=0)
    assert ref.opacity.max() > 0.9  # some rays hit the blobs

    # The sample count drops by the fraction of dense samples whose midpoint is in empty space.
    in_occupied = grid.is_occupied(dense.positions(rays))
    assert len(out.samples) == int(in_occupied.sum())
    assert len(out.samples) < 0.3 * len(dense)

    # Early termination drops more and changes colours by less than its epsilon.
    grid.options.early_stop_eps = 1e-3
    early = render_rays_occupancy(
        blob_field, rays, grid, near, far, density_fn=blob_density, background="white"
    )
    assert len(early.samples) < len(out.samples)
    assert (early.rgb - ref.rgb).abs().max() < 1e-3 * 3


def test_step_size_and_threshold():
    grid = OccupancyGrid(AABB, OccupancyOptions(n_steps=100, alpha_threshold=0.01))
    assert grid.step_size == pytest.approx(2 * math.sqrt(3) / 100, rel=1e-6)
    sigma = grid.density_threshold
    assert 1 - math.exp(-sigma * grid.step_size) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="aabb"):
        OccupancyGrid([0, 0, 0, 1, 1])


def test_first_update_delays_the_schedule():
    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=8, first_update=5, update_every=3))
    assert [s for s in range(15) if grid.should_update(s)] == [5, 8, 11, 14]
    with pytest.raises(ValueError):
        OccupancyOptions(first_update=-1)
