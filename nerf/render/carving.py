"""Carving from alpha masks: the visual hull of the training views on a grid of cells.

A pixel's opacity is the opacity of the rays through its area, so a pixel with (next to) zero
alpha sees no density anywhere along its rays; a cell whose projection covers only such pixels
of some view holds no density. :func:`visual_hull` keeps the other cells (coarse to fine, with a
summed-area table per view); :func:`informative_pixels` marks the pixels whose rays can still
meet a kept cell -- the only ones whose rays carry gradient once the rest is carved.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from nerf.cameras import Intrinsics, project_points

__all__ = ["CELL_CORNERS", "cell_footprints", "informative_pixels", "unravel", "visual_hull"]

CELL_CORNERS = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
"""Offsets of the eight corners of a cell, ``(8, 3)``."""


def unravel(flat: torch.Tensor, res: int) -> torch.Tensor:
    """Cell (or vertex) coordinates ``(N, 3)`` of flat indices ``(i R + j) R + k``."""
    return torch.stack([flat // (res * res), (flat // res) % res, flat % res], dim=-1)


def cell_footprints(
    aabb: torch.Tensor,
    res: int,
    cells: torch.Tensor,
    intrinsics: Intrinsics,
    c2w: torch.Tensor,
    margin: int,
) -> tuple[torch.Tensor, ...]:
    """Pixel rectangles covering the projections of cells of a ``res^3`` grid over ``aabb``.

    A cell's projection lies in the rectangle around its eight projected corners (for a cell in
    front of the camera); the pixels meeting it are columns ``floor(u_min) .. floor(u_max)`` and
    rows ``floor(v_min) .. floor(v_max)``, widened by ``margin``.

    Returns:
        ``(u_lo, u_hi, v_lo, v_hi, z_min)``, each ``(N,)``: inclusive pixel bounds (floats, not
        clipped to the image) and the smallest corner depth (a cell with ``z_min <= 0`` reaches
        behind the camera and its rectangle means nothing).
    """
    cell_size = (aabb[3:] - aabb[:3]) / res
    corners = unravel(cells, res)[:, None, :] + CELL_CORNERS.to(cells.device)
    uv, z = project_points(aabb[:3] + corners.float() * cell_size, intrinsics, c2w)
    u_lo = torch.floor(uv[..., 0].amin(dim=1)) - margin
    u_hi = torch.floor(uv[..., 0].amax(dim=1)) + margin
    v_lo = torch.floor(uv[..., 1].amin(dim=1)) - margin
    v_hi = torch.floor(uv[..., 1].amax(dim=1)) + margin
    return u_lo, u_hi, v_lo, v_hi, z.amin(dim=1)


def visual_hull(
    aabb: torch.Tensor,
    res: int,
    alpha: torch.Tensor,
    c2w: torch.Tensor,
    intrinsics: Sequence[Intrinsics],
    mask_alpha: float,
    margin: int,
) -> torch.Tensor:
    """Flat indices of the cells of a ``res^3`` grid that no view sees as wholly transparent.

    Coarse to fine: a cell inside a carved cell of the half-resolution grid is carved too (its
    projection lies inside its parent's), so only the children of the parent grid's survivors
    are projected.
    """
    device = aabb.device
    offsets = CELL_CORNERS.to(device)
    if res % 2 == 0 and res >= 32:
        parents = visual_hull(aabb, res // 2, alpha, c2w, intrinsics, mask_alpha, margin)
        half = res // 2
        ijk = (2 * unravel(parents, half)[:, None, :] + offsets).reshape(-1, 3)
        remaining = (ijk[:, 0] * res + ijk[:, 1]) * res + ijk[:, 2]
    else:
        remaining = torch.arange(res**3, device=device)
    height, width = alpha.shape[1:]
    for view in range(alpha.shape[0]):
        if remaining.numel() == 0:
            break
        opaque = (alpha[view] > mask_alpha).to(torch.int32)
        # Summed-area table with a zero row and column in front: sat[i, j] = sum over rows < i
        # and columns < j.
        sat = F.pad(opaque.cumsum(0).cumsum(1), (1, 0, 1, 0))
        u_lo, u_hi, v_lo, v_hi, z_min = cell_footprints(
            aabb, res, remaining, intrinsics[view], c2w[view], margin
        )
        valid = (z_min > 1e-6) & (u_lo >= 0) & (v_lo >= 0)
        valid &= (u_hi <= width - 1) & (v_hi <= height - 1)
        # Inclusive pixel rectangle [u_lo, u_hi] x [v_lo, v_hi] (columns u, rows v).
        c0 = u_lo.clamp(0, width - 1).long()
        c1 = u_hi.clamp(0, width - 1).long() + 1
        r0 = v_lo.clamp(0, height - 1).long()
        r1 = v_hi.clamp(0, height - 1).long() + 1
        count = sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]
        remaining = remaining[~(valid & (count == 0))]
    return remaining


@torch.no_grad()
def informative_pixels(
    aabb: torch.Tensor,
    res: int,
    carved: torch.Tensor,
    height: int,
    width: int,
    c2w: torch.Tensor,
    intrinsics: Sequence[Intrinsics],
) -> torch.Tensor:
    """Pixels whose centre ray may pass through a cell that is not ``carved``, ``(n, H, W)``.

    Conservative: a cell's footprint is the rectangle around its projected corners widened by one
    pixel, and a cell with a corner behind a camera marks the whole image.

    Args:
        aabb: ``(6,)`` grid box; ``res``: cells per side; ``carved``: ``(res, res, res)`` bool.
        height, width: image size; ``c2w``: ``(n, 4, 4)`` poses; ``intrinsics``: one per view.
    """
    remaining = (~carved).reshape(-1).nonzero()[:, 0]
    device = aabb.device
    marked = torch.zeros(c2w.shape[0], height, width, dtype=torch.bool, device=device)
    if remaining.numel() == 0:
        return marked
    for view in range(c2w.shape[0]):
        u_lo, u_hi, v_lo, v_hi, z_min = cell_footprints(
            aabb, res, remaining, intrinsics[view], c2w[view], margin=1
        )
        if bool((z_min <= 1e-6).any()):
            marked[view] = True
            continue
        c0, c1 = u_lo.clamp(0, width).long(), (u_hi + 1).clamp(0, width).long()
        r0, r1 = v_lo.clamp(0, height).long(), (v_hi + 1).clamp(0, height).long()
        # Rectangles [r0, r1) x [c0, c1) through a 2-D difference array and two cumsums.
        diff = torch.zeros(height + 1, width + 1, dtype=torch.int32, device=device)
        ones = torch.ones_like(r0, dtype=torch.int32)
        for rows, cols, sign in ((r0, c0, 1), (r0, c1, -1), (r1, c0, -1), (r1, c1, 1)):
            diff.index_put_((rows, cols), sign * ones, accumulate=True)
        marked[view] = diff.cumsum(0).cumsum(1)[:height, :width] > 0
    return marked
