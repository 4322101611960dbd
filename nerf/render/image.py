"""Rendering with a trained model: the one place that picks dense sampling or occupancy marching.

Training (:func:`nerf.train.state.train_step`), validation, evaluation and the benchmarks all
render through :func:`render_batch` (one batch of rays, with gradients when asked) or
:func:`render_image` (any number of rays, deterministic, chunked).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable

import torch

from nerf.cameras import Rays
from nerf.fields.protocol import RadianceField
from nerf.render.dense import (
    RenderOptions,
    RenderOutput,
    background_color,
    render_rays,
    render_rays_chunked,
)
from nerf.render.marching import OccupancyConfig, render_rays_occupancy
from nerf.render.occupancy import OccupancyGrid
from nerf.render.packed import PackedRenderOutput

__all__ = ["autocast", "density_fn", "render_batch", "render_image"]


def autocast(enabled: bool):
    """bfloat16 autocast on the CPU when ``enabled``, else a no-op context."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=torch.bfloat16)


def density_fn(field: RadianceField, bf16: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    """``positions (N, 3) -> sigma (N,)`` float32 of ``field`` (under autocast with ``bf16``)."""

    def density(positions: torch.Tensor) -> torch.Tensor:
        with autocast(bf16):
            return field.density(positions).float()

    return density


def render_batch(
    coarse: RadianceField,
    fine: RadianceField | None,
    rays: Rays,
    options: RenderOptions,
    *,
    bf16: bool = False,
    occupancy: OccupancyGrid | None = None,
    marching: OccupancyConfig | None = None,
    background: str | list[float] | torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> RenderOutput | PackedRenderOutput:
    """Renders one batch of rays: dense coarse + fine sampling, or marching ``occupancy``.

    Args:
        coarse, fine: the fields (``fine`` ``None``: the fine pass reuses ``coarse``).
        rays: ``(n_rays,)`` rays.
        options: samples per ray, near/far, background (``perturb`` jitters the samples).
        bf16: evaluate the fields under bfloat16 autocast (compositing stays float32).
        occupancy: march through this grid with the packed renderer (one field: ``coarse``).
        marching: how to march (deferred colour, its weight threshold); needed with
            ``occupancy``.
        background: overrides ``options.background``.
        generator: the randomness of jitter, marching offsets and random backgrounds; ``None``
            is deterministic.

    Returns:
        The renderer's output (``rgb (n_rays, 3)``, ``depth``, ``opacity``, the background used).
    """
    if occupancy is not None:
        if marching is None:
            raise ValueError("render_batch with an occupancy grid needs its marching options")
        deferred = marching.deferred_color and coarse.has_separable_color
        return render_rays_occupancy(
            coarse,
            rays,
            occupancy,
            options.near,
            options.far,
            density_fn=density_fn(coarse, bf16),
            color_fn=coarse.color if deferred else None,
            weight_threshold=marching.weight_threshold,
            background=options.background if background is None else background,
            generator=generator,
            autocast=(lambda: autocast(True)) if bf16 else None,
        )
    kwargs = {} if background is None else {"background": background}
    with autocast(bf16):
        return render_rays(coarse, rays, options, fine_field_fn=fine, generator=generator, **kwargs)


@torch.inference_mode()
def render_image(
    coarse: RadianceField,
    fine: RadianceField | None,
    rays: Rays,
    options: RenderOptions,
    *,
    background: str | list[float] = "white",
    chunk: int = 8192,
    bf16: bool = False,
    occupancy: OccupancyGrid | None = None,
    marching: OccupancyConfig | None = None,
) -> dict[str, torch.Tensor]:
    """Deterministic render (interval midpoints, no jitter) of rays of any shape ``(...)``.

    With an ``occupancy`` grid rays are marched through it with the packed renderer, as in
    training.

    Returns:
        ``{"rgb": (..., 3) in [0, 1], "depth": (...), "opacity": (...)}``.
    """
    options = dataclasses.replace(options, perturb=False)
    bg = background_color(background, 1)[0]

    def render(batch: Rays):
        return render_batch(
            coarse,
            fine,
            batch,
            options,
            bf16=bf16,
            occupancy=occupancy,
            marching=marching,
            background=bg,
        )

    out = render_rays_chunked(render, rays, chunk)
    out["rgb"] = out["rgb"].clamp(0.0, 1.0)
    return out
