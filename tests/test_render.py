"""Numerical contracts of the discrete volume renderer against closed forms."""

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import integrate, special

from nerf import (
    Rays,
    RenderOptions,
    accumulate_along_rays,
    alpha_from_density,
    composite_background,
    interval_midpoints,
    render_rays,
    stratified_samples,
    transmittance_from_density,
    uniform_edges,
    weights_from_alpha,
    weights_from_density,
)


def _axis_rays(n_rays: int, dtype=torch.float64) -> Rays:
    origins = torch.zeros(n_rays, 3, dtype=dtype)
    directions = torch.zeros(n_rays, 3, dtype=dtype)
    directions[:, 0] = 1.0
    return Rays(origins, directions)


@pytest.mark.parametrize("n_samples", [1, 2, 7, 64, 513])
@pytest.mark.parametrize("sigma", [0.0, 0.01, 1.0, 37.0])
def test_constant_density_opacity_is_exact(n_samples, sigma):
    near, far = 2.0, 6.0
    gen = torch.Generator().manual_seed(n_samples)
    edges = stratified_samples(near, far, n_samples, n_rays=16, generator=gen, dtype=torch.float64)
    deltas = edges[:, 1:] - edges[:, :-1]
    weights, _, _ = weights_from_density(torch.full_like(deltas, sigma), deltas)
    expected = 1.0 - math.exp(-sigma * (far - near))
    torch.testing.assert_close(
        weights.sum(-1), torch.full((16,), expected, dtype=torch.float64), rtol=1e-12, atol=1e-12
    )


def test_float32_constant_density_to_float_precision():
    edges = uniform_edges(0.5, 4.0, 128, n_rays=4)
    deltas = edges[:, 1:] - edges[:, :-1]
    weights, _, _ = weights_from_density(torch.full_like(deltas, 0.8), deltas)
    expected = 1.0 - math.exp(-0.8 * 3.5)
    assert torch.allclose(weights.sum(-1), torch.tensor(expected), atol=2e-6)


def test_piecewise_constant_medium_matches_closed_form():
    """Pieces [a_k, b_k] of density s_k and colour c_k: C = sum_k T(a_k) (1 - e^{-s_k L_k}) c_k + T bg."""
    rng = np.random.default_rng(0)
    breakpoints = np.sort(rng.uniform(1.0, 5.0, size=5))
    pieces = np.concatenate([[1.0], breakpoints, [5.0]])
    sigma_k = rng.uniform(0.0, 3.0, size=len(pieces) - 1)
    color_k = rng.uniform(0.0, 1.0, size=(len(pieces) - 1, 3))
    background = np.array([0.2, 0.5, 0.9])

    expected = np.zeros(3)
    optical_depth = 0.0
    for a, b, s, c in zip(pieces[:-1], pieces[1:], sigma_k, color_k, strict=True):
        expected += math.exp(-optical_depth) * (1 - math.exp(-s * (b - a))) * c
        optical_depth += s * (b - a)
    expected += math.exp(-optical_depth) * background

    # Subdivide every piece into a few intervals; the quadrature is exact on each.
    edges = np.unique(np.concatenate([np.linspace(a, b, 4) for a, b in itertools.pairwise(pieces)]))
    t_edges = torch.tensor(edges)[None]
    mid = interval_midpoints(t_edges)[0].numpy()
    piece = np.searchsorted(pieces, mid) - 1
    sigma = torch.tensor(sigma_k[piece])[None]
    rgb = torch.tensor(color_k[piece])[None]
    weights, _, _ = weights_from_density(sigma, t_edges[:, 1:] - t_edges[:, :-1])
    color = composite_background(
        accumulate_along_rays(weights, rgb),
        accumulate_along_rays(weights),
        torch.tensor(background),
    )
    np.testing.assert_allclose(color[0].numpy(), expected, rtol=1e-13, atol=1e-14)


def _gaussian_blob(a=4.0, m=3.0, s=0.6, near=2.4, far=5.0):
    # The ray starts inside the blob: with density vanishing at both ends a Riemann sum would be
    # spuriously accurate (the endpoint terms of Euler-Maclaurin vanish).
    def sigma(t):
        return a * np.exp(-((t - m) ** 2) / (2 * s * s))

    def tau(t):  # integral of sigma from near to t, with erf
        k = s * math.sqrt(2)
        return (
            a
            * s
            * math.sqrt(math.pi / 2)
            * (special.erf((t - m) / k) - special.erf((near - m) / k))
        )

    def color(t):  # a smooth colour ramp along the ray
        return np.stack([0.5 + 0.4 * np.sin(t), 0.3 + 0.1 * t, np.exp(-t / 4)], axis=-1)

    return sigma, tau, color, near, far


@pytest.mark.parametrize("rule, expected_order", [("left", 1.0), ("midpoint", 2.0)])
def test_gaussian_blob_converges_with_expected_order(rule, expected_order):
    """The quadrature converges to the erf closed form.

    Evaluating sigma at the left end of each interval (where the original NeRF code puts its
    samples) is the first-order rule the lecture derives; this library evaluates at interval
    midpoints, which is second order. Both orders are measured from a log-log fit.
    """
    sigma_fn, tau_fn, color_fn, near, far = _gaussian_blob()
    exact_transmittance = math.exp(-tau_fn(far))
    exact_color = np.array(
        [
            integrate.quad(
                lambda t, c=c: math.exp(-tau_fn(t)) * sigma_fn(t) * color_fn(np.array(t))[c],
                near,
                far,
                epsabs=1e-13,
                epsrel=1e-13,
                limit=200,
            )[0]
            for c in range(3)
        ]
    )
    counts = [32, 64, 128, 256, 512, 1024]
    errors_t, errors_c = [], []
    for n in counts:
        t_edges = uniform_edges(near, far, n, n_rays=1, dtype=torch.float64)
        points = t_edges[:, :-1] if rule == "left" else interval_midpoints(t_edges)
        sigma = torch.tensor(sigma_fn(points.numpy()))
        rgb = torch.tensor(color_fn(points.numpy()))
        deltas = t_edges[:, 1:] - t_edges[:, :-1]
        weights, _, _ = weights_from_density(sigma, deltas)
        _, final_t = transmittance_from_density(sigma, deltas)
        errors_t.append(abs(final_t.item() - exact_transmittance))
        errors_c.append(np.abs(accumulate_along_rays(weights, rgb)[0].numpy() - exact_color).max())
    for errors in (errors_t, errors_c):
        slope = -np.polyfit(np.log(counts), np.log(errors), 1)[0]
        assert abs(slope - expected_order) < 0.15, (rule, slope, errors)
    assert errors_c[-1] < (5e-3 if rule == "left" else 1e-5)


@pytest.mark.parametrize("sigma_value", [0.0, 1e-8, 1e-3, 1.0, 1e3, 1e6])
@pytest.mark.parametrize("delta_value", [1e-9, 1e-4, 1e-1, 1.0, 1e4])
def test_finite_outputs_and_gradients(sigma_value, delta_value):
    sigma = torch.full((3, 16), sigma_value, dtype=torch.float32)
    sigma[1] *= torch.linspace(0, 2, 16)  # a ramp, with one zero
    sigma.requires_grad_(True)
    deltas = torch.full((3, 16), delta_value, dtype=torch.float32)
    deltas[2, ::3] = 0.0  # repeated edges
    rgb = torch.rand(3, 16, 3, generator=torch.Generator().manual_seed(0), requires_grad=True)
    weights, transmittance, alpha = weights_from_density(sigma, deltas)
    color = accumulate_along_rays(weights, rgb)
    loss = color.sum() + weights.sum() + transmittance.sum()
    loss.backward()
    for x in (weights, transmittance, alpha, color, sigma.grad, rgb.grad):
        assert torch.isfinite(x).all()
    assert (alpha >= 0).all() and (alpha <= 1).all()
    assert (weights.sum(-1) <= 1 + 1e-6).all()


def test_alpha_and_density_forms_agree():
    gen = torch.Generator().manual_seed(1)
    sigma = torch.rand(5, 32, generator=gen, dtype=torch.float64) * 4
    deltas = torch.rand(5, 32, generator=gen, dtype=torch.float64) * 0.2
    w_density, t_density, alpha = weights_from_density(sigma, deltas)
    w_alpha, t_alpha = weights_from_alpha(alpha)
    torch.testing.assert_close(w_density, w_alpha, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(t_density, t_alpha, rtol=1e-10, atol=1e-12)
    # Transmittance is the product of survival probabilities, T_i = prod_{j<i} (1 - alpha_j).
    survival = torch.cumprod(
        torch.cat([torch.ones(5, 1, dtype=sigma.dtype), 1 - alpha[:, :-1]], -1), -1
    )
    torch.testing.assert_close(t_density, survival, rtol=1e-10, atol=1e-12)


def test_alpha_precision_for_tiny_optical_depth():
    alpha = alpha_from_density(torch.tensor([1e-10], dtype=torch.float32), torch.tensor([1e-3]))
    assert alpha.item() == pytest.approx(1e-13, rel=1e-5)  # 1 - exp(-x) would round to 0


class _SlabField:
    """Density ``sigma`` inside ``lo < x < hi`` (rays run along +x), constant colour."""

    def __init__(self, lo, hi, sigma, rgb=(0.9, 0.2, 0.1)):
        self.lo, self.hi, self.sigma, self.rgb = lo, hi, sigma, torch.tensor(rgb)

    def __call__(self, positions, directions):
        inside = (positions[:, 0] > self.lo) & (positions[:, 0] < self.hi)
        sigma = torch.where(inside, self.sigma, 0.0).to(positions.dtype)
        return self.rgb.to(positions.dtype).expand(len(positions), 3), sigma


def test_render_rays_constant_field_both_passes():
    field = _SlabField(-1e9, 1e9, 0.3)
    options = RenderOptions(n_coarse=16, n_fine=32, near=2.0, far=6.0, background="black")
    out = render_rays(field, _axis_rays(8), options, generator=torch.Generator().manual_seed(0))
    expected = 1 - math.exp(-0.3 * 4.0)
    for result in (out, out.coarse):
        torch.testing.assert_close(result.opacity, torch.full((8,), expected, dtype=torch.float64))
        torch.testing.assert_close(result.rgb, expected * field.rgb.to(torch.float64).expand(8, 3))


def test_hierarchical_pass_resolves_a_thin_opaque_slab():
    """A slab thinner than a coarse interval: the fine pass puts samples in it and finds its depth.

    The coarse midpoint 3.5625 lies in the slab, so the coarse pass sees the slab as filling the
    whole interval [3.5, 3.625]; the importance samples then resolve its front face.
    """
    field = _SlabField(3.55, 3.58, 500.0)
    options = RenderOptions(
        n_coarse=32, n_fine=64, near=2.0, far=6.0, background="white", perturb=False
    )
    out = render_rays(field, _axis_rays(4), options)
    t_mid = interval_midpoints(out.t_edges)
    inside = ((t_mid > 3.55) & (t_mid < 3.58)).sum(-1)
    assert (inside >= 10).all()  # a fair share of the 64 importance samples land in it
    torch.testing.assert_close(out.opacity, torch.ones(4, dtype=torch.float64), atol=1e-4, rtol=0)
    assert torch.allclose(out.depth, torch.full((4,), 3.55, dtype=torch.float64), atol=0.003)
    # The coarse pass only knows the slab to within its interval.
    assert ((out.coarse.depth - 3.55).abs() > 0.01).all()


def test_scene_aabb_clips_rays_to_the_box():
    """With the medium filling the box, clipped intervals tile exactly the occupied segment."""
    field = _SlabField(-1.0, 1.0, 2.0)
    rays = Rays(
        torch.tensor([[-4.0, 0.0, 0.0]]).repeat(3, 1), torch.tensor([[1.0, 0.0, 0.0]]).repeat(3, 1)
    )
    rays.origins[1, 1] = 5.0  # misses the box: empty
    boxed = RenderOptions(
        n_coarse=8, n_fine=0, near=0.0, far=8.0, perturb=False, scene_aabb=[-1.0] * 3 + [1.0] * 3
    )
    out = render_rays(field, rays, boxed)
    expected = 1 - math.exp(-2.0 * 2.0)
    torch.testing.assert_close(out.opacity[[0, 2]], torch.full((2,), expected), rtol=1e-6, atol=0)
    assert out.opacity[1].item() == 0.0
    torch.testing.assert_close(out.t_edges[0, [0, -1]], torch.tensor([3.0, 5.0]))
