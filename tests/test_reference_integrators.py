"""Closed-form, statistical and renderer-against-renderer tests of the reference integrators."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from nerf.cameras import Intrinsics, Rays, look_at, pixel_rays
from nerf.reference import (
    DirectionalLight,
    EnvironmentLight,
    GaussianMixtureMedium,
    GridMedium,
    HomogeneousMedium,
    Material,
    PointLight,
    Scene,
    Surface,
    path_trace,
    render_emission_absorption,
)
from nerf.render.dense import render_from_samples
from nerf.render.sampling import uniform_edges

F64 = torch.float64


# The tracking loops run many small ops: intra-op threads only add barrier waits.
pytestmark = pytest.mark.usefixtures("one_thread")


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _camera_rays(size=8, eye=(0.0, -4.0, 0.5), fov=0.6) -> Rays:
    intr = Intrinsics.from_camera_angle_x(fov, size, size)
    return pixel_rays(intr, look_at(eye, (0, 0, 0)), dtype=F64).reshape(-1)


def _z(a, b, err_a, err_b=0.0):
    return (a - b) / torch.sqrt(err_a**2 + torch.as_tensor(err_b) ** 2).clamp_min(1e-12)


def _hetero_grid(seed=0, n=10, scale=3.0, **kwargs):
    density = torch.rand(n, n, n, generator=_gen(seed), dtype=F64) ** 2 * scale
    return GridMedium(density, ((-1, -1, -1), (1, 1, 1)), majorant_resolution=4, **kwargs)


# -- absorption only ---------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["box", "ellipsoid"])
def test_absorption_transmittance_matches_chord_length(shape):
    sigma = 0.8
    medium = HomogeneousMedium(sigma, 0.0, bbox=((-1, -1, -1), (1, 1, 1)), shape=shape)
    scene = Scene(media=[medium], environment=EnvironmentLight(color=(1.0, 1.0, 1.0)))
    rays = _camera_rays(8)
    t_in, t_out = medium.chord(rays.origins, rays.directions)
    exact = torch.exp(-sigma * (t_out - t_in).clamp_min(0.0))
    ea = render_emission_absorption(scene, rays)
    assert torch.allclose(ea.rgb[:, 1], exact, atol=1e-10)
    assert torch.allclose(ea.alpha, 1 - exact, atol=1e-10)
    pt = path_trace(scene, rays, spp=256, max_depth=3, seed=1, progress=False)
    assert torch.allclose(pt.alpha, 1 - exact, atol=1e-10)  # deterministic primary transmittance
    z = _z(pt.rgb[:, 0], exact, pt.rgb_error[:, 0])
    assert float(z.abs().max()) < 4.5 and abs(float(z.mean())) < 4 / math.sqrt(len(z))
    # The expected termination depth of a constant medium along a chord of length L from t_in.
    length = (t_out - t_in).clamp_min(0.0)
    mean_t = t_in + 1 / sigma - length * exact / (1 - exact)
    hit = length > 1e-6
    assert torch.allclose(ea.depth_distance[hit], mean_t[hit], rtol=1e-6)


# -- furnaces ----------------------------------------------------------------------------------


@pytest.mark.parametrize("g", [-0.5, 0.0, 0.7])
def test_volumetric_white_furnace(g):
    level = 0.7
    medium = _hetero_grid(seed=2, scale=6.0, albedo=(1.0, 1.0, 1.0), g=g)
    scene = Scene(media=[medium], environment=EnvironmentLight(color=(level,) * 3))
    rays = _camera_rays(6, eye=(0.0, -3.0, 0.2), fov=0.9)
    out = path_trace(
        scene, rays, spp=48, max_depth=200, russian_roulette_depth=200, seed=3, progress=False
    )
    z = _z(out.rgb, level, out.rgb_error)
    assert float(z.abs().max()) < 4.5
    pooled = (out.rgb.mean() - level) / (out.rgb_error.square().sum().sqrt() / out.rgb.numel())
    assert abs(float(pooled)) < 4


def test_diffuse_sphere_furnace_with_russian_roulette():
    rho, le = 0.6, torch.tensor([1.0, 0.5, 0.25], dtype=F64)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    material = Material("diffuse", albedo=(rho,) * 3, emission=tuple(le.tolist()))
    scene = Scene(surfaces=[Surface(sphere, material)])
    o = torch.zeros(64, 3, dtype=F64) + torch.tensor([0.2, -0.3, 0.1], dtype=F64)
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=_gen(4), dtype=F64), dim=-1)
    # 256 paths per ray: at 64 the per-ray mean of the roulette estimator is still skewed
    # (a heavy upper tail), and the per-ray z-scores below are not yet close to normal.
    out = path_trace(
        scene, Rays(o, d), spp=256, max_depth=100, russian_roulette_depth=2, seed=5, progress=False
    )
    expected = le / (1 - rho)
    pooled = (out.rgb.mean(0) - expected) / (out.rgb_error.square().sum(0).sqrt() / 64)
    assert float(pooled.abs().max()) < 4, (out.rgb.mean(0), expected)
    assert float(_z(out.rgb, expected, out.rgb_error).abs().max()) < 5
    assert torch.all(out.alpha == 1.0)


# -- surfaces: closed forms -------------------------------------------------------------------


def test_directional_light_on_diffuse_sphere_is_lambert():
    albedo = torch.tensor([0.8, 0.5, 0.3], dtype=F64)
    irradiance = torch.tensor([2.0, 2.0, 1.0], dtype=F64)
    direction = torch.nn.functional.normalize(torch.tensor([-0.3, 1.0, -0.6], dtype=F64), dim=0)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    scene = Scene(
        surfaces=[Surface(sphere, Material("diffuse", albedo=tuple(albedo.tolist())))],
        lights=[DirectionalLight(direction, irradiance)],
    )
    rays = _camera_rays(12, fov=0.7)
    out = path_trace(scene, rays, spp=2, max_depth=1, seed=6, progress=False)
    cos = (out.normals @ -direction).clamp_min(0.0)
    expected = albedo / math.pi * irradiance * cos[:, None]
    hit = out.alpha == 1.0
    assert int(hit.sum()) > 20
    assert torch.allclose(out.rgb[hit], expected[hit], atol=1e-9)  # one delta light: exact
    assert torch.all(out.rgb[~hit] == 0) and torch.all(torch.isinf(out.depth_distance[~hit]))
    # Depth of a hit is the distance to the (faceted, inscribed) unit sphere.
    o, d = rays.origins[hit], rays.directions[hit]
    b = (o * d).sum(-1)
    t_sphere = -b - (b * b - (o * o).sum(-1) + 1.0).sqrt()
    gap = out.depth_distance[hit] - t_sphere
    assert float(gap.min()) > -1e-6 and float(gap.max()) < 0.03


def test_point_light_on_plane_inverse_square():
    plane = trimesh.Trimesh(
        vertices=[[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], faces=[[0, 1, 2], [0, 2, 3]]
    )
    intensity = torch.tensor([3.0, 2.0, 1.0], dtype=F64)
    light = torch.tensor([0.3, -0.2, 1.5], dtype=F64)
    scene = Scene(
        surfaces=[Surface(plane, Material(albedo=(0.5, 0.5, 0.5)))],
        lights=[PointLight(light, intensity)],
    )
    o = torch.tensor([[0.0, 0.0, 3.0]], dtype=F64).expand(50, 3)
    d = torch.nn.functional.normalize(
        torch.cat(
            [
                torch.rand(50, 2, generator=_gen(7), dtype=F64) * 2 - 1,
                -torch.ones(50, 1, dtype=F64),
            ],
            1,
        ),
        dim=-1,
    )
    out = path_trace(scene, Rays(o, d), spp=1, max_depth=1, seed=8, progress=False)
    x = o + (3.0 / -d[:, 2:3]) * d
    offset = light - x
    r2 = offset.square().sum(-1)
    expected = 0.5 / math.pi * intensity * (offset[:, 2] / r2.sqrt() / r2)[:, None]
    assert torch.allclose(out.rgb, expected, rtol=1e-6)


def test_primary_pass_of_surfaces_alone_is_the_general_forms():
    """A scene of surfaces alone skips the media's integrals: its alpha, distance and normals are
    the closed forms (a plane z = 0 seen from z = 3), and bit for bit what the general form
    gives once the scene holds a medium that no ray crosses."""
    plane = trimesh.Trimesh(
        vertices=[[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], faces=[[0, 1, 2], [0, 2, 3]]
    )
    g = _gen(11)
    o = torch.tensor([0.0, 0.0, 3.0], dtype=F64) + 0.3 * torch.randn(400, 3, generator=g, dtype=F64)
    d = torch.cat(
        [torch.rand(400, 2, generator=g, dtype=F64) - 0.5, -torch.ones(400, 1, dtype=F64)], 1
    )
    d[:50] *= -1.0  # away from the plane
    d = torch.nn.functional.normalize(d, dim=-1)
    surface = Surface(plane, Material(albedo=(0.5, 0.5, 0.5)))
    unseen = HomogeneousMedium(1.0, 1.0, bbox=((5.0, 5.0, 5.0), (6.0, 6.0, 6.0)))
    runs = [
        path_trace(scene, Rays(o, d), spp=1, max_depth=0, seed=3, progress=False)
        for scene in (Scene(surfaces=[surface]), Scene(surfaces=[surface], media=[unseen]))
    ]
    t = -o[:, 2] / d[:, 2]
    x = o + t[:, None] * d
    hit = (t > 0) & (x[:, :2].abs() < 1).all(-1)
    assert 100 < int(hit.sum()) < 350
    alone = runs[0]
    assert torch.equal(alone.alpha, hit.to(F64))
    assert torch.allclose(alone.depth_distance[hit], t[hit], rtol=1e-12)
    assert bool(torch.isinf(alone.depth_distance[~hit]).all())
    facing = torch.zeros(400, 3, dtype=F64)
    facing[hit, 2] = 1.0  # every ray that hits comes from above
    assert torch.allclose(alone.normals, facing, atol=1e-12)
    for field in ("alpha", "depth_distance", "normals"):
        assert torch.equal(getattr(alone, field), getattr(runs[1], field)), field


def test_glossy_brdf_conserves_energy_and_pdf_matches_sampling():
    material = Material("glossy", albedo=(1.0, 1.0, 1.0), specular=0.5, roughness=0.4)
    n = 100_000
    normal = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand(n, 3)
    points = torch.zeros(n, 3, dtype=F64)
    for cos_o in (0.95, 0.5, 0.1):
        wo = torch.tensor([[math.sqrt(1 - cos_o**2), 0.0, cos_o]], dtype=F64).expand(n, 3)
        wi, weight, pdf = material.sample(
            wo, normal, points, torch.rand(n, 3, generator=_gen(9), dtype=F64)
        )
        albedo = weight.mean(0)
        assert float(albedo.max()) <= 1.0 + 4 * float(weight.std(0).max()) / math.sqrt(n)
        _, pdf_eval = material.eval(wo, wi, normal, points)
        ok = pdf > 0
        assert torch.allclose(pdf[ok], pdf_eval[ok])
        # The pdf integrates to 1 over the hemisphere (uniform-sphere estimate).
        u = torch.rand(n, 2, generator=_gen(10), dtype=F64)
        z = 1 - 2 * u[:, 0]
        r = (1 - z * z).sqrt()
        w_u = torch.stack(
            [r * torch.cos(2 * math.pi * u[:, 1]), r * torch.sin(2 * math.pi * u[:, 1]), z], -1
        )
        _, p_u = material.eval(wo, w_u, normal, points)
        integral = float((p_u * 4 * math.pi).mean())
        tol = 5 * float((p_u * 4 * math.pi).std()) / math.sqrt(n)
        # Specular samples reflected below the horizon are lost (weight 0), so <= 1.
        assert integral < 1 + tol
        if cos_o > 0.9:
            assert integral > 0.97 - tol
    # A highlight: the mirror direction reflects more than the same angle off-specular.
    wo = torch.nn.functional.normalize(torch.tensor([[0.5, 0.0, 0.8]], dtype=F64), dim=-1)
    mirror = wo * torch.tensor([-1.0, -1.0, 1.0], dtype=F64)
    off = torch.nn.functional.normalize(torch.tensor([[0.0, 0.5, 0.8]], dtype=F64), dim=-1)
    n1 = normal[:1]
    assert float(material.eval(wo, mirror, n1, points[:1])[0][0, 0]) > 2 * float(
        material.eval(wo, off, n1, points[:1])[0][0, 0]
    )


# -- emission–absorption: renderer against renderer ------------------------------------------


def _mixture_scene():
    medium = GaussianMixtureMedium(
        centers=[[-0.3, 0.0, 0.1], [0.4, 0.2, -0.2], [0.0, -0.3, 0.3]],
        radii=[0.25, 0.3, 0.15],
        peak_densities=[6.0, 3.0, 9.0],
        colors=[[1.0, 0.2, 0.1], [0.1, 0.9, 0.3], [0.2, 0.3, 1.0]],
    )
    return medium, Scene(media=[medium], environment=EnvironmentLight(color=(1.0, 1.0, 1.0)))


def test_emission_absorption_matches_nerf_renderer_on_gaussian_mixture():
    medium, scene = _mixture_scene()
    rays = _camera_rays(10, fov=0.5)
    ea = render_emission_absorption(scene, rays, tol=1e-7)
    assert ea.stats["unconverged"] == 0

    def field(x, _d):
        sigma_a, _, emission = medium.coefficients(x.to(F64))
        return emission, sigma_a[:, 0]

    t_edges = uniform_edges(2.0, 6.0, 4096, n_rays=len(rays), dtype=F64)
    nerf = render_from_samples(field, rays, t_edges, torch.ones(len(rays), 3, dtype=F64))
    assert float((nerf.rgb.to(F64) - ea.rgb).abs().max()) < 1e-3
    assert float((nerf.opacity.to(F64) - ea.alpha).abs().max()) < 1e-3
    assert float((nerf.rgb.to(F64) - ea.rgb).abs().max()) > 0  # they are different renderers


def test_emission_absorption_transmittance_matches_brute_force():
    medium, scene = _mixture_scene()
    rays = _camera_rays(6, fov=0.5)
    ea = render_emission_absorption(scene, rays)
    s = torch.linspace(0.0, 8.0, 200_001, dtype=F64)
    x = (rays.origins[:, None] + s[None, :, None] * rays.directions[:, None]).reshape(-1, 3)
    sigma = medium.sigma_t(x)[:, 0].reshape(len(rays), -1)
    tau = torch.trapezoid(sigma, s, dim=-1)
    assert torch.allclose(ea.alpha, 1 - torch.exp(-tau), atol=1e-8)


def test_emission_absorption_on_grid_converges_within_tol():
    medium = _hetero_grid(seed=11, emission=(0.9, 0.4, 0.2))
    scene = Scene(media=[medium])
    rays = _camera_rays(5)
    coarse = render_emission_absorption(scene, rays, tol=1e-3)
    fine = render_emission_absorption(scene, rays, tol=1e-6, max_doublings=12)
    assert coarse.stats["unconverged"] == 0 and fine.stats["unconverged"] == 0
    assert float((coarse.rgb - fine.rgb).abs().max()) < 1e-3
    with pytest.raises(ValueError):
        render_emission_absorption(Scene(surfaces=[Surface(trimesh.creation.box())]), rays)


# -- estimators against each other ------------------------------------------------------------


def _chromatic_scene():
    medium = _hetero_grid(
        seed=12,
        scale=4.0,
        albedo=(0.9, 0.6, 0.3),
        emission=(0.3, 0.1, 0.5),
        sigma_t_rgb_scale=(1.0, 0.5, 2.0),
        g=0.4,
    )
    env = EnvironmentLight("gradient", top=(1.0, 0.9, 0.8), bottom=(0.1, 0.2, 0.3))
    return Scene(
        media=[medium],
        environment=env,
        lights=[DirectionalLight((0.2, 0.3, -1.0), (2.0, 2.0, 2.0))],
    )


def test_spectral_and_decomposition_tracking_agree_with_delta():
    scene = _chromatic_scene()
    rays = _camera_rays(5, eye=(0.0, -3.0, 0.3), fov=0.8)
    ref = path_trace(scene, rays, spp=192, max_depth=12, tracking="delta", seed=13, progress=False)
    for mode in ("spectral", "decomposition"):
        out = path_trace(scene, rays, spp=192, max_depth=12, tracking=mode, seed=14, progress=False)
        z = _z(out.rgb, ref.rgb, out.rgb_error, ref.rgb_error)
        assert float(z.abs().max()) < 5, mode
        pooled = (out.rgb - ref.rgb).mean(0) / (
            (out.rgb_error.square() + ref.rgb_error.square()).sum(0).sqrt() / len(rays)
        )
        assert float(pooled.abs().max()) < 4, (mode, pooled)
        assert torch.allclose(out.alpha, ref.alpha)


def test_homogeneous_equals_constant_grid():
    kw = {"g": 0.3}
    homo = HomogeneousMedium((0.5, 0.6, 0.7), (1.0, 0.8, 0.5), emission=(0.2, 0.1, 0.0), **kw)
    sigma_t = torch.tensor([1.5, 1.4, 1.2], dtype=F64)
    grid = GridMedium(
        torch.ones(4, 4, 4, dtype=F64),
        ((-1, -1, -1), (1, 1, 1)),
        albedo=tuple((torch.tensor([1.0, 0.8, 0.5]) / sigma_t).tolist()),
        emission=(0.2, 0.1, 0.0),
        sigma_t_rgb_scale=tuple(sigma_t.tolist()),
        **kw,
    )
    rays = _camera_rays(4, eye=(0.0, -3.0, 0.3), fov=0.8)
    env = EnvironmentLight(color=(0.5, 0.6, 0.7))
    a = path_trace(
        Scene(media=[homo], environment=env),
        rays,
        spp=128,
        max_depth=8,
        seed=15,
        tracking="spectral",
        progress=False,
    )
    b = path_trace(
        Scene(media=[grid], environment=env),
        rays,
        spp=128,
        max_depth=8,
        seed=16,
        tracking="spectral",
        progress=False,
    )
    z = _z(a.rgb, b.rgb, a.rgb_error, b.rgb_error)
    assert float(z.abs().max()) < 5
    assert torch.allclose(a.alpha, b.alpha, atol=1e-6)


def test_rmse_falls_as_inverse_sqrt_spp():
    medium = HomogeneousMedium(0.3, 1.5, bbox=((-1, -1, -1), (1, 1, 1)), shape="ellipsoid", g=0.5)
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    scene = Scene(
        media=[medium],
        surfaces=[Surface(box, Material("glossy", albedo=(0.7, 0.5, 0.3)))],
        lights=[DirectionalLight((0.3, 0.5, -1.0), (3.0, 3.0, 3.0))],
        environment=EnvironmentLight(color=(0.3, 0.3, 0.4)),
    )
    rays = _camera_rays(5, eye=(0.0, -3.0, 0.5), fov=0.8)
    ref = path_trace(scene, rays, spp=2048, max_depth=6, seed=100, progress=False).rgb
    spps = [4, 8, 16, 32, 64]
    rmse = []
    for spp in spps:
        errs = [
            (
                path_trace(
                    scene, rays, spp=spp, max_depth=6, seed=200 + 10 * spp + k, progress=False
                ).rgb
                - ref
            )
            .square()
            .mean()
            for k in range(3)
        ]
        rmse.append(float(torch.stack(errs).mean().sqrt()))
    slope = np.polyfit(np.log(spps), np.log(rmse), 1)[0]
    assert -0.65 < slope < -0.35, (slope, rmse)
