"""From linear radiance to what the gallery's PNGs show: tonemapped sRGB and error heat maps."""

from __future__ import annotations

import torch

from nerf.io import apply_colormap, linear_to_srgb

__all__ = ["heat_map", "luminance", "shared_maximum", "tonemap"]

_REC709 = (0.2126, 0.7152, 0.0722)


def tonemap(rgb: torch.Tensor, exposure: float = 0.0) -> torch.Tensor:
    """Display RGB of linear radiance: scaled by ``2^exposure``, clipped to ``[0, 1]`` and
    sRGB-encoded (IEC 61966-2-1), as a camera with that exposure records it.

    Args:
        rgb: ``(H, W, 3)`` linear radiance.
        exposure: stops of brightening (negative darkens).

    Returns:
        ``(H, W, 3)`` float32 in ``[0, 1]``.
    """
    scaled = (rgb.to(torch.float64) * 2.0**exposure).clamp(0.0, 1.0)
    return linear_to_srgb(scaled).to(torch.float32)


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    """Rec. 709 relative luminance ``(...)`` of linear ``rgb (..., 3)``."""
    return rgb @ torch.tensor(_REC709, dtype=rgb.dtype)


def shared_maximum(maps: list[torch.Tensor], quantile: float = 0.99) -> float:
    """One colour-scale top for several heat maps: the ``quantile`` of all their values pooled
    (a few fireflies then do not wash out the rest); at least the smallest positive float."""
    pooled = torch.cat([m.reshape(-1).to(torch.float64) for m in maps])
    top = float(torch.quantile(pooled, quantile)) if pooled.numel() else 0.0
    return max(top, 1e-12)


def heat_map(values: torch.Tensor, vmax: float) -> torch.Tensor:
    """``(H, W)`` non-negative values as an inferno heat map from 0 (black) to ``vmax`` (pale
    yellow): ``(H, W, 3)`` float32 in ``[0, 1]``."""
    return apply_colormap(values, "inferno", vmin=0.0, vmax=vmax)
