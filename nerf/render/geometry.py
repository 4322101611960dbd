"""The geometry of a rendered image: depth, opacity, normals and the weight in free space.

:func:`render_image_geometry` renders rays exactly as :func:`nerf.render.image.render_image`
does (deterministic, dense or marched) and keeps, per ray, what the geometry metrics need:

* ``depth``: the expected ray distance ``sum_i w_i t_i / sum_i w_i`` (``t_i`` the interval
  midpoints), ``opacity = sum_i w_i``;
* ``normals``: rendered normals ``normalise(sum_i w_i n_i)``, ``n_i = -grad sigma / |grad sigma|``
  at the midpoint of interval ``i`` by central differences of step ``normal_step`` (six density
  evaluations per sample, with the field that renders the final pass), over the intervals of
  weight above :data:`NORMAL_MIN_WEIGHT`; zero where a ray has none. Weighting matters: a NeRF
  often learns a shell whose density peaks at the surface, so the gradient at the expected
  termination point alone (the peak) is mostly noise, while the weights sit on the shell's
  front, where the density rises;
* ``front_weight``: with a ground-truth first-surface distance ``d*`` per ray, the weight of
  the intervals whose midpoint lies in front of it by more than ``margin``,
  ``sum_{t_i < d* - margin} w_i``; ``d* = inf`` (no surface) puts every interval in front.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from nerf.cameras import Rays
from nerf.fields.protocol import RadianceField
from nerf.render.dense import RenderOptions, RenderOutput, background_color
from nerf.render.image import density_fn, render_batch
from nerf.render.marching import OccupancyConfig
from nerf.render.occupancy import OccupancyGrid

__all__ = ["NORMAL_MIN_WEIGHT", "default_normal_step", "density_normals", "render_image_geometry"]

NORMAL_MIN_WEIGHT = 1e-3
"""Intervals of rendering weight at or below this do not contribute to the rendered normals."""


NORMAL_POINTS_PER_QUERY = 1 << 14
"""Sample points whose normals are probed at once (six density queries each)."""


def density_normals(
    density: Callable[[torch.Tensor], torch.Tensor], positions: torch.Tensor, step: float
) -> torch.Tensor:
    """``-grad sigma / |grad sigma|`` at ``positions (N, 3)`` by central differences of ``step``.

    Args:
        density: ``positions (M, 3) -> sigma (M,)``.
        positions: ``(N, 3)`` points.
        step: the difference step (scene units).

    Returns:
        ``(N, 3)`` unit normals (zero where the gradient vanishes).
    """
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step}")
    n = positions.shape[0]
    offsets = step * torch.eye(3, dtype=positions.dtype, device=positions.device)
    probes = torch.cat([positions[:, None, :] + offsets, positions[:, None, :] - offsets], dim=1)
    sigma = density(probes.reshape(-1, 3)).float().reshape(n, 6)  # (N, 6): +x +y +z -x -y -z
    gradient = (sigma[:, :3] - sigma[:, 3:]) / (2.0 * step)  # (N, 3)
    return torch.nn.functional.normalize(-gradient, dim=-1, eps=1e-12)


def _per_sample(out, rays: Rays) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(t_mid (M,), weights (M,), ray_indices (M,))`` of one rendered chunk, packed."""
    if isinstance(out, RenderOutput):
        t_mid = 0.5 * (out.t_edges[:, 1:] + out.t_edges[:, :-1])  # (n, n_samples)
        ray_indices = torch.arange(len(rays))[:, None].expand_as(t_mid)
        return t_mid.reshape(-1), out.weights.reshape(-1), ray_indices.reshape(-1)
    samples = out.samples
    return samples.midpoints, out.weights, samples.ray_indices


def _rendered_normals(density, rays: Rays, t_mid, weights, ray_indices, step: float):
    """``(n_rays, 3)`` ``normalise(sum_i w_i n_i)`` over the samples of weight above
    :data:`NORMAL_MIN_WEIGHT` (zero for a ray without any)."""
    keep = (weights > NORMAL_MIN_WEIGHT).nonzero()[:, 0]
    total = torch.zeros(len(rays), 3)
    # A chunk of rays can hold millions of such samples, each probed six times: the field is
    # queried NORMAL_POINTS_PER_QUERY points at a time so its activations stay small.
    for part in keep.split(NORMAL_POINTS_PER_QUERY):
        rows = ray_indices[part]
        points = rays.origins[rows] + t_mid[part, None] * rays.directions[rows]
        normals = density_normals(density, points.float(), step)
        total.index_add_(0, rows, weights[part, None].float() * normals)
    return torch.nn.functional.normalize(total, dim=-1, eps=1e-12)


@torch.inference_mode()
def render_image_geometry(
    coarse: RadianceField,
    fine: RadianceField | None,
    rays: Rays,
    options: RenderOptions,
    *,
    normal_step: float,
    surface_distance: torch.Tensor | None = None,
    margin: float = 0.0,
    background: str | list[float] = "white",
    chunk: int = 8192,
    bf16: bool = False,
    occupancy: OccupancyGrid | None = None,
    marching: OccupancyConfig | None = None,
) -> dict[str, torch.Tensor]:
    """Deterministic render of rays ``(...)`` with their geometry (see the module docstring).

    Args:
        coarse, fine, options, background, chunk, bf16, occupancy, marching: as in
            :func:`nerf.render.image.render_image`.
        rays: rays of any shape ``(...)`` with unit directions.
        normal_step: central-difference step of the normals (scene units).
        surface_distance: ``(...)`` ground-truth first-surface distance per ray (``inf``: no
            surface), or ``None``: no ``front_weight``.
        margin: how far in front of ``surface_distance`` weight counts as in free space.

    Returns:
        ``{"rgb": (..., 3), "depth": (...), "opacity": (...), "normals": (..., 3)}`` plus, with
        ``surface_distance``, ``"front_weight": (...)`` and ``"weight": (...)`` (the sum of
        the rendered weights, equal to ``opacity``).
    """
    options = dataclasses.replace(options, perturb=False)
    bg = background_color(background, 1)[0]
    shape = rays.shape
    flat = rays.reshape(-1)
    last = density_fn(fine if fine is not None else coarse, bf16)
    surface = None
    if surface_distance is not None:
        if tuple(surface_distance.shape) != tuple(shape):
            raise ValueError(
                f"surface_distance {tuple(surface_distance.shape)} must match rays {tuple(shape)}"
            )
        surface = surface_distance.reshape(-1).to(torch.float32)
    keys = ["rgb", "depth", "opacity", "normals"] + (
        [] if surface is None else ["front_weight", "weight"]
    )
    parts: dict[str, list[torch.Tensor]] = {key: [] for key in keys}
    for start in range(0, len(flat), chunk):
        batch = flat[start : start + chunk]
        out = render_batch(
            coarse,
            fine,
            batch,
            options,
            bf16=bf16,
            occupancy=occupancy,
            marching=marching,
            background=bg,
        )
        opacity = out.opacity.float()
        t_mid, weights, ray_indices = _per_sample(out, batch)
        weights = weights.float()
        normals = _rendered_normals(last, batch, t_mid, weights, ray_indices, normal_step)
        parts["rgb"].append(out.rgb.float().clamp(0.0, 1.0))
        parts["depth"].append(out.depth.float())
        parts["opacity"].append(opacity)
        parts["normals"].append(normals)
        if surface is not None:
            # In free space: in front of the first surface by more than the margin.
            front = t_mid < (surface[start : start + chunk] - margin)[ray_indices]
            n = len(batch)
            parts["front_weight"].append(torch.zeros(n).index_add_(0, ray_indices, weights * front))
            parts["weight"].append(torch.zeros(n).index_add_(0, ray_indices, weights))
    result = {}
    for key, values in parts.items():
        tail = (3,) if key in ("rgb", "normals") else ()
        result[key] = torch.cat(values).reshape(*shape, *tail)
    return result


def default_normal_step(aabb) -> float:
    """The normals' difference step: 0.1 % of the scene box's diagonal (below a voxel of the
    grid fields, whose density is trilinear inside a cell; far above float32 rounding)."""
    box = torch.as_tensor(aabb, dtype=torch.float64).reshape(-1)
    return 1e-3 * float((box[3:] - box[:3]).norm())
