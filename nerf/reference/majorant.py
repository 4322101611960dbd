"""Coarse majorant grids and exact free-flight marching through them (a 3D DDA).

A :class:`MajorantGrid` stores, per cell of a regular grid over a box, an upper bound ``mu`` of the
extinction ``sigma_t`` (the maximum over the cell and over the RGB channels) and a lower bound
``sigma_c`` (the minimum over the cell and channels, the *control* extinction of decomposition
tracking). Outside the box both are 0.

Piecewise-constant rates make free flights analytic: the optical depth ``tau(t) = int mu ds`` is
piecewise linear along a ray, so the distance at which it reaches an exponential variate ``-log u``
is found by walking the cells the ray crosses (:func:`march`). Each iteration of that walk
advances *every* unfinished ray by one cell, so the Python loop runs over cells, never over rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import native

__all__ = ["MajorantGrid", "cover_ranges", "ray_box", "reduce_ranges"]


def ray_box(
    origins: torch.Tensor, directions: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test: ``(t_in, t_out)`` of rays ``(N, 3)`` against a box (``t_in > t_out``: miss).

    Unlike :func:`nerf.cameras.ray_aabb_intersect`, ``t_in`` is not clamped at 0.
    """
    d = directions
    inv = 1.0 / torch.where(d.abs() < 1e-300, torch.full_like(d, 1e-300), d)
    t0 = (lo - origins) * inv
    t1 = (hi - origins) * inv
    return torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)


def cover_ranges(
    cell_lo: torch.Tensor,
    cell_hi: torch.Tensor,
    origin: float,
    spacing: float,
    n: int,
    kind: str = "cells",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index ranges ``[first, last]`` of a 1D grid that intersect the intervals
    ``[cell_lo, cell_hi]``.

    ``kind="cells"``: ``n`` cells ``[origin + i h, origin + (i + 1) h]``. ``kind="nodes"``: the
    ``n`` nodes ``origin + i h`` at the corners of the (trilinear) cells that the interval
    overlaps. Edges within rounding error of a grid line snap to it. Empty intersections return ``first > last``.
    """
    a = (cell_lo - origin) / spacing
    b = (cell_hi - origin) / spacing
    tol = 1e-7
    # Snap edges that coincide with grid lines up to rounding, so aligned grids stay tight.
    a = torch.where((a - a.round()).abs() < tol, a.round(), a)
    b = torch.where((b - b.round()).abs() < tol, b.round(), b)
    first = torch.floor(a).long()
    last = torch.ceil(b).long() - (1 if kind == "cells" else 0)
    top = n if kind == "cells" else n - 1
    empty = (b < -tol) | (a > top + tol)
    first, last = first.clamp(0, n - 1), last.clamp(0, n - 1)
    first = torch.where(empty, last + 1, first)
    return first, last


def reduce_ranges(
    values: torch.Tensor, ranges: list[tuple[torch.Tensor, torch.Tensor]], op: str
) -> torch.Tensor:
    """Max or min of ``values (A, B, C)`` over index boxes given per axis (separable).

    ``ranges[k] = (first, last)`` of shape ``(R_k,)``; returns ``(R_0, R_1, R_2)``. Empty ranges
    give 0 (no medium there). The loop is over output indices along one axis at a time.
    """
    out = values
    for axis, (first, last) in enumerate(ranges):
        moved = out.movedim(axis, 0)
        parts = []
        for i0, i1 in zip(first.tolist(), last.tolist(), strict=True):
            if i0 > i1:
                parts.append(torch.zeros_like(moved[0]))
            elif op == "max":
                parts.append(moved[i0 : i1 + 1].amax(0))
            else:
                parts.append(moved[i0 : i1 + 1].amin(0))
        out = torch.stack(parts, 0).movedim(0, axis)
    return out


@dataclass
class MarchResult:
    """Where a march stopped, for ``N`` rays.

    Attributes:
        t: ``(N,)`` distance where the optical depth reached ``tau`` (``inf`` if it did not).
        hit: ``(N,)`` whether it did before ``t_end``.
        cell: ``(N,)`` flat index of the cell holding the hit (undefined where ``~hit``).
        optical_depth: ``(N,)`` optical depth accumulated up to ``min(t, t_end)``.
    """

    t: torch.Tensor
    hit: torch.Tensor
    cell: torch.Tensor
    optical_depth: torch.Tensor


class MajorantGrid:
    """Per-cell bounds of ``sigma_t`` on a regular grid over ``[bbox_min, bbox_max]``.

    Args:
        bbox_min, bbox_max: ``(3,)`` corners of the box.
        majorant: ``(R0, R1, R2)`` upper bounds ``mu >= max_c sigma_t[c]`` over each cell.
        minorant: ``(R0, R1, R2)`` lower bounds ``sigma_c <= min_c sigma_t[c]`` (default 0).
    """

    def __init__(
        self,
        bbox_min: torch.Tensor,
        bbox_max: torch.Tensor,
        majorant: torch.Tensor,
        minorant: torch.Tensor | None = None,
    ) -> None:
        self.bbox_min = torch.as_tensor(bbox_min, dtype=torch.float64)
        self.bbox_max = torch.as_tensor(bbox_max, dtype=torch.float64)
        self.majorant = torch.as_tensor(majorant, dtype=torch.float64).clamp_min(0.0)
        if self.majorant.ndim != 3:
            raise ValueError(f"majorant must be (R0, R1, R2), got {tuple(self.majorant.shape)}")
        if minorant is None:
            minorant = torch.zeros_like(self.majorant)
        self.minorant = torch.minimum(
            torch.as_tensor(minorant, dtype=torch.float64).clamp_min(0.0), self.majorant
        )
        if self.minorant.shape != self.majorant.shape:
            raise ValueError("minorant and majorant grids differ in shape")
        if not bool((self.bbox_max > self.bbox_min).all()):
            raise ValueError(f"empty box {self.bbox_min.tolist()} .. {self.bbox_max.tolist()}")
        self.resolution = torch.tensor(self.majorant.shape)
        self.cell_size = (self.bbox_max - self.bbox_min) / self.resolution.to(torch.float64)
        self._eps = 1e-9 * float(self.cell_size.min())

    def __repr__(self) -> str:
        return (
            f"MajorantGrid(resolution={tuple(self.majorant.shape)}, "
            f"max={float(self.majorant.max()):.4g})"
        )

    @property
    def residual(self) -> torch.Tensor:
        """``mu - sigma_c`` per cell, the majorant of the residual of decomposition tracking."""
        return self.majorant - self.minorant

    def cell_of(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat cell index ``(N,)`` of ``points (N, 3)`` and whether they lie inside the box."""
        rel = (points - self.bbox_min) / self.cell_size
        inside = ((rel >= 0) & (rel <= self.resolution.to(rel.dtype))).all(-1)
        ijk = torch.minimum(rel.floor().long().clamp_min(0), self.resolution - 1)
        r1, r2 = int(self.resolution[1]), int(self.resolution[2])
        return (ijk[:, 0] * r1 + ijk[:, 1]) * r2 + ijk[:, 2], inside

    def lookup(self, points: torch.Tensor, which: str = "majorant") -> torch.Tensor:
        """Bound at ``points (N, 3)``: ``which`` is ``majorant``, ``minorant`` or ``residual``."""
        cell, inside = self.cell_of(points)
        values = getattr(self, which).reshape(-1)[cell]
        return torch.where(inside, values, torch.zeros_like(values))

    def march(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        t_start: torch.Tensor,
        t_end: torch.Tensor,
        tau: torch.Tensor,
        which: str = "majorant",
    ) -> MarchResult:
        """Find where the optical depth of the piecewise-constant rate reaches ``tau``.

        Solves ``int_{t_start}^{t} rate(o + s d) ds = tau`` for ``t`` by walking the cells along
        each ray (``rate`` is the grid named by ``which``). With ``tau = -log(1 - u)`` this samples
        the next event of a Poisson process of that rate exactly; with ``tau = inf`` it returns the
        optical depth of ``[t_start, t_end]``.

        Args:
            origins, directions: ``(N, 3)`` rays (unit directions, so ``t`` is distance).
            t_start, t_end: ``(N,)`` interval of the ray to march.
            tau: ``(N,)`` target optical depths.
            which: ``majorant``, ``minorant`` or ``residual``.
        """
        walked = native.march(self, origins, directions, t_start, t_end, tau, getattr(self, which))
        if walked is not None:
            return MarchResult(*walked)
        rate = getattr(self, which).reshape(-1)
        n = origins.shape[0]
        dtype = origins.dtype
        t_in, t_out = ray_box(origins, directions, self.bbox_min, self.bbox_max)
        t = torch.maximum(t_start, t_in)
        end = torch.minimum(t_end, t_out)
        t_hit = torch.full((n,), float("inf"), dtype=dtype)
        hit = torch.zeros(n, dtype=torch.bool)
        cell_hit = torch.zeros(n, dtype=torch.long)
        depth = torch.zeros(n, dtype=dtype)
        d_safe = torch.where(directions.abs() < 1e-300, 1e-300, directions)
        step = (directions > 0).long()
        parallel = directions.abs() < 1e-300
        res = self.resolution
        r1, r2 = int(res[1]), int(res[2])
        idx = torch.nonzero(t < end).squeeze(1)
        t_cur, end_cur, tau_cur = t[idx], end[idx], tau[idx]
        depth_cur = depth[idx]
        max_steps = 4 * int(res.sum()) + 16
        for _ in range(max_steps):
            if idx.numel() == 0:
                break
            o, d = origins[idx], d_safe[idx]
            rel = (o + (t_cur + self._eps)[:, None] * d - self.bbox_min) / self.cell_size
            ijk = torch.minimum(rel.floor().long().clamp_min(0), res - 1)
            boundary = (ijk + step[idx]).to(dtype) * self.cell_size + self.bbox_min
            # Axes the ray does not move along are never crossed (even when it lies on a face).
            t_axis = torch.where(parallel[idx], float("inf"), (boundary - o) / d)
            t_exit = t_axis.amin(-1)
            t_exit = torch.minimum(torch.maximum(t_exit, t_cur + self._eps), end_cur)
            flat = (ijk[:, 0] * r1 + ijk[:, 1]) * r2 + ijk[:, 2]
            m = rate[flat]
            segment = m * (t_exit - t_cur)
            reached = depth_cur + segment >= tau_cur
            # m > 0 wherever `reached` with a finite tau, so the division is safe there.
            t_reach = t_cur + (tau_cur - depth_cur) / torch.where(reached, m, 1.0)
            done_hit = reached & (t_reach <= end_cur)
            sel = idx[done_hit]
            t_hit[sel] = t_reach[done_hit]
            hit[sel] = True
            cell_hit[sel] = flat[done_hit]
            depth[sel] = tau_cur[done_hit]
            depth_cur = depth_cur + segment
            done_end = ~done_hit & (t_exit >= end_cur)
            depth[idx[done_end]] = depth_cur[done_end]
            keep = ~(done_hit | done_end)
            idx, t_cur, end_cur = idx[keep], t_exit[keep], end_cur[keep]
            tau_cur, depth_cur = tau_cur[keep], depth_cur[keep]
        else:
            if idx.numel() > 0:
                raise RuntimeError(
                    f"DDA did not finish after {max_steps} cells: t={t_cur[:3].tolist()}, "
                    f"end={end_cur[:3].tolist()}, o={origins[idx[:3]].tolist()}, "
                    f"d={directions[idx[:3]].tolist()}"
                )
        return MarchResult(t_hit, hit, cell_hit, depth)

    def optical_depth(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        t_start: torch.Tensor,
        t_end: torch.Tensor,
        which: str = "majorant",
    ) -> torch.Tensor:
        """``int rate ds`` over ``[t_start, t_end]`` of each ray, ``(N,)``."""
        tau = torch.full_like(t_start, float("inf"))
        return self.march(origins, directions, t_start, t_end, tau, which).optical_depth

    @staticmethod
    def combine(grids: list[MajorantGrid], resolution: int | tuple[int, int, int]) -> MajorantGrid:
        """One grid bounding the *sum* of several media, on the union of their boxes.

        Each output cell gets the sum over media of the media's maxima over the cells it overlaps;
        the minorant gets the sum of minima over media whose box contains the whole cell.
        """
        if not grids:
            raise ValueError("combine needs at least one grid")
        lo = torch.stack([g.bbox_min for g in grids]).amin(0)
        hi = torch.stack([g.bbox_max for g in grids]).amax(0)
        res = (resolution,) * 3 if isinstance(resolution, int) else tuple(resolution)
        size = (hi - lo) / torch.tensor(res, dtype=torch.float64)
        edges = [lo[a] + size[a] * torch.arange(res[a] + 1, dtype=torch.float64) for a in range(3)]
        majorant = torch.zeros(res, dtype=torch.float64)
        minorant = torch.zeros(res, dtype=torch.float64)
        for g in grids:
            ranges, contained = [], []
            for a in range(3):
                ranges.append(
                    cover_ranges(
                        edges[a][:-1],
                        edges[a][1:],
                        float(g.bbox_min[a]),
                        float(g.cell_size[a]),
                        int(g.resolution[a]),
                    )
                )
                # Strictly overlapping cells only (not ones that merely touch the box).
                overlap = (edges[a][1:] > g.bbox_min[a]) & (edges[a][:-1] < g.bbox_max[a])
                first, last = ranges[-1]
                ranges[-1] = (torch.where(overlap, first, last + 1), last)
                inside = (edges[a][:-1] >= g.bbox_min[a] - 1e-12) & (
                    edges[a][1:] <= g.bbox_max[a] + 1e-12
                )
                contained.append(inside)
            majorant += reduce_ranges(g.majorant, ranges, "max")
            full = contained[0][:, None, None] & contained[1][None, :, None]
            full = full & contained[2][None, None, :]
            minorant += torch.where(full, reduce_ranges(g.minorant, ranges, "min"), 0.0)
        return MajorantGrid(lo, hi, majorant, minorant)
