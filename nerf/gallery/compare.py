"""What the equal-time figures share: a render scored against a reference (one table row and its
relMSE map), the reference's own row, and the panels of renders, reference and error maps."""

from __future__ import annotations

from typing import Any

import torch

from nerf import reference as ref
from nerf.metrics import RELATIVE_MSE_EPSILON, relative_mse

from .display import heat_map, shared_maximum, tonemap
from .figure import Panel
from .lighting import render_numbers

__all__ = ["comparison_panels", "reference_numbers", "scored_numbers"]


def scored_numbers(
    label: str,
    result: ref.RenderResult,
    reference: ref.RenderResult,
    rounds: list[dict[str, Any]],
    **settings: Any,
) -> tuple[dict[str, Any], torch.Tensor]:
    """The table row of an equal-time render (spp summed over its ``rounds``, relMSE against
    ``reference``, relMSE x seconds) and its per-pixel relMSE map ``(H, W)``."""
    value, error_map = relative_mse(result.rgb, reference.rgb, return_map=True)
    row = render_numbers(label, result, spp=sum(r["spp"] for r in rounds), **settings)
    row["rounds_spp"] = "+".join(str(r["spp"]) for r in rounds)
    row["relmse"] = float(value)
    row["relmse_x_seconds"] = float(value) * row["seconds"]
    return row, error_map.mean(-1)


def reference_numbers(label: str, reference: ref.RenderResult, **settings: Any) -> dict[str, Any]:
    """The reference's row, with the relMSE its own variance adds to every measured one."""
    own = reference.rgb_error.square() / (reference.rgb.square() + RELATIVE_MSE_EPSILON)
    row = render_numbers(label, reference, **settings)
    row["relmse_own_variance"] = float(own.mean())
    return row


def comparison_panels(
    titles: dict[str, str],
    renders: dict[str, ref.RenderResult],
    rows: list[dict[str, Any]],
    maps: dict[str, torch.Tensor],
    reference: ref.RenderResult,
    reference_row: dict[str, Any],
    reference_title: str,
) -> list[Panel]:
    """Each render (``titles``: name -> caption start, in order), the reference, then each
    render's relMSE heat map on one shared colour scale."""
    top = shared_maximum(list(maps.values()))
    panels = [
        Panel(
            name,
            f"{title}: {row['spp']} spp in {row['seconds']:.1f} s, relMSE {row['relmse']:.4f}",
            tonemap(renders[name].rgb),
            row,
        )
        for (name, title), row in zip(titles.items(), rows, strict=True)
    ]
    panels.append(
        Panel(
            "reference",
            f"{reference_title}, its own relMSE {reference_row['relmse_own_variance']:.4f}",
            tonemap(reference.rgb),
            reference_row,
        )
    )
    panels += [
        Panel(
            f"{name}-error",
            f"{name}: relative squared error per pixel (black 0, yellow {top:.2g})",
            heat_map(maps[name], top),
            {"vmax": top},
        )
        for name in titles
    ]
    return panels
