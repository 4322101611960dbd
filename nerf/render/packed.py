"""The volume renderer on packed samples: the intervals of all rays in one flat tensor.

After empty-space skipping every ray keeps a different number of intervals, so the samples of a
batch are stored *packed* (nerfacc's layout): ``t_starts, t_ends`` of shape ``(n_samples,)`` and
``ray_indices (n_samples,)`` telling which ray each interval belongs to, sorted by ray and, within a
ray, by distance. The quadrature is the one of :mod:`nerf.render.dense`,

    alpha_i = 1 - exp(-sigma_i delta_i),   T_i = exp(-sum_{j<i, same ray} sigma_j delta_j),
    w_i = T_i alpha_i,                       C_r = sum_{i in r} w_i c_i + T_r C_bg,

with the per-ray exclusive cumulative sum written as one cumulative sum over the flat tensor minus
its value where each ray begins. That global sum runs over every sample of the batch, so it is
taken in float64: the offsets subtracted are then exact to ~1e-16 of the batch's total optical
depth, and optical depths are capped (see :func:`exclusive_cumsum_packed`) so one opaque ray cannot
swamp the precision of the rays after it.

Everything is pure torch (``cumsum``, ``index_add``, ``repeat_interleave``); gradients flow to
``sigma`` and ``rgb`` through the same operations.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import torch

from nerf.cameras import Rays
from nerf.render.dense import FieldFn, composite_background

__all__ = [
    "PackedRenderOutput",
    "PackedSamples",
    "accumulate_along_rays_packed",
    "exclusive_cumsum_packed",
    "prune_mask",
    "ray_offsets",
    "render_packed",
    "render_packed_deferred",
    "transmittance_from_density_packed",
    "weights_from_density_packed",
]

_TAU_CAP = 110.0
"""Optical depth beyond which transmittance is exactly zero in float32 (``exp(-110) < 1e-45``).

Inside the cumulative sum a ray contributes at most twice this much: each interval's depth is
capped at it and the intervals after the ray's own running sum has passed it are dropped. Their
transmittance is zero either way (and so are their gradients); the cap only keeps the float64
running sum of the whole batch small, hence exact to ~1e-10 for every ray."""


@dataclass
class PackedSamples:
    """Intervals of many rays, packed into flat tensors sorted by ray then by distance.

    Attributes:
        t_starts: ``(n_samples,)`` interval starts (distance along the unit direction).
        t_ends: ``(n_samples,)`` interval ends, ``t_ends >= t_starts``.
        ray_indices: ``(n_samples,)`` int64 ray of each interval, non-decreasing.
        n_rays: number of rays of the batch (rays may own no interval at all).
    """

    t_starts: torch.Tensor
    t_ends: torch.Tensor
    ray_indices: torch.Tensor
    n_rays: int

    def __post_init__(self) -> None:
        shapes = {tuple(self.t_starts.shape), tuple(self.t_ends.shape)}
        shapes.add(tuple(self.ray_indices.shape))
        if len(shapes) != 1 or self.t_starts.ndim != 1:
            raise ValueError(
                f"t_starts, t_ends and ray_indices must all be (n_samples,), got "
                f"{tuple(self.t_starts.shape)}, {tuple(self.t_ends.shape)}, "
                f"{tuple(self.ray_indices.shape)}"
            )
        if self.ray_indices.dtype != torch.int64:
            raise ValueError(f"ray_indices must be int64, got {self.ray_indices.dtype}")

    def __len__(self) -> int:
        return self.t_starts.shape[0]

    @property
    def deltas(self) -> torch.Tensor:
        """``(n_samples,)`` interval lengths."""
        return self.t_ends - self.t_starts

    @property
    def midpoints(self) -> torch.Tensor:
        """``(n_samples,)`` interval midpoints, where the field is evaluated."""
        return 0.5 * (self.t_starts + self.t_ends)

    def select(self, keep: torch.Tensor) -> PackedSamples:
        """The samples where the boolean mask ``keep (n_samples,)`` is true (order kept)."""
        return PackedSamples(
            self.t_starts[keep], self.t_ends[keep], self.ray_indices[keep], self.n_rays
        )

    def positions(self, rays: Rays) -> torch.Tensor:
        """``(n_samples, 3)`` world positions of the interval midpoints."""
        ray_o = rays.origins[self.ray_indices]
        ray_d = rays.directions[self.ray_indices]
        return ray_o + self.midpoints[:, None] * ray_d


def ray_offsets(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Where each ray's samples begin in the packed tensors.

    Args:
        ray_indices: ``(n_samples,)`` int64, non-decreasing.
        n_rays: number of rays.

    Returns:
        ``(n_rays + 1,)`` int64 offsets: ray ``r`` owns ``[offsets[r], offsets[r + 1])``.
    """
    counts = torch.bincount(ray_indices, minlength=n_rays)
    offsets = torch.zeros(n_rays + 1, dtype=torch.int64, device=ray_indices.device)
    torch.cumsum(counts, dim=0, out=offsets[1:])
    return offsets


def exclusive_cumsum_packed(
    values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int
) -> torch.Tensor:
    """Per-ray exclusive cumulative sum of packed values, ``sum_{j<i, same ray} v_j``.

    One global cumulative sum in float64, minus its value at the first sample of each ray. It is
    meant for non-negative optical depths: sums are exact below ``110`` (where ``exp(-sum)``
    underflows to zero in float32) and stay at or above ``110`` beyond that point of a ray.

    Args:
        values: ``(n_samples,)`` non-negative values (optical depths), any float dtype.
        ray_indices: ``(n_samples,)`` int64, non-decreasing.
        n_rays: number of rays.

    Returns:
        ``(n_samples,)`` exclusive sums in the dtype of ``values``; zero at each ray's first sample.
    """
    if values.shape != ray_indices.shape or values.ndim != 1:
        raise ValueError(
            f"values {tuple(values.shape)} and ray_indices {tuple(ray_indices.shape)} must both "
            "be (n_samples,)"
        )
    if values.numel() == 0:
        return values.clone()
    capped = values.double().clamp_max(_TAU_CAP)
    offsets = ray_offsets(ray_indices, n_rays)
    # Rays without samples point past the end; their offset is never read.
    first = offsets[:-1].clamp_max(values.shape[0] - 1)
    with torch.no_grad():
        # A first, approximate pass finds where each ray becomes opaque ...
        rough = _segment_exclusive(capped, ray_indices, first)
    # ... and the exact pass leaves out everything behind that point.
    capped = torch.where(rough < _TAU_CAP, capped, torch.zeros_like(capped))
    return _segment_exclusive(capped, ray_indices, first).to(values.dtype)


def _segment_exclusive(
    values: torch.Tensor, ray_indices: torch.Tensor, first: torch.Tensor
) -> torch.Tensor:
    exclusive = torch.cumsum(values, dim=0) - values  # global exclusive sum
    return exclusive - exclusive[first][ray_indices]


def transmittance_from_density_packed(
    sigma: torch.Tensor, samples: PackedSamples
) -> tuple[torch.Tensor, torch.Tensor]:
    """Transmittance ``T_i`` up to each packed interval and through each whole ray.

    Args:
        sigma: ``(n_samples,)`` density (1/length) at the interval midpoints.
        samples: the packed intervals.

    Returns:
        ``(transmittance (n_samples,), final_transmittance (n_rays,))``; rays without samples
        have final transmittance 1.
    """
    _check_sigma(sigma, samples)
    tau = _optical_depth(sigma, samples)
    exclusive = exclusive_cumsum_packed(tau, samples.ray_indices, samples.n_rays)
    total = torch.zeros(samples.n_rays, dtype=tau.dtype, device=tau.device)
    total = total.index_add(0, samples.ray_indices, tau)
    return torch.exp(-exclusive), torch.exp(-total)


def weights_from_density_packed(
    sigma: torch.Tensor, samples: PackedSamples
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rendering weights ``w_i = T_i alpha_i`` of packed intervals.

    Args:
        sigma: ``(n_samples,)`` density at the interval midpoints.
        samples: the packed intervals.

    Returns:
        ``(weights, transmittance, alpha)``, each ``(n_samples,)``; equal to
        :func:`nerf.render.dense.weights_from_density` on the padded layout.
    """
    _check_sigma(sigma, samples)
    tau = _optical_depth(sigma, samples)
    transmittance = torch.exp(-exclusive_cumsum_packed(tau, samples.ray_indices, samples.n_rays))
    alpha = -torch.expm1(-tau)
    return transmittance * alpha, transmittance, alpha


def accumulate_along_rays_packed(
    weights: torch.Tensor,
    ray_indices: torch.Tensor,
    n_rays: int,
    values: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-ray weighted sum ``sum_{i in r} w_i v_i`` of packed samples (an ``index_add``).

    Args:
        weights: ``(n_samples,)``.
        ray_indices: ``(n_samples,)`` int64.
        n_rays: number of rays.
        values: ``(n_samples, C)`` or ``(n_samples,)``; ``None`` sums the weights (opacity).

    Returns:
        ``(n_rays, C)`` or ``(n_rays,)``; rays without samples get 0.
    """
    if weights.shape != ray_indices.shape:
        raise ValueError(
            f"weights {tuple(weights.shape)} and ray_indices {tuple(ray_indices.shape)} differ"
        )
    if values is None:
        src = weights
    elif values.shape == weights.shape:
        src = weights * values
    elif values.ndim == 2 and values.shape[0] == weights.shape[0]:
        src = weights[:, None] * values
    else:
        raise ValueError(
            f"values {tuple(values.shape)} do not match weights {tuple(weights.shape)}"
        )
    out = torch.zeros((n_rays, *src.shape[1:]), dtype=src.dtype, device=src.device)
    return out.index_add(0, ray_indices, src)


def prune_mask(
    samples: PackedSamples,
    sigma: torch.Tensor,
    *,
    early_stop_eps: float = 1e-4,
    alpha_threshold: float = 0.0,
) -> torch.Tensor:
    """Which samples survive early ray termination and low-opacity culling.

    Keeps interval ``i`` when ``T_i >= early_stop_eps`` (the ray is not yet opaque) and
    ``alpha_i > alpha_threshold``. Dropping the samples with ``T_i < eps`` changes each rendered
    colour by less than ``eps``: their weights sum to at most ``T_i``. Dropping the others changes
    it by at most their summed opacity.

    Args:
        samples: the candidate intervals.
        sigma: ``(n_samples,)`` density at the candidates' midpoints (no gradient needed).
        early_stop_eps: transmittance below which the rest of a ray is dropped (0: never).
        alpha_threshold: intervals with opacity at or below this are dropped (``< 0``: never).

    Returns:
        ``(n_samples,)`` boolean mask of the samples to keep.
    """
    _check_sigma(sigma, samples)
    with torch.no_grad():
        _, transmittance, alpha = weights_from_density_packed(sigma.detach().float(), samples)
        keep = transmittance >= early_stop_eps
        if alpha_threshold >= 0.0:
            keep &= alpha > alpha_threshold
    return keep


@dataclass
class PackedRenderOutput:
    """What the packed renderer returns for ``n_rays`` rays.

    Attributes:
        rgb: ``(n_rays, 3)`` colour composited over the background.
        depth: ``(n_rays,)`` expected termination distance (the ray's far end where it is empty).
        opacity: ``(n_rays,)`` accumulated opacity ``sum_i w_i``.
        weights: ``(n_samples,)`` packed rendering weights.
        samples: the packed intervals that were evaluated.
        background: ``(n_rays, 3)``.
        coarse: always ``None``: marching renders one pass (the same attribute as
            :class:`nerf.render.dense.RenderOutput`'s, so losses treat both alike).
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor
    samples: PackedSamples
    background: torch.Tensor
    coarse: None = None


def render_packed(
    field_fn: FieldFn,
    rays: Rays,
    samples: PackedSamples,
    background: torch.Tensor,
    *,
    far: torch.Tensor | float | None = None,
    autocast: Callable[[], object] | None = None,
) -> PackedRenderOutput:
    """Evaluate a field at packed interval midpoints and composite per ray.

    The packed counterpart of :func:`nerf.render.dense.render_from_samples`: on the same
    intervals the two agree to rounding (float32), values and gradients.

    Args:
        field_fn: ``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``.
        rays: ``(n_rays,)`` rays.
        samples: packed intervals of those rays.
        background: ``(n_rays, 3)`` background radiance.
        far: depth reported for rays with no opacity (scalar or ``(n_rays,)``); default: the end
            of each ray's last interval, or 0 for rays without intervals.
        autocast: optional context-manager factory wrapped around the field call (e.g. bf16
            autocast); compositing always runs in float32.
    """
    if len(rays) != samples.n_rays:
        raise ValueError(f"{len(rays)} rays but samples are for {samples.n_rays} rays")
    if background.shape != (samples.n_rays, 3):
        raise ValueError(f"background must be ({samples.n_rays}, 3), got {tuple(background.shape)}")
    positions = samples.positions(rays)  # (n_samples, 3)
    directions = rays.directions[samples.ray_indices]  # (n_samples, 3)
    if autocast is None:
        rgb, sigma = field_fn(positions, directions)
    else:
        with autocast():
            rgb, sigma = field_fn(positions, directions)
    rgb, sigma = rgb.float(), sigma.float().reshape(-1)
    weights, _, _ = weights_from_density_packed(sigma, samples)
    n_rays, idx = samples.n_rays, samples.ray_indices
    premultiplied = accumulate_along_rays_packed(weights, idx, n_rays, rgb)
    return _composite(samples, weights, premultiplied, background, far)


def render_packed_deferred(
    density_fn: Callable[[torch.Tensor], torch.Tensor],
    color_fn: FieldFn | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    rays: Rays,
    samples: PackedSamples,
    background: torch.Tensor,
    *,
    weight_threshold: float = 1e-4,
    far: torch.Tensor | float | None = None,
    autocast: Callable[[], object] | None = None,
) -> PackedRenderOutput:
    """:func:`render_packed` with the colour evaluated only where it can matter (DVGO's
    ``fast_color_thres``).

    The density is evaluated (with gradients) at every interval and gives the weights; the colour
    only at the intervals whose weight exceeds ``weight_threshold``. Opacity and depth use all
    weights; the colour of a ray misses ``sum`` of its dropped weights times their colours, at most
    ``weight_threshold`` per dropped interval (and in practice far less: the dropped intervals are
    those in front of or behind the surface, where ``T`` or ``alpha`` is tiny). Where the colour
    costs more than the density (an MLP decoder over a voxel grid), this is the big saving: rays
    through ~100 marched intervals keep a handful.

    Args:
        density_fn: ``positions (N, 3) -> sigma (N,)``.
        color_fn: ``(positions (M, 3), directions (M, 3)) -> rgb (M, 3)``.
        rays, samples, background, far, autocast: as in :func:`render_packed`.
        weight_threshold: intervals of weight at or below this get no colour (0 keeps every
            interval of non-zero weight; ``< 0`` keeps all, equal to :func:`render_packed`).

    Returns:
        A :class:`PackedRenderOutput` (``weights`` over all intervals).
    """
    if len(rays) != samples.n_rays:
        raise ValueError(f"{len(rays)} rays but samples are for {samples.n_rays} rays")
    if background.shape != (samples.n_rays, 3):
        raise ValueError(f"background must be ({samples.n_rays}, 3), got {tuple(background.shape)}")
    positions = samples.positions(rays)  # (n_samples, 3)
    context = autocast if autocast is not None else contextlib.nullcontext
    with context():
        sigma = density_fn(positions)
    weights, _, _ = weights_from_density_packed(sigma.float().reshape(-1), samples)
    n_rays, idx = samples.n_rays, samples.ray_indices
    if weight_threshold < 0.0:
        keep = None
    else:
        keep = (weights.detach() > weight_threshold).nonzero()[:, 0]  # (n_kept,)
    if keep is None:
        kept_weights, kept_idx, kept_pos = weights, idx, positions
    else:
        kept_weights, kept_idx, kept_pos = weights[keep], idx[keep], positions[keep]
    with context():
        rgb = color_fn(kept_pos, rays.directions[kept_idx])
    if isinstance(rgb, tuple):  # a full field (rgb, sigma): take the colour
        rgb = rgb[0]
    premultiplied = accumulate_along_rays_packed(kept_weights, kept_idx, n_rays, rgb.float())
    return _composite(samples, weights, premultiplied, background, far)


def _composite(
    samples: PackedSamples,
    weights: torch.Tensor,
    premultiplied: torch.Tensor,
    background: torch.Tensor,
    far: torch.Tensor | float | None,
) -> PackedRenderOutput:
    """Opacity, background and depth from all weights and the accumulated colour."""
    n_rays, idx = samples.n_rays, samples.ray_indices
    opacity = accumulate_along_rays_packed(weights, idx, n_rays)
    color = composite_background(premultiplied, opacity, background)
    depth_sum = accumulate_along_rays_packed(weights, idx, n_rays, samples.midpoints)
    if far is None:
        far_t = torch.zeros(n_rays, dtype=depth_sum.dtype, device=depth_sum.device)
        far_t = far_t.scatter_reduce(0, idx, samples.t_ends.to(depth_sum.dtype), "amax")
    else:
        far_t = torch.as_tensor(far, dtype=depth_sum.dtype).expand(n_rays)
    depth = torch.where(opacity > 1e-6, depth_sum / opacity.clamp_min(1e-6), far_t)
    return PackedRenderOutput(color, depth, opacity, weights, samples, background)


def _optical_depth(sigma: torch.Tensor, samples: PackedSamples) -> torch.Tensor:
    return sigma.clamp_min(0.0) * samples.deltas.clamp_min(0.0)


def _check_sigma(sigma: torch.Tensor, samples: PackedSamples) -> None:
    if sigma.shape != (len(samples),):
        raise ValueError(f"sigma must be ({len(samples)},), got {tuple(sigma.shape)}")
