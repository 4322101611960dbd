"""One view of a dataset, rendered: a renderer callable over batches of rays, and the passes
of random points per pixel whose averages are the box-filtered pixel (:func:`render_view`).

The dataset writer (:mod:`nerf.scene.dataset`) renders every view through :func:`render_view`;
the Mitsuba backend (:mod:`nerf.scene.mitsuba`) renders its geometry pass through it too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from nerf.cameras import Intrinsics, Rays, pixel_rays

from .procedural import derive_seed
from .workers import map_chunks

__all__ = ["ALPHA_EPSILON", "RayRender", "RenderFn", "ViewImages", "render_view"]

ALPHA_EPSILON = 1e-4
"""Below this alpha a pixel counts as empty: colour 0, depth inf (it would be noise / alpha)."""


@dataclass
class RayRender:
    """What a renderer returns for a batch of rays.

    Attributes:
        rgb: ``(N, 3)`` linear radiance of the scene content only, premultiplied by alpha (the
            environment seen directly through the volume is not included).
        alpha: ``(N,)`` opacity ``1 - transmittance`` in ``[0, 1]``.
        distance: ``(N,)`` depth along the unit ray (scene units); ``inf`` where nothing is hit.
        normals: ``(N, 3)`` world-space normals of the first surface hit (0 if none), or None
            for scenes without surfaces.
        rgb_error: ``(N, 3)`` standard error of ``rgb`` (Monte Carlo renderers), or None.
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    distance: torch.Tensor
    normals: torch.Tensor | None = None
    rgb_error: torch.Tensor | None = None


RenderFn = Callable[..., RayRender]
"""``render_fn(rays (N,), seed) -> RayRender``: renders a flat batch of rays with a seed. Where
:func:`render_view` is given ``depth_samples``, it is also called as ``render_fn(rays, seed,
depth=mask)``, ``mask (N,)`` bool marking the rays whose ``distance`` is wanted; the others'
may be NaN (a renderer that can skip work for them does: the path tracer integrates only the
transmittance through media there)."""


@dataclass
class ViewImages:
    """The images of one view, all ``(H, W, ...)`` float32.

    Attributes:
        rgb: ``(H, W, 3)`` premultiplied linear radiance.
        alpha: ``(H, W)``.
        distance: ``(H, W)`` ray distance (inf where empty).
        depth_z: ``(H, W)`` z-depth (inf where empty).
        normals: ``(H, W, 3)`` or None.
        rgb_error: ``(H, W, 3)`` standard error of ``rgb``, or None.
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    distance: torch.Tensor
    depth_z: torch.Tensor
    normals: torch.Tensor | None
    rgb_error: torch.Tensor | None = None

    def straight_rgb(self) -> torch.Tensor:
        """``(H, W, 3)`` colour divided by alpha (0 where alpha is below ``ALPHA_EPSILON``)."""
        alpha = self.alpha[..., None]
        return torch.where(alpha > ALPHA_EPSILON, self.rgb / alpha.clamp_min(ALPHA_EPSILON), 0.0)


def _render_rays(
    render_fn: RenderFn, rays: Rays, seed: int, chunk_rays: int, depth: torch.Tensor | None = None
) -> RayRender:
    """All rays of a flat batch through ``render_fn`` in chunks (chunk ``i`` gets seed
    ``derive_seed(seed, "chunk", i)``), concatenated in float32; ``depth``: the rays whose
    distance is wanted (``None``: all, and ``render_fn`` is called without the keyword)."""

    def render_chunk(index: int) -> RayRender:
        rows = slice(index * chunk_rays, (index + 1) * chunk_rays)
        chunk, chunk_seed = rays[rows], derive_seed(seed, "chunk", index)
        if depth is None:
            out = render_fn(chunk, chunk_seed)
        else:
            out = render_fn(chunk, chunk_seed, depth=depth[rows])
        n = len(chunk)
        if out.rgb.shape != (n, 3) or out.alpha.shape != (n,) or out.distance.shape != (n,):
            raise ValueError(
                f"render_fn returned rgb {tuple(out.rgb.shape)}, alpha {tuple(out.alpha.shape)}, "
                f"distance {tuple(out.distance.shape)} for {n} rays"
            )
        return out

    parts: list[RayRender] = map_chunks(render_chunk, -(-len(rays) // chunk_rays))

    def cat(name: str) -> torch.Tensor | None:
        if getattr(parts[0], name) is None:
            return None
        return torch.cat([getattr(p, name) for p in parts]).to(torch.float32)

    alpha = cat("alpha").clamp(0.0, 1.0)
    return RayRender(cat("rgb"), alpha, cat("distance"), cat("normals"), cat("rgb_error"))


def render_view(
    render_fn: RenderFn,
    intrinsics: Intrinsics,
    c2w: torch.Tensor,
    seed: int,
    chunk_rays: int = 8192,
    pixel_samples: int = 1,
    depth_samples: int | None = None,
) -> ViewImages:
    """Renders one camera through ``render_fn`` in chunks of rays.

    With ``pixel_samples = 1`` every ray passes through its pixel's centre. With ``S > 1`` the
    view is rendered ``S`` times, each pixel's ray through a uniformly random point of the pixel
    (pass ``s`` draws its points from ``derive_seed(seed, "pixel", s)``), and the passes are
    averaged: the box-filtered pixel, the area average of the radiance that a camera pixel (and
    Blender's renderer) records, rather than a point sample that aliases edges and textures.
    Colour, alpha (so edges get fractional coverage) and normals are averaged over the passes;
    distance and z-depth over the passes that hit something, among those whose distance is
    wanted (see :data:`RenderFn`) or that ``render_fn`` computed anyway. The distance is wanted of
    every pass when ``depth_samples`` is ``None``; else of the first ``depth_samples`` and, after
    them, of each pass of a pixel that no pass of an earlier group has hit, so that a pixel with
    alpha has a depth (groups: the passes rendered in one call). The standard error then comes
    from the spread of the ``S`` passes (it includes the variation over the pixel); with one pass
    it is the integrator's own.

    Each chunk gets its own seed, so the image depends on nothing but ``seed``, ``chunk_rays``
    and ``pixel_samples``. z-depth is ``distance * <d, -z_cam>``.

    Returns:
        :class:`ViewImages` of the camera's size.
    """
    if pixel_samples < 1:
        raise ValueError(f"pixel_samples must be >= 1, got {pixel_samples}")
    if depth_samples is not None and depth_samples < 1:
        raise ValueError(f"depth_samples must be >= 1 or None, got {depth_samples}")
    height, width = intrinsics.height, intrinsics.width
    forward = -torch.as_tensor(c2w, dtype=torch.float32)[:3, 2]
    n = height * width
    if pixel_samples == 1:
        rays = pixel_rays(intrinsics, c2w).reshape(-1)
        out = _render_rays(render_fn, rays, seed, chunk_rays)
        hit = torch.isfinite(out.distance) & (out.alpha > ALPHA_EPSILON)
        cos_axis = rays.directions.to(torch.float32) @ forward
        rgb, alpha, normals, rgb_error = out.rgb, out.alpha, out.normals, out.rgb_error
        distance = torch.where(hit, out.distance, math.inf)
        depth_z = torch.where(hit, out.distance * cos_axis, math.inf)
    else:
        # Passes are rendered in groups of about ``max(chunk_rays, n)`` rays (few renderer
        # calls, bounded memory) and reduced into float64 running sums.
        group = max(1, max(chunk_rays, n) // n)
        sums = {k: torch.zeros(n, dtype=torch.float64) for k in ("alpha", "hits", "d", "z")}
        rgb_sum = torch.zeros(n, 3, dtype=torch.float64)
        rgb_sq = torch.zeros(n, 3, dtype=torch.float64)
        normal_sum = None
        for first in range(0, pixel_samples, group):
            indices = range(first, min(first + group, pixel_samples))
            offsets = torch.empty(len(indices), height, width, 2, dtype=torch.float64)
            for row, index in enumerate(indices):
                g = torch.Generator().manual_seed(derive_seed(seed, "pixel", index))
                torch.rand(height, width, 2, generator=g, dtype=torch.float64, out=offsets[row])
            rays = pixel_rays(intrinsics, c2w, offsets=offsets).reshape(-1)  # the passes in turn
            k = len(indices)
            wanted = None  # the rays whose distance is wanted, where not all are
            if depth_samples is not None and first + k > depth_samples:
                # The first depth_samples passes, and later ones of pixels no pass has hit yet.
                later = torch.arange(first, first + k) >= depth_samples
                wanted = (~later[:, None] | (sums["hits"] == 0)[None, :]).reshape(-1)
            pass_seed = derive_seed(seed, "passes", first)
            out = _render_rays(render_fn, rays, pass_seed, chunk_rays, wanted)
            value = out.rgb.double().reshape(k, n, 3)
            rgb_sum += value.sum(0)
            rgb_sq += value.square().sum(0)
            alpha_k = out.alpha.double().reshape(k, n)
            sums["alpha"] += alpha_k.sum(0)
            dist = out.distance.double().reshape(k, n)
            hit = torch.isfinite(dist) & (alpha_k > ALPHA_EPSILON)  # NaN: not computed
            cos_axis = (rays.directions.to(torch.float64) @ forward.double()).reshape(k, n)
            sums["hits"] += hit.sum(0)
            sums["d"] += torch.where(hit, dist, 0.0).sum(0)
            sums["z"] += torch.where(hit, dist * cos_axis, 0.0).sum(0)
            if out.normals is not None:
                part = out.normals.double().reshape(k, n, 3).sum(0)
                normal_sum = part if normal_sum is None else normal_sum + part
        s_count = float(pixel_samples)
        rgb = (rgb_sum / s_count).float()
        alpha = (sums["alpha"] / s_count).float()
        hits = sums["hits"]
        distance = torch.where(hits > 0, sums["d"] / hits.clamp_min(1), math.inf).float()
        depth_z = torch.where(hits > 0, sums["z"] / hits.clamp_min(1), math.inf).float()
        normals = None
        if normal_sum is not None:
            normals = torch.nn.functional.normalize(normal_sum, dim=-1).float()
        # Unbiased variance of one pass, over the S passes; the mean's is 1 / S of it.
        variance = (rgb_sq - rgb_sum.square() / s_count).clamp_min(0.0) / (s_count - 1.0)
        rgb_error = (variance / s_count).sqrt().float()
    rgb, alpha = rgb.reshape(height, width, 3), alpha.reshape(height, width)
    distance, depth_z = distance.reshape(height, width), depth_z.reshape(height, width)
    if normals is not None:
        normals = normals.reshape(height, width, 3)
    if rgb_error is not None:
        rgb_error = rgb_error.reshape(height, width, 3)
    empty = alpha <= ALPHA_EPSILON
    rgb = torch.where(empty[..., None], 0.0, rgb.clamp_min(0.0))
    distance = torch.where(empty | ~torch.isfinite(distance), math.inf, distance)
    depth_z = torch.where(empty | ~torch.isfinite(depth_z), math.inf, depth_z)
    if rgb_error is not None:
        rgb_error = torch.where(empty[..., None], 0.0, rgb_error)
    return ViewImages(rgb, alpha, distance, depth_z, normals, rgb_error)
