"""The packed renderer against the padded one: same weights, colours and gradients."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import pack_edges, unpack

from nerf.cameras import Rays
from nerf.render.dense import render_from_samples, weights_from_density
from nerf.render.packed import (
    PackedSamples,
    accumulate_along_rays_packed,
    exclusive_cumsum_packed,
    prune_mask,
    ray_offsets,
    render_packed,
    render_packed_deferred,
    transmittance_from_density_packed,
    weights_from_density_packed,
)
from nerf.render.sampling import stratified_samples


def _random_edges(n_rays: int, n_samples: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return stratified_samples(2.0, 6.0, n_samples, n_rays=n_rays, generator=g)


def _random_sigma(shape, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # Log-uniform over many magnitudes, with exact zeros: empty space, haze and opaque surfaces.
    sigma = torch.exp(torch.empty(shape).uniform_(-8.0, 6.0, generator=g))
    return torch.where(torch.rand(shape, generator=g) < 0.3, torch.zeros(shape), sigma)


def test_weights_match_padded_renderer():
    edges = _random_edges(64, 48, seed=0)
    sigma = _random_sigma((64, 48), seed=1)
    deltas = edges[:, 1:] - edges[:, :-1]
    w_ref, t_ref, a_ref = weights_from_density(sigma, deltas)
    samples = pack_edges(edges)
    w, t, a = weights_from_density_packed(sigma.reshape(-1), samples)
    torch.testing.assert_close(w, w_ref.reshape(-1), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(t, t_ref.reshape(-1), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(a, a_ref.reshape(-1), atol=1e-6, rtol=1e-5)
    _, final = transmittance_from_density_packed(sigma.reshape(-1), samples)
    torch.testing.assert_close(final, torch.exp(-(sigma * deltas).sum(-1)), atol=1e-6, rtol=1e-5)


def test_ragged_rays_match_per_ray_reference():
    """Rays with different sample counts (some with none) against the padded renderer ray by ray."""
    edges = _random_edges(40, 32, seed=2)
    sigma = _random_sigma((40, 32), seed=3)
    g = torch.Generator().manual_seed(4)
    lengths = torch.randint(0, 33, (40,), generator=g)
    lengths[5] = 0
    keep = torch.arange(32)[None, :] < lengths[:, None]  # a prefix of each ray
    samples = pack_edges(edges, keep)
    w, _, _ = weights_from_density_packed(sigma[keep], samples)
    padded, mask = unpack(w, samples)
    for r in range(40):
        n = int(lengths[r])
        if n == 0:
            assert not mask[r].any()
            continue
        ref, _, _ = weights_from_density(sigma[r, :n], edges[r, 1 : n + 1] - edges[r, :n])
        torch.testing.assert_close(padded[r, :n], ref, atol=1e-6, rtol=1e-5)
    offsets = ray_offsets(samples.ray_indices, 40)
    assert torch.equal(offsets[1:] - offsets[:-1], lengths)


def test_segmented_cumsum_is_exact_after_opaque_rays():
    """A ray after many very opaque rays keeps full precision (float64 sum, capped depths)."""
    n_rays, n = 2000, 64
    tau = torch.full((n_rays, n), 1e5)
    tau[-1] = 1e-7
    ray_indices = torch.arange(n_rays)[:, None].expand(n_rays, n).reshape(-1)
    exclusive = exclusive_cumsum_packed(tau.reshape(-1), ray_indices, n_rays).reshape(n_rays, n)
    expected = torch.arange(n, dtype=torch.float64) * 1e-7
    # Transmittance is exp(-exclusive): an absolute error of 1e-9 is far below float32 rounding.
    torch.testing.assert_close(exclusive[-1].double(), expected, atol=1e-9, rtol=0)
    assert torch.all(exclusive[:, 0] == 0)
    assert torch.all(exclusive[:-1, 1:] >= 110.0)  # opaque rays stay opaque


def test_render_and_gradients_match_render_from_samples():
    torch.manual_seed(0)
    n_rays, n_samples = 32, 24
    origins = torch.randn(n_rays, 3) * 0.1 + torch.tensor([0.0, 0.0, 4.0])
    directions = torch.nn.functional.normalize(
        torch.randn(n_rays, 3) * 0.2 + torch.tensor([0.0, 0.0, -1.0]), dim=-1
    )
    rays = Rays(origins, directions)
    edges = _random_edges(n_rays, n_samples, seed=5)
    background = torch.rand(n_rays, 3)
    layer = torch.nn.Linear(6, 4)

    def field(positions, dirs):
        h = layer(torch.cat([positions, dirs], dim=-1))
        return torch.sigmoid(h[:, :3]), torch.nn.functional.softplus(3.0 * h[:, 3])

    ref = render_from_samples(field, rays, edges, background)
    loss_ref = (ref.rgb**2).sum() + ref.depth.sum()
    grads_ref = torch.autograd.grad(loss_ref, list(layer.parameters()))

    out = render_packed(field, rays, pack_edges(edges), background, far=6.0)
    torch.testing.assert_close(out.rgb, ref.rgb, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out.opacity, ref.opacity, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out.depth, ref.depth, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out.weights, ref.weights.reshape(-1), atol=1e-6, rtol=1e-5)
    loss = (out.rgb**2).sum() + out.depth.sum()
    grads = torch.autograd.grad(loss, list(layer.parameters()))
    for g, g_ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(g, g_ref, atol=1e-5, rtol=1e-4)


def test_density_gradients_match_and_are_finite_across_magnitudes():
    edges = _random_edges(16, 32, seed=6)
    deltas = edges[:, 1:] - edges[:, :-1]
    for log_sigma in (-6.0, 0.0, 3.0, 6.0):
        sigma = torch.full((16, 32), math.exp(log_sigma), requires_grad=True)
        rgb = torch.rand(16, 32, 3)
        w_ref, _, _ = weights_from_density(sigma, deltas)
        (g_ref,) = torch.autograd.grad((w_ref[..., None] * rgb).sum(), sigma)
        samples = pack_edges(edges)
        sigma_p = sigma.detach().reshape(-1).requires_grad_(True)
        w, _, _ = weights_from_density_packed(sigma_p, samples)
        color = accumulate_along_rays_packed(w, samples.ray_indices, 16, rgb.reshape(-1, 3))
        (g,) = torch.autograd.grad(color.sum(), sigma_p)
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, g_ref.reshape(-1), atol=1e-6, rtol=1e-4)


def test_constant_density_closed_form():
    """sum(weights) = 1 - exp(-sigma (far - near)) for constant density."""
    samples = pack_edges(_random_edges(8, 100, seed=7))
    sigma = torch.full((len(samples),), 0.7)
    w, _, _ = weights_from_density_packed(sigma, samples)
    opacity = accumulate_along_rays_packed(w, samples.ray_indices, 8)
    torch.testing.assert_close(opacity, torch.full((8,), 1 - math.exp(-0.7 * 4.0)))


def test_prune_samples_bounds_colour_change():
    edges = _random_edges(64, 64, seed=8)
    sigma = _random_sigma((64, 64), seed=9).reshape(-1)
    rgb = torch.rand(64 * 64, 3)
    samples = pack_edges(edges)
    w, _, _ = weights_from_density_packed(sigma, samples)
    full = accumulate_along_rays_packed(w, samples.ray_indices, 64, rgb)
    eps = 1e-3
    keep = prune_mask(samples, sigma, early_stop_eps=eps, alpha_threshold=0.0)
    pruned = samples.select(keep)
    assert len(pruned) == int(keep.sum()) < len(samples)
    w_p, _, _ = weights_from_density_packed(sigma[keep], pruned)
    part = accumulate_along_rays_packed(w_p, pruned.ray_indices, 64, rgb[keep])
    assert (full - part).abs().max() <= eps


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="n_samples"):
        PackedSamples(torch.zeros(3), torch.zeros(4), torch.zeros(3, dtype=torch.int64), 1)
    with pytest.raises(ValueError, match="int64"):
        PackedSamples(torch.zeros(3), torch.zeros(3), torch.zeros(3, dtype=torch.int32), 1)
    samples = pack_edges(_random_edges(2, 4, seed=0))
    with pytest.raises(ValueError, match="sigma"):
        weights_from_density_packed(torch.zeros(7), samples)


def test_deferred_colour_matches_full_render_and_bounds_the_dropped_weight():
    torch.manual_seed(1)
    n_rays, n_samples = 16, 32
    rays = Rays(
        torch.tensor([0.0, 0.0, 4.0]).expand(n_rays, 3),
        torch.nn.functional.normalize(
            torch.randn(n_rays, 3) * 0.2 + torch.tensor([0, 0, -1.0]), dim=-1
        ),
    )
    samples = pack_edges(_random_edges(n_rays, n_samples, seed=3))
    background = torch.rand(n_rays, 3)
    layer = torch.nn.Linear(3, 4)

    def density(positions):
        return torch.nn.functional.softplus(4.0 * layer(positions)[:, 3])

    def color(positions, dirs):
        return torch.sigmoid(layer(positions)[:, :3] + dirs)

    def field(positions, dirs):
        return color(positions, dirs), density(positions)

    full = render_packed(field, rays, samples, background)
    every = render_packed_deferred(density, color, rays, samples, background, weight_threshold=-1)
    torch.testing.assert_close(every.rgb, full.rgb)
    torch.testing.assert_close(every.depth, full.depth)
    grads = torch.autograd.grad(every.rgb.sum(), list(layer.parameters()))
    grads_full = torch.autograd.grad(full.rgb.sum(), list(layer.parameters()))
    for g, g_ref in zip(grads, grads_full, strict=True):
        torch.testing.assert_close(g, g_ref)
    threshold = 1e-2
    culled = render_packed_deferred(
        density, color, rays, samples, background, weight_threshold=threshold
    )
    torch.testing.assert_close(culled.opacity, full.opacity)
    dropped = full.weights.detach() <= threshold
    bound = accumulate_along_rays_packed(
        full.weights.detach() * dropped, samples.ray_indices, n_rays
    )
    assert bool(((culled.rgb - full.rgb).abs().amax(-1) <= bound + 1e-6).all())
