"""Rendering through an occupancy grid: rays marched through the occupied cells, then composited
by the packed renderer (all of a field's samples at once, or density first and colour only where
the weight shows).

:class:`OccupancyConfig` is the ``occupancy`` section of a training config: whether to march at
all, how, and the grid's own options (:class:`~nerf.render.occupancy.OccupancyOptions`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from nerf.cameras import Rays
from nerf.render.dense import FieldFn, background_color
from nerf.render.occupancy import DensityFn, OccupancyGrid, OccupancyOptions
from nerf.render.packed import PackedRenderOutput, render_packed, render_packed_deferred

__all__ = ["OccupancyConfig", "render_rays_occupancy"]


@dataclass
class OccupancyConfig:
    """Empty-space skipping: rays are marched only through the occupied cells of a grid that is
    kept up to date from the field's density during training. When enabled it replaces the
    coarse/fine sampling of ``render`` (only ``near``, ``far``, ``scene_aabb`` and
    ``background`` are used) and one field is trained."""

    enabled: bool = False
    """March rays through the occupancy grid with the packed renderer."""
    deferred_color: bool = True
    """Evaluate colour only at samples whose rendering weight is above ``weight_threshold``
    (density first, then colour where it matters); needs a field whose colour is separable
    (:attr:`~nerf.fields.protocol.RadianceField.has_separable_color`), else it is ignored."""
    weight_threshold: float = 1e-4
    """Weight below which a sample's colour is not evaluated (``deferred_color``)."""
    grid: OccupancyOptions = field(default_factory=OccupancyOptions)
    """The grid: resolution, marching steps, threshold, update schedule
    (:class:`OccupancyOptions`)."""

    def __post_init__(self) -> None:
        if not 0 <= self.weight_threshold < 1:
            raise ValueError(f"weight_threshold must be in [0, 1), got {self.weight_threshold}")


def render_rays_occupancy(
    field_fn: FieldFn,
    rays: Rays,
    grid: OccupancyGrid,
    near: torch.Tensor | float,
    far: torch.Tensor | float,
    *,
    density_fn: DensityFn | None = None,
    color_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    weight_threshold: float = 1e-4,
    background: str | list[float] | torch.Tensor = "white",
    generator: torch.Generator | None = None,
    autocast: Callable[[], object] | None = None,
) -> PackedRenderOutput:
    """Render rays through the occupied cells of ``grid`` with the packed renderer.

    Args:
        field_fn: ``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``.
        rays: ``(n_rays,)`` rays with unit directions.
        grid: the occupancy grid (its options carry the marching step and early termination).
        near, far: scalars or ``(n_rays,)``.
        density_fn: ``positions -> sigma`` for early termination (e.g. ``field.density``);
            ``None`` keeps every marched sample.
        color_fn: ``(positions (M, 3), directions (M, 3)) -> rgb (M, 3)`` (e.g. ``field.color``);
            with ``density_fn`` it selects :func:`nerf.render.packed.render_packed_deferred`:
            colour only at intervals of weight above ``weight_threshold``.
        weight_threshold: see ``color_fn``.
        background: as in :func:`nerf.render.dense.background_color`.
        generator: randomness of the marching offsets and of a random background; ``None`` is
            deterministic (evaluation).
        autocast: context-manager factory around field evaluations (e.g. bf16 autocast).

    Returns:
        A :class:`nerf.render.packed.PackedRenderOutput`; ``depth`` is ``far`` on empty rays.
    """
    bg = background_color(background, len(rays), generator=generator, dtype=rays.origins.dtype)
    samples = grid.sample(
        rays, near, far, density_fn=density_fn, generator=generator, autocast=autocast
    )
    if color_fn is not None and density_fn is not None:
        return render_packed_deferred(
            density_fn,
            color_fn,
            rays,
            samples,
            bg,
            weight_threshold=weight_threshold,
            far=far,
            autocast=autocast,
        )
    return render_packed(field_fn, rays, samples, bg, far=far, autocast=autocast)
