"""Viewing aids: colour maps (matplotlib's) for depth and error heat maps, and image grids."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from nerf.io.images import as_float_tensor

__all__ = ["COLORMAPS", "apply_colormap", "finite_for_display", "image_grid"]

COLORMAPS = ("turbo", "inferno", "viridis", "magma")
"""Colour maps :func:`apply_colormap` takes: turbo for depth, inferno for errors (luminance rises
monotonically), viridis and magma as perceptually uniform alternatives."""


def apply_colormap(
    x: torch.Tensor | np.ndarray,
    name: str = "turbo",
    *,
    normalize: bool = True,
    vmin: float | None = None,
    vmax: float | None = None,
) -> torch.Tensor:
    """Maps scalars (depth, error) to colours with one of matplotlib's :data:`COLORMAPS`.

    With ``normalize``, ``u = (x - vmin) / (vmax - vmin)``, where a missing bound is the min/max
    of the finite values of ``x``; without it ``u = x``. Then ``u`` is clipped to ``[0, 1]``.
    Non-finite values (e.g. depth at empty pixels) are drawn black and ignored by the range.

    Args:
        x: ``(...)`` scalars, e.g. ``(H, W)``.
        name: ``"turbo"`` (rainbow-like, for depth) or ``"inferno"`` (luminance increases
            monotonically: for errors).
        normalize: rescale ``[vmin, vmax]`` to ``[0, 1]``; if False, ``x`` is already in
            ``[0, 1]`` and ``vmin``/``vmax`` must be None.
        vmin, vmax: explicit range (only with ``normalize``), e.g. ``0`` and a fixed maximum
            error to make heat maps of several images comparable.

    Returns:
        ``(..., 3)`` float32 RGB in ``[0, 1]`` (display-referred; not to be linearised).

    Raises:
        ValueError: unknown map name, or ``vmin``/``vmax`` given with ``normalize=False``, or
            ``vmax < vmin``.
    """
    if name not in COLORMAPS:
        raise ValueError(f"unknown colormap {name!r}; expected one of {sorted(COLORMAPS)}")
    if not normalize and (vmin is not None or vmax is not None):
        raise ValueError("vmin/vmax need normalize=True")
    values, _ = as_float_tensor(x)
    values = values.detach().to(torch.float64)
    finite = torch.isfinite(values)
    if normalize:
        lo = vmin if vmin is not None else (values[finite].min().item() if finite.any() else 0.0)
        hi = vmax if vmax is not None else (values[finite].max().item() if finite.any() else 1.0)
        if hi < lo:
            raise ValueError(f"vmax={hi} is below vmin={lo}")
        # A constant field (hi == lo) maps to the low end rather than dividing by zero.
        u = (values - lo) / (hi - lo) if hi > lo else torch.zeros_like(values)
    else:
        u = values
    u = torch.where(finite, u, torch.zeros_like(u)).clamp(0.0, 1.0)
    import matplotlib  # here: 0.2 s of every command's start-up, for the commands that draw

    # matplotlib's colour maps are 256-entry tables; a 0-d input would come back as a tuple.
    rgba = matplotlib.colormaps[name](u.reshape(-1).numpy())  # (n, 4) float64
    rgb = torch.from_numpy(np.ascontiguousarray(rgba[:, :3])).reshape(*u.shape, 3)
    rgb = torch.where(finite.unsqueeze(-1), rgb, torch.zeros_like(rgb))
    return rgb.to(torch.float32)


def image_grid(
    images: Sequence[torch.Tensor] | torch.Tensor,
    ncols: int,
    pad: int = 2,
    pad_value: float = 1.0,
) -> torch.Tensor:
    """Tiles equally sized images row by row into one image, with ``pad`` pixels between cells.

    Image ``i`` goes to row ``i // ncols`` and column ``i % ncols``; its top-left pixel lands at
    ``(pad + row * (H + pad), pad + col * (W + pad))``. The border is padded too, and cells after
    the last image are filled with ``pad_value``. ``ncols`` larger than the number of images is
    reduced to it.

    Args:
        images: ``N`` tensors ``(H, W, C)`` (or one ``(N, H, W, C)`` tensor), same shape each.
        ncols: number of columns, >= 1.
        pad: padding in pixels, >= 0.
        pad_value: value of the padding (1.0 is white).

    Returns:
        ``(pad + rows * (H + pad), pad + cols * (W + pad), C)`` tensor, ``rows = ceil(N / cols)``,
        with the dtype of the images.

    Raises:
        ValueError: no images, differing shapes, images not ``(H, W, C)``, ``ncols < 1`` or
            ``pad < 0``.
    """
    tiles = [torch.as_tensor(image) for image in images]
    if not tiles:
        raise ValueError("image_grid needs at least one image")
    if ncols < 1 or pad < 0:
        raise ValueError(f"need ncols >= 1 and pad >= 0, got ncols={ncols}, pad={pad}")
    shape = tiles[0].shape
    for index, tile in enumerate(tiles):
        if tile.ndim != 3 or tile.shape != shape:
            raise ValueError(
                f"images must all be (H, W, C) of one shape: image 0 is {tuple(shape)}, "
                f"image {index} is {tuple(tile.shape)}"
            )
    height, width, n_channels = shape
    cols = min(ncols, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    grid = torch.full(
        (pad + rows * (height + pad), pad + cols * (width + pad), n_channels),
        pad_value,
        dtype=tiles[0].dtype,
        device=tiles[0].device,
    )
    for index, tile in enumerate(tiles):
        top = pad + (index // cols) * (height + pad)
        left = pad + (index % cols) * (width + pad)
        grid[top : top + height, left : left + width] = tile
    return grid


def finite_for_display(image: torch.Tensor) -> tuple[torch.Tensor, int]:
    """``image`` with NaN and -inf as 0 and +inf as 1 (what an image file can hold), and how
    many values were replaced (a diverged model's render still gets written and scored)."""
    bad = int((~image.isfinite()).sum())
    if not bad:
        return image, 0
    return torch.nan_to_num(image, nan=0.0, posinf=1.0, neginf=0.0), bad
