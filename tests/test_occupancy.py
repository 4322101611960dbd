"""The occupancy grid never culls density above its threshold; marching through it loses nothing."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import unpack

from nerf.cameras import Rays
from nerf.render.dense import render_from_samples
from nerf.render.marching import render_rays_occupancy
from nerf.render.occupancy import OccupancyGrid, OccupancyOptions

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


# -------------------------------------------------------------------------- carving from masks
SPHERE_CENTER = torch.tensor([0.15, -0.1, 0.05])
SPHERE_RADIUS = 0.4


def _sphere_views(n_views: int, size: int, supersample: int = 4):
    """Cameras on a Fibonacci sphere of radius 3 looking at the origin, and the exact coverage
    alpha of an opaque sphere (``supersample^2`` rays per pixel, box filter)."""
    from nerf.cameras import Intrinsics, look_at

    intrinsics = Intrinsics(
        fx=1.2 * size, fy=1.2 * size, cx=size / 2, cy=size / 2, width=size, height=size
    )
    k = torch.arange(n_views, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * k / n_views
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    eyes = 3.0 * torch.stack([(1 - z**2).sqrt() * phi.cos(), (1 - z**2).sqrt() * phi.sin(), z], -1)
    up = [(0.0, 0.0, 1.0) if abs(float(e[2])) < 2.9 else (0.0, 1.0, 0.0) for e in eyes]
    c2w = torch.stack([look_at(e, (0.0, 0.0, 0.0), u) for e, u in zip(eyes, up, strict=True)])
    c2w = c2w.float()
    offsets = (torch.arange(supersample) + 0.5) / supersample
    alpha = torch.zeros(n_views, size, size)
    for view in range(n_views):
        rows, cols = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        hits = torch.zeros(size, size)
        for dv in offsets:
            for du in offsets:
                u, v = cols + du, rows + dv
                d_cam = torch.stack(
                    [
                        (u - intrinsics.cx) / intrinsics.fx,
                        -(v - intrinsics.cy) / intrinsics.fy,
                        -torch.ones_like(u),
                    ],
                    -1,
                )
                d = torch.nn.functional.normalize(d_cam @ c2w[view, :3, :3].T, dim=-1)
                oc = c2w[view, :3, 3] - SPHERE_CENTER
                b = (d * oc).sum(-1)
                disc = b**2 - (oc @ oc - SPHERE_RADIUS**2)
                hits += (disc > 0).float()
        alpha[view] = hits / supersample**2
    return alpha, c2w, [intrinsics] * n_views


def _cell_sphere_distance(grid: OccupancyGrid) -> torch.Tensor:
    """Distance from the sphere's centre to each cell (0 inside the cell), ``(R, R, R)``."""
    res = grid.resolution
    ijk = torch.stack(torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij"), -1).float()
    lo = grid.aabb[:3] + ijk * grid.cell_size
    hi = lo + grid.cell_size
    nearest = torch.minimum(torch.maximum(SPHERE_CENTER, lo), hi)
    return (nearest - SPHERE_CENTER).norm(dim=-1)


def test_carving_keeps_every_cell_of_the_object_and_removes_the_empty_space():
    alpha, c2w, intrinsics = _sphere_views(24, 32)
    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=32, n_steps=256))
    fraction = grid.carve(alpha, c2w, intrinsics)
    distance = _cell_sphere_distance(grid)
    # Exact property: a cell that meets the sphere is seen as opaque by every view.
    touching = distance <= SPHERE_RADIUS
    assert touching.any() and not grid.carved[touching].any()
    assert grid.occupied[touching].all()
    # Power: nearly all of the empty space away from the sphere is carved (24 views).
    far_away = distance > SPHERE_RADIUS + 3 * float(grid.cell_size.norm())
    assert grid.carved[far_away].float().mean() > 0.95
    assert fraction == pytest.approx(float(grid.carved.float().mean()))
    # Density updates never re-occupy a carved cell.
    grid.update(lambda p: torch.full(p.shape[:1], 1e3), step=0)
    assert not (grid.occupied & grid.carved).any()


def test_carving_is_a_no_op_without_transparent_pixels_and_coarse_to_fine_is_exact():
    alpha, c2w, intrinsics = _sphere_views(8, 24)
    opaque = OccupancyGrid(AABB, OccupancyOptions(resolution=32))
    assert opaque.carve(torch.ones_like(alpha), c2w, intrinsics) == 0.0
    assert opaque.occupied.all()
    # The coarse-to-fine carving (32 -> 16 -> 8 ...) equals carving every cell directly.
    from nerf.render.carving import visual_hull

    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=32))
    grid.carve(alpha, c2w, intrinsics)
    coarse_to_fine = visual_hull(grid.aabb, 32, alpha, c2w, intrinsics, 0.5 / 255, 1)
    carved = torch.ones(32**3, dtype=torch.bool)
    carved[coarse_to_fine] = False
    assert torch.equal(carved.reshape(32, 32, 32), grid.carved)
    flat = _visual_hull_flat(grid.aabb, 32, alpha, c2w, intrinsics)
    assert 0 < flat.numel() < 32**3 // 2
    assert torch.equal(torch.sort(coarse_to_fine).values, flat)


def _visual_hull_flat(aabb, res, alpha, c2w, intrinsics):
    """Reference: every cell against every view, one cell at a time through its corners."""
    from nerf.cameras import project_points

    cell = (aabb[3:] - aabb[:3]) / res
    ijk = torch.stack(torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij"), -1).reshape(-1, 3)
    corners = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    points = aabb[:3] + (ijk[:, None, :] + corners).float() * cell
    keep = torch.ones(res**3, dtype=torch.bool)
    size = alpha.shape[1]
    for view in range(alpha.shape[0]):
        uv, z = project_points(points, intrinsics[view], c2w[view])
        lo = torch.floor(uv.amin(dim=1)) - 1
        hi = torch.floor(uv.amax(dim=1)) + 1
        inside = (z.amin(1) > 1e-6) & (lo >= 0).all(-1) & (hi <= size - 1).all(-1)
        for cell_index in inside.nonzero()[:, 0].tolist():
            (c0, r0), (c1, r1) = lo[cell_index].long().tolist(), hi[cell_index].long().tolist()
            if not (alpha[view, r0 : r1 + 1, c0 : c1 + 1] > 0.5 / 255).any():
                keep[cell_index] = False
    return keep.nonzero()[:, 0]


def test_informative_pixels_cover_every_ray_that_can_get_a_sample():
    alpha, c2w, intrinsics = _sphere_views(6, 24)
    grid = OccupancyGrid(AABB, OccupancyOptions(resolution=24, n_steps=256))
    grid.carve(alpha, c2w, intrinsics)
    marked = grid.informative_pixels(24, 24, c2w, intrinsics)
    assert (marked | (alpha == 0)).all()  # every (partly) opaque pixel is informative
    assert marked.float().mean() < 0.8  # and the background mostly is not
    from nerf.cameras import pixel_rays

    for view in range(len(intrinsics)):
        rays = pixel_rays(intrinsics[view], c2w[view])
        flat = Rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3))
        samples = grid.march(flat, 0.0, 10.0)
        sampled = torch.bincount(samples.ray_indices, minlength=len(flat)) > 0
        assert not (sampled & ~marked[view].reshape(-1)).any()
