"""Volume path guiding: numerical contracts of the cache, the guided sampler and the walk.

Unbiasedness against the unguided renderer (per pixel, Šidák-corrected), the volumetric white
furnace with guiding on, the guided pdf (integral and chi-square), the weight window's expected
weight, and what a trained cache learns from a single directional light.
"""

from __future__ import annotations

import functools
import itertools
import math

import pytest
import torch
import trimesh
from scipy import stats

from nerf.cameras import Intrinsics, look_at, pixel_rays
from nerf.reference import (
    DirectionalLight,
    EnvironmentLight,
    GridMedium,
    HomogeneousMedium,
    Material,
    Scene,
    Surface,
    path_trace,
)
from nerf.reference.guided import GuidedWalk
from nerf.reference.guiding import Guiding, RadianceCache, round_ranges

F64 = torch.float64


def _rays(size, eye=(0.0, -4.0, 0.5), fov=0.6):
    intr = Intrinsics.from_camera_angle_x(fov, size, size)
    return pixel_rays(intr, look_at(eye, (0, 0, 0)), dtype=F64).reshape(-1)


def _sidak_z(n_tests: int, alpha: float = 1e-3) -> float:
    """|z| bound that ``n_tests`` independent standard normals all stay under with prob 1-alpha."""
    per_test = 1.0 - (1.0 - alpha) ** (1.0 / n_tests)
    return float(stats.norm.isf(per_test / 2.0))


def _hetero_scene(g=0.5):
    density = torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(3), dtype=F64)
    medium = GridMedium(
        3.0 * density**2, ((-1, -1, -1), (1, 1, 1)), albedo=0.95, g=g, majorant_resolution=4
    )
    return Scene(
        media=[medium],
        lights=[DirectionalLight((0.3, 0.8, -0.4), (4.0, 4.0, 4.0))],
        environment=EnvironmentLight("gradient", top=(0.5, 0.6, 0.8), bottom=(0.1, 0.1, 0.1)),
    )


@functools.cache
def _unguided_hetero_render():
    scene, rays = _hetero_scene(), _rays(5, fov=0.7)
    return path_trace(scene, rays, spp=512, max_depth=10, seed=1, progress=False)


@pytest.mark.parametrize(
    "options",
    [
        Guiding(roulette=False),
        Guiding(directional=False),
        Guiding(),
        Guiding(combine="discard", training_fraction=0.5),
        Guiding(directional=False, roulette=False, distance=True),
        Guiding(distance=True, distance_mix=0.1),
    ],
    ids=["directional", "roulette", "both", "discard", "distance", "all three"],
)
def test_guided_render_agrees_with_unguided_per_pixel(options):
    scene, rays = _hetero_scene(), _rays(5, fov=0.7)
    plain = path_trace(scene, rays, spp=768, max_depth=10, seed=1, progress=False)
    guided = path_trace(scene, rays, spp=768, max_depth=10, seed=2, progress=False, guiding=options)
    assert guided.stats["guiding"]["learned_cells"] > 0  # the cache did guide
    assert (guided.stats["guiding"]["distance_flights"] > 0) == options.distance
    err = (plain.rgb_error**2 + guided.rgb_error**2).sqrt().clamp_min(1e-12)
    z = (plain.rgb - guided.rgb) / err
    assert float(z.abs().max()) < _sidak_z(z.numel())  # the channels are correlated: conservative
    whole = (plain.rgb - guided.rgb).mean() / (err.square().sum().sqrt() / err.numel())
    assert abs(float(whole)) < 4.0


def test_guided_render_of_media_and_surfaces_agrees_with_unguided_per_pixel():
    # Haze over a sunlit diffuse floor under a sky: the weight window also acts on the paths
    # that continue from the floor, and the cache learns the floor's light.
    medium = HomogeneousMedium(0.0, 0.6, bbox=((-1, -1, -1), (1, 1, 1)), g=0.5)
    floor = trimesh.creation.box(extents=(8.0, 8.0, 0.1))
    floor.apply_translation((0.0, 0.0, -1.05))
    scene = Scene(
        media=[medium],
        surfaces=[Surface(floor, Material("diffuse", albedo=(0.8, 0.8, 0.8)))],
        lights=[DirectionalLight((0.3, 0.2, -1.0), (3.0, 3.0, 3.0))],
        environment=EnvironmentLight(color=(0.2, 0.25, 0.3)),
    )
    intrinsics = Intrinsics.from_camera_angle_x(0.6, 5, 5)
    rays = pixel_rays(intrinsics, look_at((0.0, -4.0, 0.0), (0, 0, -0.3)), dtype=F64).reshape(-1)
    plain = path_trace(scene, rays, spp=512, max_depth=6, seed=1, progress=False)
    for options in (Guiding(), Guiding(distance=True)):
        guided = path_trace(
            scene, rays, spp=512, max_depth=6, seed=2, progress=False, guiding=options
        )
        assert guided.stats["guiding"]["learned_cells"] > 0
        assert guided.stats["guiding"]["splits"] > 0
        assert (guided.stats["guiding"]["distance_flights"] > 0) == options.distance
        z = (plain.rgb - guided.rgb) / (plain.rgb_error**2 + guided.rgb_error**2).sqrt()
        assert float(z.abs().max()) < _sidak_z(z.numel())
    z = (plain.rgb - guided.rgb) / (plain.rgb_error**2 + guided.rgb_error**2).sqrt()
    assert float(z.abs().max()) < _sidak_z(z.numel())


@pytest.mark.parametrize("distance", [False, True], ids=["", "distance"])
@pytest.mark.parametrize("g", [-0.5, 0.0, 0.8])
def test_white_furnace_holds_with_guiding(g, distance):
    medium = HomogeneousMedium(0.0, 2.0, bbox=((-1, -1, -1), (1, 1, 1)), shape="ellipsoid", g=g)
    scene = Scene(media=[medium], environment=EnvironmentLight(color=(1.0, 1.0, 1.0)))
    rays = _rays(4, fov=0.4)
    result = path_trace(
        scene, rays, spp=512, max_depth=1000, seed=5, progress=False,
        guiding=Guiding(distance=distance),
    )  # fmt: skip
    rgb, rgb_error = result.rgb[:, 0], result.rgb_error[:, 0]  # gray: the channels are one
    mean, err = rgb.mean(), rgb_error.square().sum().sqrt() / rgb.numel()
    assert abs(float(mean) - 1.0) < 4.0 * float(err)
    assert result.stats["guiding"]["learned_cells"] > 0
    assert (result.stats["guiding"]["distance_flights"] > 0) == distance


def _trained_walk(g=0.6):
    """A walk whose cache has learned one peaked histogram near the corner (-1, -1, -1): the
    root cell (0) and the level-1 cell there (1) learned it; the other cells did not."""
    medium = HomogeneousMedium(0.0, 1.0, bbox=((-1, -1, -1), (1, 1, 1)), g=g)
    scene = Scene(media=[medium])
    walk = GuidedWalk(scene, Guiding(cells=2, min_vertices=1, prior_vertices=4.0))
    cache = walk.cache
    peaked = torch.zeros(cache.n_bins, dtype=F64)
    peaked[torch.arange(0, cache.n_bins, 3)] = torch.linspace(
        1.0, 5.0, len(range(0, cache.n_bins, 3)), dtype=F64
    )
    repeats = 20
    points = torch.full((repeats * cache.n_bins, 3), -0.9, dtype=F64)
    cache.record(points, torch.arange(cache.n_bins).repeat(repeats), peaked.repeat(repeats))
    cache.refit()
    assert cache.learned.nonzero().squeeze(1).tolist() == [0, 1]
    return walk


def _sphere_grid(n_cos=400, n_phi=800):
    """Equal-area midpoint directions (a refinement of every cache bin) and their solid angle."""
    z = -1.0 + 2.0 * (torch.arange(n_cos, dtype=F64) + 0.5) / n_cos
    phi = 2.0 * math.pi * (torch.arange(n_phi, dtype=F64) + 0.5) / n_phi
    zz, pp = torch.meshgrid(z, phi, indexing="ij")
    r = (1 - zz**2).sqrt()
    d = torch.stack([r * pp.cos(), r * pp.sin(), zz], -1).reshape(-1, 3)
    return d, 4.0 * math.pi / d.shape[0]


@pytest.mark.parametrize("cell", [0, 5], ids=["learned cell", "unlearned cell"])
def test_guided_directions_are_unbiased_and_fall_back_to_the_phase_function(cell):
    walk = _trained_walk()
    m = 200_000
    wo = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8]], dtype=F64), dim=-1)
    wo, weights = wo.expand(m, 3), torch.ones(m, 1, dtype=F64)
    gen = torch.Generator().manual_seed(11)
    wi, pdf, weight = walk.sample_direction(weights, wo, torch.full((m,), cell), gen)
    phase = walk.scene.phase_eval(weights, wo, wi)
    assert torch.allclose(pdf, phase, rtol=1e-12)  # MIS sees the phase pdf at wi
    # The phase function's mass in every cache bin, by a quadrature that refines the bins.
    directions, d_omega = _sphere_grid()
    q = directions.shape[0]
    density = walk.scene.phase_eval(weights[:1].expand(q, 1), wo[:1].expand(q, 3), directions)
    bins = walk.cache.n_bins
    mass = torch.zeros(bins, dtype=F64).index_add_(
        0, walk.cache.bin_of(directions), density * d_omega
    )
    assert abs(float(mass.sum()) - 1.0) < 1e-3
    # Unbiased: E[weight * 1{w in bin}] is the phase mass of the bin, whatever the guide does.
    onehot = torch.nn.functional.one_hot(walk.cache.bin_of(wi), bins).to(F64)
    terms = weight[:, None] * onehot
    z = (terms.mean(0) - mass) / (terms.std(0) / math.sqrt(m)).clamp_min(1e-12)
    assert float(z.abs().max()) < _sidak_z(bins)
    counts = onehot.sum(0)
    keep = mass * m > 5
    p_phase = stats.chisquare(counts[keep], mass[keep] * counts[keep].sum() / mass[keep].sum())
    if cell == 0:  # the learned cell's directions follow the cache, not the phase function
        assert p_phase.pvalue < 1e-6
        assert float(weight.std()) > 0.05
    else:  # an unlearned cell samples the phase function itself, with weight 1
        assert p_phase.pvalue > 1e-3
        assert bool((weight == 1.0).all())


@pytest.mark.parametrize("pixel", [50.0, 0.02], ids=["roulette", "splitting"])
def test_weight_window_keeps_the_expected_weight(pixel):
    walk = _trained_walk()
    walk.cache.radiance[:] = 1.0
    n = 100_000
    walk.begin_batch(n, torch.full((n,), pixel, dtype=F64))
    gen = torch.Generator().manual_seed(2)
    origins = torch.full((n, 3), -0.9, dtype=F64)  # cell 0 (learned)
    directions = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand(n, 3)
    throughput = torch.full((n, 3), 0.7, dtype=F64)
    handled, copies, factor = walk.window(torch.arange(n), origins, directions, throughput, gen)
    assert bool(handled.all())
    if pixel > 1:
        assert 0 < int((copies == 0).sum()) < n  # roulette ended some paths
    else:
        assert int(copies.max()) > 1  # and split others
    weight = copies.to(F64) * factor  # the expected value of this must be 1
    err = weight.std() / math.sqrt(n)
    assert abs(float(weight.mean()) - 1.0) < 4.0 * float(err) + 1e-12


def test_cache_learns_where_the_light_of_a_directional_light_comes_from():
    # A thin haze over a sunlit diffuse floor, a black sky. The cache learns what a continuation
    # can gather (the sun itself is next-event estimation's: a delta light is never hit), so the
    # light arrives from below: the floor's radiance, at least albedo E / pi exp(-2 sigma) =
    # 0.42 through the haze, against the haze's own from above, at most sigma 2 E / (4 pi) =
    # 0.14 singly scattered (plus a little multiple scattering): a ratio of about 3 or more.
    medium = HomogeneousMedium(0.0, 0.3, bbox=((-1, -1, -1), (1, 1, 1)), g=0.0)
    floor = trimesh.creation.box(extents=(8.0, 8.0, 0.1))
    floor.apply_translation((0.0, 0.0, -1.05))
    scene = Scene(
        media=[medium],
        surfaces=[Surface(floor, Material("diffuse", albedo=(0.8, 0.8, 0.8)))],
        lights=[DirectionalLight((0.0, 0.0, -1.0), (3.0, 3.0, 3.0))],
    )
    result = path_trace(
        scene, _rays(16, eye=(0.0, -4.0, 0.0), fov=0.5), spp=96, max_depth=4, seed=0,
        progress=False, guiding=Guiding(cells=4, min_vertices=1024, training_fraction=0.5),
    )  # fmt: skip
    cache: RadianceCache = result.stats["guiding_cache"]
    learned = torch.nonzero(cache.learned).squeeze(1)
    assert learned.numel() >= 3
    below = cache.centres[:, 2] < -0.25  # clear of the horizon
    above = cache.centres[:, 2] > 0.25
    sums = cache.sums.reshape(cache.n_cells, -1)[learned]
    counts = cache.counts.reshape(cache.n_cells, -1)[learned]
    seen_below = sums[:, below].sum(-1) / counts[:, below].sum(-1)  # what the records saw
    seen_above = sums[:, above].sum(-1) / counts[:, above].sum(-1)
    assert float((seen_below / seen_above).min()) > 2.5
    assert float(cache.probability[learned][:, cache.centres[:, 2] < 0].sum(-1).min()) > 0.6


def test_round_ranges_double_and_cover_every_path():
    ranges = round_ranges(10_000, Guiding(training_fraction=0.3, rounds=4))
    sizes = [b - a for a, b in ranges]
    assert ranges[0][0] == 0 and ranges[-1][1] == 10_000
    assert all(a == b for (_, a), (b, _) in itertools.pairwise(ranges))
    assert sizes[1:4] == [2 * sizes[0], 4 * sizes[0], 8 * sizes[0]]
    assert round_ranges(3, Guiding()) == [(0, 3)]


def test_guiding_options_name_the_key():
    with pytest.raises(ValueError, match=r"guiding\.candidates"):
        Guiding(candidates=0)
    with pytest.raises(ValueError, match=r"guiding\.combine"):
        Guiding(combine="average")


def test_guided_render_is_deterministic_for_a_seed():
    scene, rays = _hetero_scene(), _rays(3, fov=0.7)
    runs = [
        path_trace(scene, rays, spp=64, max_depth=6, seed=s, progress=False, guiding=Guiding())
        for s in (4, 4, 5)
    ]
    assert torch.equal(runs[0].rgb, runs[1].rgb)
    assert not torch.equal(runs[0].rgb, runs[2].rgb)


def test_scene_render_guiding_reaches_the_path_tracer(monkeypatch):
    from nerf.scene import build
    from nerf.scene.description import load_scene_description

    seen = {}

    def fake_path_trace(scene, rays, **kwargs):
        seen.update(kwargs)
        raise RuntimeError("stop here")

    monkeypatch.setattr(build.ref, "path_trace", fake_path_trace)
    description = load_scene_description("room", ["render.guiding={roulette: false}"])
    render = build.make_render_fn(build.build_scene(description))
    with pytest.raises(RuntimeError, match="stop here"):
        render(_rays(2), 0)
    assert seen["guiding"] == Guiding(roulette=False)
    assert load_scene_description("room").render.guiding is None  # off by default


def test_guided_distances_are_unbiased_for_any_cache():
    """The one-sample estimator of guided distance sampling on its own, against closed forms:
    through a homogeneous box, with a cache whose in-scattered radiance is arbitrary (random per
    cell), the mean of ``w 1{pass}`` is ``T(t1)`` and the mean of ``w 1{scatter} f(t)`` is
    ``int T(t) sigma_s f(t) dt`` for a test function ``f``; every ray is guided."""
    from nerf.reference.guided_distance import guided_flight
    from nerf.reference.tracking import PASSED, SCATTERED

    sigma_a, sigma_s = 0.3, 1.2
    medium = HomogeneousMedium(sigma_a, sigma_s, bbox=((-1, -1, -1), (1, 1, 1)))
    scene = Scene(media=[medium])
    walk = GuidedWalk(scene, Guiding(cells=4, distance=True, segments=8))
    generator = torch.Generator().manual_seed(4)
    walk.cache.learned[:] = True
    walk.cache.scattered = torch.rand(walk.cache.n_cells, dtype=F64, generator=generator) ** 4
    n = 200_000
    origins = torch.tensor([[-3.0, 0.1, -0.2]], dtype=F64).expand(n, 3)
    direction = torch.tensor([1.0, 0.05, 0.1], dtype=F64)
    directions = (direction / direction.norm()).expand(n, 3)

    def never(rows):
        raise AssertionError("a ray through learned cells took the plain free flight")

    inf = torch.full((n,), float("inf"), dtype=F64)
    flight = guided_flight(walk, origins, directions, inf, never, generator)
    t_in = (-1.0 - origins[0, 0]) / directions[0, 0]
    length = 2.0 / float(directions[0, 0])
    sigma_t = sigma_a + sigma_s
    w = flight.weight[:, 0]
    passed = torch.where(flight.event == PASSED, w, 0.0)
    assert abs(float(passed.mean()) - math.exp(-sigma_t * length)) < 4.0 * float(
        passed.std() / math.sqrt(n)
    )

    def f(s):  # a test function of the distance into the box
        return 1.0 + torch.cos(3.0 * s)

    s = torch.where(flight.event == SCATTERED, flight.t - t_in, 0.0)
    scattered = torch.where(flight.event == SCATTERED, w * f(s), 0.0)
    grid = torch.linspace(0.0, length, 200_001, dtype=F64)
    integrand = torch.exp(-sigma_t * grid) * sigma_s * f(grid)
    exact = float(torch.trapezoid(integrand, grid))
    assert abs(float(scattered.mean()) - exact) < 4.0 * float(scattered.std() / math.sqrt(n))
    assert walk.distance_flights == n


def test_guided_distances_refuse_emissive_media():
    medium = HomogeneousMedium(0.5, 0.5, emission=(1.0, 0.5, 0.2), bbox=((-1, -1, -1), (1, 1, 1)))
    with pytest.raises(ValueError, match=r"guiding\.distance needs media without emission"):
        GuidedWalk(Scene(media=[medium]), Guiding(distance=True))
    GuidedWalk(Scene(media=[medium]), Guiding())  # the other components do not mind


def test_a_scene_file_asking_distance_guiding_of_emissive_volumes_is_refused():
    from nerf.errors import SceneError
    from nerf.scene.description import load_scene_description

    with pytest.raises(SceneError, match=r"render\.guiding\.distance needs volumes without"):
        load_scene_description(
            "configs/scenes/blob.yaml",
            overrides=["render.integrator=path", "render.guiding={distance: true}"],
        )
    room = load_scene_description("configs/scenes/room.yaml", ["render.guiding={distance: true}"])
    assert room.render.guiding.distance
