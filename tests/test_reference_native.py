"""The fast paths of the volume walks against the PyTorch code they replace and against
independent references: the native DDA (``nerf/reference/csrc/volume_kernels.c``) finds the same
cells, hits and optical depths as :meth:`MajorantGrid.march`; the primary pass's alpha and depth
are exact through a trilinear grid (native) and through homogeneous media (closed form)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from scipy import stats

import nerf.reference as ref
from nerf.cameras import Rays
from nerf.reference import native
from nerf.reference.integrators import exact_primary, media_interval

F64 = torch.float64

needs_native = pytest.mark.skipif(not native.available(), reason="no C compiler for the kernels")


def _rays(n: int, seed: int, spread: float = 3.0, degenerate: bool = True):
    """Rays from around the unit box towards random points inside it; with ``degenerate``, the
    first 40 are parallel to a coordinate plane and 10 to an axis (the DDA's special cases)."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=F64) * spread
    target = torch.rand(n, 3, generator=g, dtype=F64) * 2 - 1
    d = target - o
    if degenerate:
        d[:40, 0] = 0.0
        d[:10, 1] = 0.0
    return o, d / d.norm(dim=-1, keepdim=True)


def _grid(shape, chromatic: bool, seed: int = 0, bbox=((-1, -1.2, -0.8), (1, 0.9, 1.1))):
    g = torch.Generator().manual_seed(seed)
    density = 4.0 * torch.rand(*shape, *((3,) if chromatic else ()), generator=g, dtype=F64) ** 2
    density[: shape[0] // 3] = 0.0  # empty cells (the kernel's shortcut) beside full ones
    return ref.GridMedium(density, bbox, albedo=(0.8, 0.8, 0.8), majorant_resolution=7)


@needs_native
@pytest.mark.parametrize("which", ["majorant", "minorant", "residual"])
def test_march_matches_the_pytorch_dda(which):
    grid = _grid((12, 10, 14), chromatic=False)
    scene = ref.Scene(media=[grid])
    n = 4000
    o, d = _rays(n, 1)
    g = torch.Generator().manual_seed(2)
    grid_rates = scene.majorant
    scale = float(getattr(grid_rates, which).mean() / grid_rates.majorant.mean())
    tau = -torch.log1p(-torch.rand(n, generator=g, dtype=F64)) * 3.0 * scale
    tau[::7] = math.inf  # the optical depth of the whole interval
    t_start = torch.rand(n, generator=g, dtype=F64) * 2.0
    t_end = torch.full((n,), math.inf, dtype=F64)
    t_end[::3] = t_start[::3] + torch.rand(n, generator=g, dtype=F64)[::3] * 2.0
    fast = scene.majorant.march(o, d, t_start, t_end, tau, which)
    with native.disabled():
        slow = scene.majorant.march(o, d, t_start, t_end, tau, which)
    assert 0.2 * n < int(slow.hit.sum()) < 0.8 * n
    assert torch.equal(fast.hit, slow.hit)
    assert torch.equal(fast.cell[fast.hit], slow.cell[slow.hit])
    assert torch.isinf(fast.t[~fast.hit]).all()
    torch.testing.assert_close(fast.t[fast.hit], slow.t[slow.hit], rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.optical_depth, slow.optical_depth, rtol=1e-13, atol=1e-13)


def _reference_depth(scene, o, d, t0, t1, per_piece: int = 24):
    """``int t T sigma_t dt`` (channel mean) by composite Gauss-Legendre between the grid's node
    planes, ``T`` from the grid's own exact optical depth at every node: independent of the
    kernel's polynomial pieces and closed-form transmittance."""
    x, w = (torch.as_tensor(a, dtype=F64) for a in np.polynomial.legendre.leggauss(per_piece))
    out = torch.zeros(o.shape[0], dtype=F64)
    for i in torch.nonzero(t1 > t0).squeeze(1).tolist():
        cuts = torch.cat([m.breakpoints(o[i : i + 1], d[i : i + 1])[0] for m in scene.media])
        cuts = torch.cat([t0[i : i + 1], cuts[(cuts > t0[i]) & (cuts < t1[i])], t1[i : i + 1]])
        cuts = torch.sort(cuts)[0]
        lo, hi = cuts[:-1, None], cuts[1:, None]
        t = (0.5 * (lo + hi) + 0.5 * (hi - lo) * x).reshape(1, -1)
        weights = (0.5 * (hi - lo) * w).reshape(-1)
        tau = scene.optical_depth(o[i : i + 1], d[i : i + 1], t0[i : i + 1], t)[0]
        sigma = scene.extinction(o[i] + t[0, :, None] * d[i])
        out[i] = (weights[:, None] * t[0, :, None] * torch.exp(-tau) * sigma).sum(0).mean()
    return out


def _clumps(shape=(30, 33, 27), bbox=((-1, -1.2, -0.8), (1, 0.9, 1.1))):
    """Two dense balls in an otherwise empty grid: most of its 4^3-cell blocks are empty, so
    the walk crosses them in one step each."""
    g = torch.Generator().manual_seed(7)
    lo, hi = torch.tensor(bbox[0], dtype=F64), torch.tensor(bbox[1], dtype=F64)
    axes = [torch.linspace(float(lo[k]), float(hi[k]), shape[k], dtype=F64) for k in range(3)]
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    inside = (x - torch.tensor([0.3, 0.2, 0.1], dtype=F64)).norm(dim=-1) < 0.25
    inside |= (x - torch.tensor([-0.6, -0.7, 0.6], dtype=F64)).norm(dim=-1) < 0.2
    density = 30.0 * torch.rand(*shape, generator=g, dtype=F64) ** 2 * inside
    return ref.GridMedium(density, bbox, majorant_resolution=7)


@needs_native
@pytest.mark.parametrize(
    "chromatic,layout", [(False, "dense"), (True, "dense"), (False, "sparse"), (False, "clumps")]
)
def test_grid_primary_is_exact(chromatic, layout):
    grid = _grid((9, 11, 8), chromatic)
    if layout == "sparse":  # 8 % of the nodes: cells whose cubic and quartic terms cancel in tau
        g = torch.Generator().manual_seed(5)
        density = 12.0 * torch.rand(9, 11, 8, generator=g, dtype=F64) ** 2
        density = density * (torch.rand(9, 11, 8, generator=g, dtype=F64) < 0.08)
        grid = ref.GridMedium(density, ((-1, -1.2, -0.8), (1, 0.9, 1.1)), majorant_resolution=7)
    if layout == "clumps":
        grid = _clumps()
        _, blocks = native._occupancy(grid, grid.extinction_nodes())
        empty = 1.0 - float(np.unpackbits(blocks.numpy(), bitorder="little")[: 8 * 9 * 7].mean())
        assert empty > 0.7  # of the 8 x 9 x 7 blocks
    scene = ref.Scene(media=[grid])
    n = 600
    o, d = _rays(n, 3)
    t0, t1 = media_interval(scene, o, d, 0.0, torch.full((n,), math.inf, dtype=F64))
    t1 = torch.where(torch.arange(n) % 4 == 0, 0.5 * (t0 + t1), t1)  # a surface inside the box
    trans, depth = exact_primary(scene, o, d, t0, t1)
    exact = torch.exp(-scene.optical_depth(o, d, t0, t1[:, None])[:, 0])
    assert float((1 - exact).max()) > 0.9 and float((exact == 1).float().mean()) > 0.1
    torch.testing.assert_close(trans, exact, rtol=0, atol=1e-13)
    rows = torch.arange(0, n, 13)
    reference = _reference_depth(scene, o[rows], d[rows], t0[rows], t1[rows])
    assert float(reference.max()) > 1.0
    # 1e-8: below the float32 resolution (6e-8) of the depth EXRs the datasets store.
    torch.testing.assert_close(depth[rows], reference, rtol=1e-8, atol=1e-12)
    # The PyTorch pieces it replaces agree to their own stated accuracy.
    with native.disabled():
        trans_torch, depth_torch = exact_primary(scene, o, d, t0, t1)
    torch.testing.assert_close(trans_torch, trans, rtol=0, atol=1e-12)
    torch.testing.assert_close(depth_torch, depth, rtol=1e-3, atol=1e-10)
    # The transmittance alone (rays whose depth is not wanted): the same closed form, and the
    # wanted rays' depths bit for bit those of the full walk.
    wanted = torch.arange(n) % 3 == 1
    trans_some, depth_some = exact_primary(scene, o, d, t0, t1, depth=wanted)
    torch.testing.assert_close(trans_some, exact, rtol=0, atol=1e-13)
    torch.testing.assert_close(trans_some, trans, rtol=1e-14, atol=1e-15)
    assert torch.equal(depth_some[wanted], depth[wanted])
    assert depth_some[~wanted].isnan().all()
    # Crossing empty blocks in one step changes nothing but rounding.
    cell_by_cell = native.grid_primary(grid, o, d, t0, t1, skip_blocks=False)
    torch.testing.assert_close(cell_by_cell[0], trans, rtol=0, atol=1e-14)
    torch.testing.assert_close(cell_by_cell[1], depth, rtol=1e-13, atol=1e-13)


@needs_native
@pytest.mark.parametrize("chromatic", [False, True])
def test_shadow_rays_through_one_grid_carry_its_exact_transmittance(chromatic):
    """Shadow rays through a scene's one density grid are weighted by its exact transmittance:
    the PyTorch exact primary pass's (an independent quadrature) to 1e-12, the same on every
    call (no noise); without the kernels, ratio tracking's estimate, unbiased around it."""
    from types import SimpleNamespace

    from nerf.reference.vertices import shadow_rays

    grid = _grid((12, 10, 14), chromatic, seed=3)
    scene = ref.Scene(media=[grid])
    n = 2000
    o, d = _rays(n, 5)
    dist = 6.0 * torch.rand(n, generator=torch.Generator().manual_seed(6), dtype=F64)
    dist[::5] = math.inf  # a light at infinity
    contribution = 0.5 + torch.rand(n, 3, generator=torch.Generator().manual_seed(7), dtype=F64)

    def settings(seed: int) -> SimpleNamespace:
        return SimpleNamespace(
            eps=1e-6, tracking="delta", generator=torch.Generator().manual_seed(seed)
        )

    exact = shadow_rays(scene, o, d, dist, contribution, settings(1))
    assert torch.equal(exact, shadow_rays(scene, o, d, dist, contribution, settings(2)))
    with native.disabled():
        t0, t1 = media_interval(scene, o, d, 0.0, dist)
        trans, _ = exact_primary(scene, o, d, t0, t1)
        expected = contribution * trans
        crossing = (trans < 0.999).any(-1)
        assert int(crossing.sum()) > n // 3 and float(trans.min()) < 0.05
        torch.testing.assert_close(exact, expected, rtol=1e-12, atol=1e-14)
        tracked = torch.stack(
            [shadow_rays(scene, o, d, dist, contribution, settings(10 + k)) for k in range(8)]
        )
    assert not torch.equal(tracked[0], tracked[1])  # ratio tracking: an estimate per call
    error = tracked.std(0) / math.sqrt(8)
    z = float((tracked.mean(0) - expected).sum() / error.square().sum().sqrt())
    assert abs(z) < 4.0


@needs_native
def test_path_trace_skips_only_the_depths_it_is_told_to():
    """``path_trace(depth=mask)``: the radiance (same seed, same paths) and alpha of every ray
    are those of the full render; the depth of the wanted rays too, NaN for the others that
    cross the medium, inf where nothing is in the way."""
    scene = ref.Scene(media=[_grid((9, 11, 8), chromatic=False)])
    o, d = _rays(300, 6)
    rays = Rays(o, d)
    wanted = torch.arange(300) % 2 == 0
    full = ref.path_trace(scene, rays, spp=2, max_depth=2, seed=3, progress=False)
    some = ref.path_trace(scene, rays, spp=2, max_depth=2, seed=3, progress=False, depth=wanted)
    assert torch.equal(some.rgb, full.rgb)
    torch.testing.assert_close(some.alpha, full.alpha, rtol=0, atol=1e-14)
    assert torch.equal(some.depth_distance[wanted], full.depth_distance[wanted])
    crossing = full.alpha > 1e-12
    assert int((crossing & ~wanted).sum()) > 50 and int((~crossing & ~wanted).sum()) > 5
    assert some.depth_distance[crossing & ~wanted].isnan().all()
    assert torch.isinf(some.depth_distance[~crossing & ~wanted]).all()


@pytest.mark.parametrize("which", ["both", "box", "ball"])
def test_homogeneous_primary_is_exact(which):
    """Two overlapping homogeneous media (a chromatic box, a gray ellipsoid; the pieces between
    all chord ends) and each alone (its chord): the closed form."""
    box = ref.HomogeneousMedium((0.3, 0.6, 0.9), 0.8, bbox=((-1, -1, -0.5), (0.6, 0.9, 1.0)))
    ball = ref.HomogeneousMedium(
        0.5, 2.0, bbox=((-0.3, -0.6, -0.9), (0.9, 0.6, 0.5)), shape="ellipsoid"
    )
    scene = ref.Scene(media={"both": [box, ball], "box": [box], "ball": [ball]}[which])
    n = 500
    o, d = _rays(n, 4)
    t0, t1 = media_interval(scene, o, d, 0.0, torch.full((n,), math.inf, dtype=F64))
    t1 = torch.where(torch.arange(n) % 3 == 0, 0.5 * (t0 + t1), t1)
    trans, depth = exact_primary(scene, o, d, t0, t1)
    exact = torch.exp(-scene.optical_depth(o, d, t0, t1[:, None])[:, 0])
    assert float((1 - exact).max()) > 0.9
    torch.testing.assert_close(trans, exact, rtol=0, atol=1e-13)
    rows = torch.arange(0, n, 11)
    reference = _reference_depth(scene, o[rows], d[rows], t0[rows], t1[rows])
    assert float(reference.max()) > 1.0
    torch.testing.assert_close(depth[rows], reference, rtol=1e-12, atol=1e-12)
    # Without a cheaper form of the transmittance, unwanted depths are only left out (NaN).
    wanted = torch.arange(n) % 2 == 0
    trans_some, depth_some = exact_primary(scene, o, d, t0, t1, depth=wanted)
    assert torch.equal(trans_some, trans) and torch.equal(depth_some[wanted], depth[wanted])
    assert depth_some[~wanted].isnan().all()


def test_without_a_compiler_the_renderer_warns_once_and_uses_pytorch(tmp_path):
    code = textwrap.dedent(
        """
        import warnings, torch
        import nerf.reference as ref
        from nerf.reference import native
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ok = native.available()
            native.available()
        grid = ref.GridMedium(torch.ones(3, 3, 3, dtype=torch.float64), ((0, 0, 0), (1, 1, 1)))
        o = torch.tensor([[0.5, 0.5, -1.0]], dtype=torch.float64)
        d = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        tau = ref.Scene(media=[grid]).majorant.optical_depth(
            o, d, torch.zeros(1, dtype=torch.float64), torch.full((1,), 9.0, dtype=torch.float64)
        )
        print(ok, len(caught), float(tau[0]))
        print(caught[0].message)
        """
    )
    env = {**os.environ, "CC": str(tmp_path / "no-such-cc"), "NERF_CACHE_DIR": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    first, message = done.stdout.strip().splitlines()
    assert first == "False 1 1.0"
    assert message.startswith("native volume kernels unavailable") and "CC" in message


def _media_scene():
    """A chromatic grid with albedo and emission grids, an emitting homogeneous ellipsoid and a
    homogeneous box: every kind and channel layout the native flights read."""

    def field(x):
        r = x.norm(dim=-1, keepdim=True)
        sigma_t = torch.cat([2.5 * torch.exp(-2 * r**2), 1.5 + x[:, :1], 3.0 - r], -1)
        albedo = torch.cat([0.9 - 0.2 * r, 0.5 + 0.3 * x[:, 1:2], 0.7 * torch.ones_like(r)], -1)
        return {
            "sigma_t": sigma_t.clamp_min(0.0),
            "albedo": albedo.clamp(0.0, 1.0),
            "emission": torch.cat([r, 0.5 * r, 0.2 * torch.ones_like(r)], -1),
        }

    grid = ref.bake_medium(field, ((-1, -1, -1), (1, 1, 1)), 9, g=0.3, majorant_resolution=4)
    ball = ref.HomogeneousMedium(
        0.4, (1.0, 0.6, 0.3), emission=(1.0, 2.0, 0.5), g=-0.2,
        bbox=((-0.2, -0.5, -0.4), (0.8, 0.5, 0.6)), shape="ellipsoid",
    )  # fmt: skip
    box = ref.HomogeneousMedium(0.2, 0.5, bbox=((-1.2, -0.3, 0.2), (0.2, 0.4, 1.3)))
    return ref.Scene(media=[grid, ball, box])


def _flight_samples(scene, absorption, seed, n, mode="delta"):
    o, d = _rays(8, 5, spread=2.5, degenerate=False)
    o, d = o.repeat(n // 8, 1), d.repeat(n // 8, 1)
    hero = torch.randint(3, (o.shape[0],), generator=torch.Generator().manual_seed(seed))
    t_max = torch.full((o.shape[0],), math.inf, dtype=F64)
    t_max[1::8] = 2.0  # a surface part-way
    generator = torch.Generator().manual_seed(seed + 1)
    hero = None if mode == "spectral" else hero
    throughput = None
    if mode == "spectral":  # a path's history: uneven channels
        throughput = 0.5 + torch.rand(o.shape[0], 3, generator=generator, dtype=F64)
    flight = ref.sample_flight(
        scene, o, d, t_max, hero=hero, generator=generator, absorption=absorption, mode=mode,
        throughput=throughput,
    )  # fmt: skip
    scattered = (flight.event == 1).to(F64)
    columns = [
        scattered, (flight.event == 2).to(F64), torch.where(flight.event == 1, flight.t, 0.0),
        flight.emitted, flight.weight, flight.phase_weights,
    ]  # fmt: skip
    per_ray = torch.cat([c.reshape(c.shape[0], -1) for c in columns], 1)
    return per_ray.reshape(n // 8, 8, -1)  # (repeats, ray, quantity)


@needs_native
@pytest.mark.parametrize("mode", ["delta", "spectral", "decomposition"])
@pytest.mark.parametrize("absorption", ["weight", "event"])
def test_native_flights_agree_with_pytorch_in_distribution(mode, absorption):
    """Per ray and quantity (scatter and absorb frequencies, distance, emission, weights, phase
    mixture weights), the two-sample z of native against PyTorch flights: independent streams
    of one estimator; the Sidak-corrected bound over all the comparisons (p = 1e-3)."""
    scene = _media_scene()
    n = 160_000
    fast = _flight_samples(scene, absorption, 3, n, mode)
    with native.disabled():
        slow = _flight_samples(scene, absorption, 4, n, mode)
    difference = fast.mean(0) - slow.mean(0)
    error = torch.sqrt((fast.var(0) + slow.var(0)) / fast.shape[0])
    varied = error > 1e-12
    z = difference[varied] / error[varied]
    # Constant quantities (a ray that misses everything) must agree exactly.
    assert torch.equal(difference[~varied], torch.zeros_like(difference[~varied]))
    bound = float(stats.norm.isf(0.5 * (1 - (1 - 1e-3) ** (1 / z.numel()))))
    assert z.numel() > 60 and float(z.abs().max()) < bound, (float(z.abs().max()), bound)
    assert float(fast[..., 0].mean()) > 0.2  # the rays do scatter


@needs_native
def test_native_flights_are_reproducible_and_independent_of_threads():
    scene = _media_scene()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _flight_samples(scene, "weight", 7, 4000)
        torch.set_num_threads(2)
        two = _flight_samples(scene, "weight", 7, 4000)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)
    assert not torch.equal(one, _flight_samples(scene, "weight", 8, 4000))


@needs_native
@pytest.mark.parametrize("mode", ["delta", "decomposition"])
def test_native_ratio_tracking_is_unbiased_per_channel(mode):
    scene = _media_scene()
    o, d = _rays(6, 6, spread=2.5, degenerate=False)
    n = 20_000
    o, d = o.repeat(n, 1), d.repeat(n, 1)
    t_max = torch.full((o.shape[0],), math.inf, dtype=F64)
    t0, t1 = media_interval(scene, o[:6], d[:6], 0.0, t_max[:6])
    t_max[:] = t1.clamp_min(0.0).repeat(n)
    generator = torch.Generator().manual_seed(9)
    estimate = ref.transmittance(scene, o, d, t_max, mode=mode, generator=generator)
    estimate = estimate.reshape(n, 6, 3)
    s = torch.linspace(0.0, 1.0, 200_001, dtype=F64)
    for ray in range(6):
        if not t1[ray] > t0[ray]:
            continue
        t = t0[ray] + (t1[ray] - t0[ray]) * s
        sigma = scene.extinction(o[ray] + t[:, None] * d[ray])
        exact = torch.exp(-torch.trapezoid(sigma, t, dim=0))
        z = (estimate[:, ray].mean(0) - exact) / (estimate[:, ray].std(0) / math.sqrt(n) + 1e-12)
        assert float(z.abs().max()) < 4.5, (ray, z.tolist(), exact.tolist())


@needs_native
@pytest.mark.parametrize("seed", [0, 7, 2**40 + 3])
def test_native_gradient_noise_is_bit_identical(seed):
    """The textures' Perlin noise in C against its PyTorch code: the same float64 operations in
    the same order (no fused multiply-adds), so every value is equal, not merely close."""
    from nerf.scene.procedural import fbm, gradient_noise

    g = torch.Generator().manual_seed(1)
    points = (torch.rand(100_000, 3, generator=g, dtype=F64) - 0.5) * 600.0
    points[:64] = torch.randint(-300, 300, (64, 3), generator=g).to(F64)  # lattice points
    points[64:128] = points[64:128] * 1e-6  # near the origin, either sign
    fast = gradient_noise(points, seed)
    with native.disabled():
        slow = gradient_noise(points, seed)
    assert torch.equal(fast, slow)
    assert float(fast.abs().max()) > 0.5  # the test is not on zeros
    fast = fbm(points[:2000].reshape(20, 100, 3), seed, octaves=4, frequency=3.0)
    with native.disabled():
        slow = fbm(points[:2000].reshape(20, 100, 3), seed, octaves=4, frequency=3.0)
    assert fast.shape == (20, 100) and torch.equal(fast, slow)
