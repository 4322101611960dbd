"""Empty-space skipping: an occupancy grid kept up to date from the field, and ray marching.

The estimator follows the spirit of nerfacc's ``OccGridEstimator``. A grid of ``resolution^3``
cells over the scene box stores a running (decayed) maximum of the field's density; every
``update_every`` training steps it is refreshed at jittered points inside cells and at the cell
corners, all cells during warm-up and a random subset afterwards. A cell is *occupied* when the
density seen in it or at any corner of it, or of one of its 26 neighbours, exceeds the threshold

    sigma_min = -log(1 - alpha_threshold) / step_size,

the density whose interval of one marching step has opacity ``alpha_threshold``. Rays are then
marched with a constant step ``step_size = |aabb diagonal| / n_steps`` (one random offset per ray
from a ``torch.Generator``), and only intervals whose midpoint lies in an occupied cell are kept:
packed samples for :mod:`nerf.render.packed`.

Marching is vectorised and two-level: candidate intervals of ``coarse_steps`` fine steps are first
tested against a max-pooled, dilated copy of the grid that is conservative for every fine midpoint
inside them, and only the survivors are split into fine steps. The result is exactly the set of
fine intervals a one-level march would keep, at a fraction of the lookups.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from nerf.cameras import Intrinsics, Rays, ray_aabb_intersect
from nerf.render.carving import informative_pixels, unravel, visual_hull
from nerf.render.packed import (
    PackedSamples,
    prune_mask,
)
from nerf.render.shards import uniform

__all__ = [
    "OccupancyGrid",
    "OccupancyOptions",
]

DensityFn = Callable[[torch.Tensor], torch.Tensor]
"""Density of a field: ``positions (N, 3) -> sigma (N,)``."""


@dataclass
class OccupancyOptions:
    """The occupancy-grid estimator (the ``occupancy.grid`` section of a config)."""

    resolution: int = 128
    """Cells per side of the grid over the scene box."""
    n_steps: int = 1024
    """Marching steps along the box diagonal: ``step_size = |diagonal| / n_steps``."""
    alpha_threshold: float = 0.01
    """Opacity of one marching step below which a cell counts as empty."""
    update_every: int = 16
    """Training steps between grid updates."""
    first_update: int = 0
    """Training step of the first update (then every ``update_every``). Before it every cell is
    occupied; waiting a few dozen steps lets the field first carve out empty space, so the first
    update already culls most of the box."""
    warmup_steps: int = 256
    """Until this step every update visits every cell; afterwards a random subset."""
    update_fraction: float = 0.25
    """Fraction of the cells (and corners) visited per update after warm-up, plus as many
    currently occupied cells."""
    decay: float = 0.95
    """The stored density of a visited cell becomes ``max(decay * old, new)``."""
    early_stop_eps: float = 1e-4
    """Transmittance below which the rest of a ray is dropped (0 disables early termination)."""
    cull_alpha: float = 0.0
    """Samples whose opacity is at or below this are dropped after the density pass (< 0: never).
    Only used with ``early_stop_eps > 0`` (which runs the density pass)."""
    coarse_factor: int = 4
    """Cells per side of one cell of the coarse grid used by the first marching level."""
    chunk: int = 1 << 18
    """Points per density evaluation during updates."""
    mask_carving: bool = True
    """Before training, mark empty every cell whose whole projection into some training image is
    transparent (:meth:`OccupancyGrid.carve`): exact empty space from the alpha masks of a
    Blender-layout dataset (a transparent pixel's ray holds no density). Images without alpha
    carve nothing."""
    mask_alpha: float = 0.5 / 255.0
    """Pixels with opacity at or below this count as transparent for ``mask_carving`` (half an
    8-bit level: exactly transparent pixels only)."""
    mask_margin: int = 1
    """Pixels added on every side of a cell's projected footprint before it may be carved
    (reconstruction filters wider than a pixel, rounding of camera poses)."""

    def __post_init__(self) -> None:
        if self.resolution < 2 or self.n_steps < 1:
            raise ValueError(
                f"need resolution >= 2 and n_steps >= 1, got {self.resolution}, {self.n_steps}"
            )
        if not 0.0 < self.alpha_threshold < 1.0:
            raise ValueError(f"alpha_threshold must be in (0, 1), got {self.alpha_threshold}")
        if not 0.0 <= self.decay <= 1.0 or not 0.0 < self.update_fraction <= 1.0:
            raise ValueError(
                f"need decay in [0, 1] and update_fraction in (0, 1], got {self.decay}, "
                f"{self.update_fraction}"
            )
        if not 0.0 <= self.mask_alpha < 1.0 or self.mask_margin < 0:
            raise ValueError(
                f"need mask_alpha in [0, 1) and mask_margin >= 0, got {self.mask_alpha}, "
                f"{self.mask_margin}"
            )
        if self.update_every < 1 or self.coarse_factor < 1 or self.first_update < 0:
            raise ValueError(
                f"need update_every >= 1, coarse_factor >= 1 and first_update >= 0, got "
                f"{self.update_every}, {self.coarse_factor}, {self.first_update}"
            )


class OccupancyGrid(nn.Module):
    """Occupancy of ``resolution^3`` cells over an axis-aligned box, and ray marching through it.

    Buffers (saved with the model): ``cell_density (R, R, R)`` and ``corner_density
    (R + 1, R + 1, R + 1)``, decayed maxima of the density seen at jittered cell points and at
    cell corners, ``carved (R, R, R)`` bool, the cells known empty from the training images'
    alpha masks (:meth:`carve`), and ``occupied (R, R, R)`` bool. Before the first update every
    cell that is not carved is occupied, so marching then equals dense stratified sampling at
    ``step_size`` through the visual hull.

    Args:
        aabb: ``[xmin, ymin, zmin, xmax, ymax, zmax]`` scene box.
        options: grid and marching options.
    """

    def __init__(self, aabb, options: OccupancyOptions | None = None) -> None:
        super().__init__()
        self.options = options = options or OccupancyOptions()
        box = torch.as_tensor(aabb, dtype=torch.float32).reshape(-1)
        if box.shape != (6,) or not bool((box[3:] > box[:3]).all()):
            raise ValueError(f"aabb must be [xmin, ymin, zmin, xmax, ymax, zmax], got {aabb}")
        res = options.resolution
        self.register_buffer("aabb", box)
        self.register_buffer("cell_density", torch.zeros(res, res, res))
        self.register_buffer("corner_density", torch.zeros(res + 1, res + 1, res + 1))
        self.register_buffer("carved", torch.zeros(res, res, res, dtype=torch.bool))
        self.register_buffer("occupied", torch.ones(res, res, res, dtype=torch.bool))
        self.register_buffer("_coarse", torch.ones(1, 1, 1, dtype=torch.bool), persistent=False)
        self._refresh_coarse()

    # ------------------------------------------------------------------ geometry
    @property
    def resolution(self) -> int:
        return self.options.resolution

    @property
    def cell_size(self) -> torch.Tensor:
        """``(3,)`` edge lengths of one cell."""
        return (self.aabb[3:] - self.aabb[:3]) / self.resolution

    @property
    def step_size(self) -> float:
        """Marching step ``|diagonal| / n_steps`` (length)."""
        return float((self.aabb[3:] - self.aabb[:3]).norm()) / self.options.n_steps

    @property
    def density_threshold(self) -> float:
        """``-log(1 - alpha_threshold) / step_size``: the density of an empty cell's bound."""
        return -math.log1p(-self.options.alpha_threshold) / self.step_size

    @property
    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())

    def _cell_coordinates(self, positions: torch.Tensor) -> torch.Tensor:
        """Continuous grid coordinates in cells ``(N, 3)``: 0 at the box minimum."""
        return (positions - self.aabb[:3]) / self.cell_size

    def is_occupied(self, positions: torch.Tensor) -> torch.Tensor:
        """Whether each point ``(N, 3)`` lies in an occupied cell, ``(N,)`` bool (False outside)."""
        return self._lookup(self.occupied, positions, 1)

    def _lookup(self, grid: torch.Tensor, positions: torch.Tensor, factor: int) -> torch.Tensor:
        res = grid.shape[0]
        ijk = torch.floor(self._cell_coordinates(positions) / factor).long()
        inside = ((ijk >= 0) & (ijk < res)).all(dim=-1)
        ijk = ijk.clamp(0, res - 1)
        flat = (ijk[:, 0] * res + ijk[:, 1]) * res + ijk[:, 2]
        return grid.reshape(-1)[flat] & inside

    # ------------------------------------------------------------------ updates
    def should_update(self, step: int) -> bool:
        """True on the training steps at which :meth:`update` is due."""
        opts = self.options
        return step >= opts.first_update and (step - opts.first_update) % opts.update_every == 0

    @torch.no_grad()
    def update(
        self,
        density_fn: DensityFn,
        step: int,
        *,
        generator: torch.Generator | None = None,
    ) -> None:
        """Refresh the stored density from the field and recompute the occupancy.

        Before ``warmup_steps`` every cell that is not carved, and every corner of one, is
        visited; afterwards a random ``update_fraction`` of them plus as many currently
        occupied cells. A visited cell (or
        corner) stores ``max(decay * old, sigma)`` with ``sigma`` the density at a uniformly
        jittered point of the cell (at the corner itself).

        Args:
            density_fn: ``positions (N, 3) -> sigma (N,)``, called in no-grad mode in chunks.
            step: the training step (decides warm-up).
            generator: randomness of the jitter and of the subsets.
        """
        opts, res = self.options, self.resolution
        # Only cells the masks did not carve (and their corners) are probed: a carved cell is
        # empty whatever the field says.
        live_cells = (~self.carved).reshape(-1).nonzero()[:, 0]
        live = F.pad((~self.carved).float()[None, None], (1, 1, 1, 1, 1, 1))
        live_corners = F.max_pool3d(live, kernel_size=2, stride=1)[0, 0].reshape(-1)
        live_corners = live_corners.nonzero()[:, 0]
        if live_cells.numel() == 0:  # everything carved: nothing to learn about
            self._refresh_occupancy()
            return
        if step < opts.warmup_steps:
            cells, corners = live_cells, live_corners
        else:
            n_pick = max(1, int(opts.update_fraction * live_cells.numel()))
            pick = torch.randint(live_cells.numel(), (n_pick,), generator=generator)
            cells = live_cells[pick]
            occupied = self.occupied.reshape(-1).nonzero()[:, 0]
            if occupied.numel():
                pick = torch.randint(occupied.numel(), (n_pick,), generator=generator)
                cells = torch.cat([cells, occupied[pick]])
            n_pick_corners = max(1, int(opts.update_fraction * live_corners.numel()))
            pick = torch.randint(live_corners.numel(), (n_pick_corners,), generator=generator)
            corners = live_corners[pick]
        device = self.aabb.device
        cells, corners = cells.to(device), corners.to(device)
        jitter = torch.rand(cells.shape[0], 3, generator=generator, device=device)
        cell_points = self._index_to_point(cells, res, jitter)
        corner_points = self._index_to_point(corners, res + 1, None)
        cell_sigma = self._evaluate(density_fn, cell_points)
        corner_sigma = self._evaluate(density_fn, corner_points)
        _decayed_max_(self.cell_density.view(-1), cells, cell_sigma, opts.decay)
        _decayed_max_(self.corner_density.view(-1), corners, corner_sigma, opts.decay)
        self._refresh_occupancy()

    def _index_to_point(
        self, flat: torch.Tensor, res: int, jitter: torch.Tensor | None
    ) -> torch.Tensor:
        ijk = unravel(flat, res).float()
        if jitter is not None:
            ijk = ijk + jitter
        return self.aabb[:3] + ijk * self.cell_size

    def _evaluate(self, density_fn: DensityFn, points: torch.Tensor) -> torch.Tensor:
        chunk = self.options.chunk
        parts = [
            density_fn(points[i : i + chunk]).float().reshape(-1)
            for i in range(0, points.shape[0], chunk)
        ]
        return torch.cat(parts) if parts else points.new_zeros(0)

    def _refresh_occupancy(self) -> None:
        corner_max = F.max_pool3d(self.corner_density[None, None], kernel_size=2, stride=1)[0, 0]
        value = torch.maximum(self.cell_density, corner_max)  # (R, R, R)
        # As in nerfacc, never cull above the mean (of the cells not carved): early in training
        # densities are all small.
        candidates = value[~self.carved]
        mean = float(candidates.mean()) if candidates.numel() else 0.0
        threshold = min(self.density_threshold, mean)
        seen = (value > threshold).float()[None, None]
        dilated = F.max_pool3d(seen, kernel_size=3, stride=1, padding=1)[0, 0] > 0
        self.occupied = dilated & ~self.carved
        self._refresh_coarse()

    # ------------------------------------------------------------------ carving
    @torch.no_grad()
    def carve(
        self,
        alpha: torch.Tensor,
        c2w: torch.Tensor,
        intrinsics: Sequence[Intrinsics],
    ) -> float:
        """Mark empty the cells that some training image sees as wholly transparent.

        A pixel's opacity is the opacity of the rays through its area, so a pixel with
        ``alpha <= mask_alpha`` has (next to) no density anywhere along its rays. A cell whose
        projection -- bounded by the rectangle around its eight projected corners, widened by
        ``mask_margin`` pixels -- lies inside an image and covers only such pixels therefore
        holds no density: it is carved. Cells with a corner behind (or at) a camera, or projecting
        partly outside an image, are left to the other views. Carved cells stay empty through
        every update (the buffer is saved with the grid). Rectangle queries use a summed-area
        table of the opaque pixels, one view at a time.

        Args:
            alpha: ``(n_images, H, W)`` opacities in ``[0, 1]``.
            c2w: ``(n_images, 4, 4)`` camera-to-world poses (OpenGL convention).
            intrinsics: one pinhole camera per image.

        Returns:
            The fraction of cells carved.
        """
        opts, res = self.options, self.resolution
        if alpha.ndim != 3 or alpha.shape[0] != c2w.shape[0] or len(intrinsics) != c2w.shape[0]:
            raise ValueError(
                f"carve needs alpha (n, H, W), c2w (n, 4, 4) and n intrinsics, got "
                f"{tuple(alpha.shape)}, {tuple(c2w.shape)}, {len(intrinsics)}"
            )
        remaining = visual_hull(
            self.aabb, res, alpha, c2w, intrinsics, opts.mask_alpha, opts.mask_margin
        )
        carved = torch.ones(res**3, dtype=torch.bool, device=self.aabb.device)
        carved[remaining] = False
        carved = carved.reshape(res, res, res) | self.carved
        self.carved = carved
        self.occupied = self.occupied & ~carved
        self._refresh_coarse()
        return float(carved.float().mean())

    def _refresh_coarse(self) -> None:
        f = self.options.coarse_factor
        occ = self.occupied.float()[None, None]
        coarse = F.max_pool3d(occ, kernel_size=f, stride=f, ceil_mode=True)
        # Dilated by one coarse cell: conservative for every fine midpoint of a coarse interval.
        self._coarse = F.max_pool3d(coarse, kernel_size=3, stride=1, padding=1)[0, 0] > 0

    def _coarse_steps(self) -> int:
        """Fine steps per coarse interval: half its length fits in one coarse cell."""
        coarse_cell = float(self.cell_size.min()) * self.options.coarse_factor
        return max(1, math.floor(coarse_cell / self.step_size))

    @torch.no_grad()
    def informative_pixels(
        self, height: int, width: int, c2w: torch.Tensor, intrinsics: Sequence[Intrinsics]
    ) -> torch.Tensor:
        """Pixels whose centre ray may pass through a cell that is not carved, ``(n, H, W)`` bool.

        Every other pixel's ray crosses carved cells only: it gets no samples, renders the
        background, and -- its ground truth being transparent -- contributes exactly nothing to
        the loss, so a trainer may draw its rays from these pixels alone. Conservative: a cell's
        footprint is the rectangle around its projected corners widened by one pixel, and a cell
        with a corner behind a camera marks the whole image.
        """
        return informative_pixels(
            self.aabb, self.resolution, self.carved, height, width, c2w, intrinsics
        )

    # ------------------------------------------------------------------ marching
    @torch.no_grad()
    def march(
        self,
        rays: Rays,
        near: torch.Tensor | float,
        far: torch.Tensor | float,
        *,
        generator: torch.Generator | None = None,
    ) -> PackedSamples:
        """Constant-step intervals of each ray inside occupied cells, packed.

        Each ray is clipped to ``[near, far]`` and to the box, ``[t0, t1]``. Its interval edges
        are ``t0``, ``t0 + (k + u) step_size`` for ``k = 0, 1, ...`` below ``t1``, and ``t1``:
        they tile ``[t0, t1]``, the first and last intervals shortened. ``u`` is uniform in
        ``(0, 1]`` per ray with a generator, ``0.5`` without. Intervals whose midpoint is in an
        empty cell are dropped.

        Args:
            rays: ``(n_rays,)`` rays with unit directions.
            near, far: scalars or ``(n_rays,)`` distances.
            generator: randomness of the offsets; ``None`` is deterministic.

        Returns:
            The kept intervals, sorted by ray and distance.
        """
        if rays.origins.ndim != 2:
            raise ValueError(f"march takes flat rays (n_rays, 3), got {tuple(rays.origins.shape)}")
        n_rays, device = len(rays), rays.origins.device
        step = self.step_size
        t0, t1 = self._clip(rays, near, far)
        if generator is None:
            u = torch.full((n_rays,), 0.5, device=device)
        else:
            u = 1.0 - uniform(generator, n_rays, device=device)  # (0, 1]
        # Interior edges t0 + (k + u) step < t1 for k < m; m + 1 intervals per non-empty ray.
        length = (t1 - t0).clamp_min(0.0)
        m = torch.ceil(length / step - u).clamp_min(0).long()
        n_fine = torch.where(length > 0, m + 1, torch.zeros_like(m))  # (n_rays,)
        # Rays in cell units, so a lookup is floor(origin + t direction).
        origins = (rays.origins - self.aabb[:3]) / self.cell_size
        directions = rays.directions / self.cell_size

        # Level 1: coarse intervals of k fine steps, padded per ray (dense ops, no gathers).
        k = self._coarse_steps()
        n_coarse = torch.div(n_fine + k - 1, k, rounding_mode="floor")
        width = int(n_coarse.max()) if n_rays else 0
        coarse = torch.arange(width, device=device)[None, :]  # (1, width)
        lo = _fine_edge(t0[:, None], t1[:, None], u[:, None], coarse * k, step)
        hi = _fine_edge(t0[:, None], t1[:, None], u[:, None], coarse * k + k, step)
        mid = 0.5 * (lo + hi)  # (n_rays, width)
        cells = origins[:, None, :] + mid[..., None] * directions[:, None, :]
        keep = self._lookup_cells(self._coarse, cells, self.options.coarse_factor)
        keep &= coarse < n_coarse[:, None]
        ray_c, idx_c = keep.nonzero(as_tuple=True)

        # Level 2: the k fine intervals of each kept coarse interval.
        fine = idx_c[:, None] * k + torch.arange(k, device=device)  # (n_kept, k)
        t0_c, t1_c, u_c = t0[ray_c, None], t1[ray_c, None], u[ray_c, None]
        starts = _fine_edge(t0_c, t1_c, u_c, fine, step)
        ends = _fine_edge(t0_c, t1_c, u_c, fine + 1, step)
        mid = 0.5 * (starts + ends)
        cells = origins[ray_c, None, :] + mid[..., None] * directions[ray_c, None, :]
        keep = self._lookup_cells(self.occupied, cells, 1)
        keep &= (fine < n_fine[ray_c, None]) & (ends > starts)
        ray_f = ray_c[:, None].expand_as(fine)
        return PackedSamples(starts[keep], ends[keep], ray_f[keep], n_rays)

    def _lookup_cells(self, grid: torch.Tensor, cells: torch.Tensor, factor: int) -> torch.Tensor:
        """Occupancy at points given in cell units ``(..., 3)`` of a grid pooled by ``factor``.

        Points are inside the box up to rounding (rays are clipped to it), so indices are clamped.
        """
        res = grid.shape[0]
        ijk = torch.floor(cells * (1.0 / factor)).long().clamp_(0, res - 1)
        flat = (ijk[..., 0] * res + ijk[..., 1]) * res + ijk[..., 2]
        return grid.reshape(-1)[flat]

    def _clip(self, rays: Rays, near, far) -> tuple[torch.Tensor, torch.Tensor]:
        n_rays = len(rays)
        dtype = rays.origins.dtype
        near = torch.as_tensor(near, dtype=dtype).expand(n_rays)
        far = torch.as_tensor(far, dtype=dtype).expand(n_rays)
        t_in, t_out, hit = ray_aabb_intersect(rays, self.aabb[:3], self.aabb[3:])
        t0 = torch.maximum(near, t_in)
        t1 = torch.where(hit, torch.minimum(far, t_out), t0)
        return t0, t1

    def sample(
        self,
        rays: Rays,
        near: torch.Tensor | float,
        far: torch.Tensor | float,
        *,
        density_fn: DensityFn | None = None,
        generator: torch.Generator | None = None,
        autocast: Callable[[], object] | None = None,
    ) -> PackedSamples:
        """March, then (with ``density_fn`` and ``early_stop_eps > 0``) terminate rays early.

        The early-termination pass evaluates ``density_fn`` without gradients on all marched
        samples and drops those behind ``T < early_stop_eps`` (and with ``alpha <= cull_alpha``).
        """
        samples = self.march(rays, near, far, generator=generator)
        opts = self.options
        if density_fn is None or opts.early_stop_eps <= 0.0 or len(samples) == 0:
            return samples
        with torch.no_grad():
            positions = samples.positions(rays)
            if autocast is None:
                sigma = density_fn(positions)
            else:
                with autocast():
                    sigma = density_fn(positions)
            keep = prune_mask(
                samples,
                sigma.float().reshape(-1),
                early_stop_eps=opts.early_stop_eps,
                alpha_threshold=opts.cull_alpha,
            )
        return samples.select(keep)


def _fine_edge(
    t0: torch.Tensor, t1: torch.Tensor, u: torch.Tensor, j: torch.Tensor, step: float
) -> torch.Tensor:
    """Edge ``j`` of the fine intervals: ``t0`` for ``j = 0``, then ``t0 + (j - 1 + u) step``,
    clipped to ``t1``."""
    edge = t0 + (j.to(t0.dtype) - 1.0 + u) * step
    return torch.where(j == 0, t0, torch.minimum(edge, t1))


def _decayed_max_(
    store: torch.Tensor, index: torch.Tensor, value: torch.Tensor, decay: float
) -> None:
    """``store[index] = max(decay * store[index], value)``, duplicates in ``index`` resolved by max."""
    fresh = torch.full_like(store, -math.inf).scatter_reduce_(0, index, value, "amax")
    visited = torch.isfinite(fresh)
    store.copy_(torch.where(visited, torch.maximum(decay * store, fresh), store))
