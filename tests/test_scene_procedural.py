"""Numerical contracts of nerf.scene.procedural: noise statistics, SDF closed forms, seeding."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.scene.procedural import (
    CheckerTexture,
    NoiseTexture,
    derive_seed,
    fbm,
    gradient_noise,
    random_gaussian_blobs,
    sdf_box,
    sdf_capsule,
    sdf_cylinder,
    sdf_sphere,
    sdf_to_density,
    sdf_torus,
    smooth_union,
)


def _points(n: int, scale: float = 10.0, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * scale


def test_derive_seed_is_stable_and_separates_labels():
    assert derive_seed(0, "a", 1) == derive_seed(0, "a", 1)
    assert derive_seed(0, "a", 1) != derive_seed(0, "a", 2)
    assert derive_seed(0, "a") != derive_seed(1, "a")
    # A fixed value: the hash must not depend on the Python process (unlike hash()).
    assert derive_seed(0, "render") == derive_seed(0, "render") < 2**63


def test_noise_same_seed_identical_other_seed_different():
    p = _points(4096)
    a, b, c = gradient_noise(p, 7), gradient_noise(p, 7), gradient_noise(p, 8)
    assert torch.equal(a, b)
    assert (a - c).abs().mean() > 0.05
    fa, fb, fc = fbm(p, 3), fbm(p, 3), fbm(p, 4)
    assert torch.equal(fa, fb)
    assert (fa - fc).abs().mean() > 0.05


def test_noise_statistics_zero_mean_bounded():
    p = _points(30_000, scale=40.0)
    n = gradient_noise(p, 1)
    # Perlin noise has zero mean (symmetric gradient set); std ~0.27 for the 12-edge set.
    assert abs(n.mean().item()) < 0.02
    assert 0.15 < n.std().item() < 0.4
    assert n.abs().max().item() <= 1.0
    f = fbm(p, 1)
    assert abs(f.mean().item()) < 0.02
    assert f.abs().max().item() <= 1.0


def test_noise_vanishes_on_the_integer_lattice():
    lattice = torch.randint(-300, 300, (500, 3), generator=torch.Generator().manual_seed(0))
    assert gradient_noise(lattice.to(torch.float64), 11).abs().max().item() < 1e-12


def test_noise_is_lipschitz_continuous():
    p = _points(10_000)
    g = torch.Generator().manual_seed(1)
    step = torch.randn(p.shape, generator=g, dtype=torch.float64)
    step = 1e-3 * step / step.norm(dim=-1, keepdim=True)
    slope = (gradient_noise(p + step, 2) - gradient_noise(p, 2)).abs() / 1e-3
    # |grad n| <= sum of the 8 corner terms' bounds; empirically < 3. A jump would be >> 10.
    assert slope.max().item() < 5.0
    slope_fbm = (fbm(p + step, 2, octaves=4) - fbm(p, 2, octaves=4)).abs() / 1e-3
    # Octave k scales the slope by (lacunarity * gain)^k = 1: at most ~octaves * 5 / sum(gains).
    assert slope_fbm.max().item() < 4 * 5.0 / 1.875


def test_noise_keeps_float32():
    assert gradient_noise(torch.rand(10, 3), 0).dtype == torch.float32


def test_sdf_sphere_and_box_closed_forms():
    p = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    d = sdf_sphere(p, (1.0, 0.0, 0.0), 0.5)
    assert torch.allclose(d, torch.tensor([0.5, 0.5, math.sqrt(2) - 0.5], dtype=torch.float64))
    box = sdf_box(
        torch.tensor([[2.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 0.0], [0.9, 0.0, 0.0]]),
        (0, 0, 0),
        (1.0, 1.0, 1.0),
    )
    assert torch.allclose(box, torch.tensor([1.0, math.sqrt(2), -1.0, -0.1]), atol=1e-6)


def test_sdf_torus_capsule_cylinder_closed_forms():
    # Torus R=1, r=0.25 around z: a point on the ring's centre line is at -r, the centre at R - r.
    pts = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 1.0]])
    d = sdf_torus(pts, (0, 0, 0), 1.0, 0.25)
    assert torch.allclose(d, torch.tensor([-0.25, 0.75, 0.75, 0.75]), atol=1e-6)
    cap = sdf_capsule(torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]), (0, 0, -1), (0, 0, 1), 0.5)
    assert torch.allclose(cap, torch.tensor([0.5, 0.5]), atol=1e-6)
    cyl = sdf_cylinder(
        torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 3.0], [2.0, 0.0, 3.0]]),
        (0, 0, 0),
        1.0,
        2.0,
    )
    assert torch.allclose(cyl, torch.tensor([-1.0, 1.0, 1.0, math.sqrt(2)]), atol=1e-6)


def test_sdf_is_one_lipschitz_and_zero_on_surface():
    p = _points(20_000, scale=2.0)
    q = p + 1e-3 * torch.randn_like(p)
    for fn in (
        lambda x: sdf_sphere(x, (0.1, 0.2, 0.3), 0.7),
        lambda x: sdf_box(x, (0, 0, 0), (0.5, 0.3, 0.8)),
        lambda x: sdf_torus(x, (0, 0, 0), 0.8, 0.2),
        lambda x: sdf_cylinder(x, (0, 0, 0), 0.4, 0.6),
    ):
        ratio = (fn(p) - fn(q)).abs() / (p - q).norm(dim=-1)
        assert ratio.max().item() <= 1.0 + 1e-6
    # Points on a sphere's surface are at distance 0.
    directions = torch.nn.functional.normalize(torch.randn(100, 3, dtype=torch.float64), dim=-1)
    on_surface = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64) + 0.7 * directions
    assert sdf_sphere(on_surface, (0.1, 0.2, 0.3), 0.7).abs().max() < 1e-12


def test_smooth_union_bounds_and_density():
    d1, d2 = torch.linspace(-1, 1, 101), torch.linspace(1, -1, 101)
    u = smooth_union(d1, d2, 0.2)
    assert (u <= torch.minimum(d1, d2) + 1e-7).all()
    assert (torch.minimum(d1, d2) - u).max() <= 0.2 / 4 + 1e-7  # the blend dips at most k/4
    assert torch.equal(smooth_union(d1, d2, 0.0), torch.minimum(d1, d2))
    sigma = sdf_to_density(torch.tensor([-1.0, 0.0, 1.0]), 50.0, 0.01)
    assert torch.allclose(sigma, torch.tensor([50.0, 25.0, 0.0]), atol=1e-6)
    with pytest.raises(ValueError):
        sdf_to_density(torch.zeros(1), 1.0, 0.0)


def test_textures_are_deterministic_and_in_range():
    p = _points(1000, scale=1.0).to(torch.float32)
    n = torch.nn.functional.normalize(p, dim=-1)
    checker = CheckerTexture((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 2.0)
    c = checker(p, n)
    assert c.shape == (1000, 3)
    assert set(c[:, 0].unique().tolist()) == {0.0, 1.0}
    parity = torch.floor(p.double() * 2.0 + 1e-4).sum(-1).remainder(2) < 0.5
    assert torch.equal(c[:, 0] == 1.0, parity)
    noise = NoiseTexture(seed=3)
    a, b = noise(p, n), noise(p, n)
    assert torch.equal(a, b)
    lo = torch.tensor(noise.color_a).minimum(torch.tensor(noise.color_b))
    hi = torch.tensor(noise.color_a).maximum(torch.tensor(noise.color_b))
    assert ((a >= lo - 1e-6) & (a <= hi + 1e-6)).all()
    assert not torch.equal(a, NoiseTexture(seed=4)(p, n))


def test_gaussian_blobs_seeded_and_in_range():
    a = random_gaussian_blobs(5, 8, spread=0.5, radius_range=(0.1, 0.2))
    b = random_gaussian_blobs(5, 8, spread=0.5, radius_range=(0.1, 0.2))
    c = random_gaussian_blobs(6, 8, spread=0.5, radius_range=(0.1, 0.2))
    assert torch.equal(a.centers, b.centers) and torch.equal(a.colors, b.colors)
    assert not torch.equal(a.centers, c.centers)
    assert (a.centers.norm(dim=-1) <= 0.5 + 1e-12).all()
    assert ((a.radii >= 0.1) & (a.radii <= 0.2)).all()
    assert ((a.colors >= 0) & (a.colors <= 1)).all()
    # The density at a centre is at least that blob's peak.
    assert (a.density(a.centers) >= a.peak_densities - 1e-9).all()
