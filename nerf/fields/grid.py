"""An explicit voxel-grid radiance field for fast training on the CPU (DVGO-style).

Two dense grids over the scene box, stored channels-last as tables of ``R^3`` vertices:

* a density grid ``(R^3, 1)`` of raw (pre-activation) values, trilinearly interpolated and then
  activated, ``sigma = softplus(raw + shift)`` ("post-activation" interpolation, which can
  represent a surface sharper than one voxel);
* a feature grid ``(R^3, n_features)``, interpolated and decoded with the view direction by a
  tiny MLP into ``rgb``.

Interpolation is one ``F.embedding_bag`` over the eight corners with the trilinear weights as
per-sample weights, and its backward one ``index_add_``: the eight corner indices and weights are
computed once for both grids, and a multi-channel lookup reads each corner's feature row in one
gather. ``F.grid_sample`` was slower for multi-channel grids and only on par for a single one, so
it is not used.

Coarse-to-fine: the grids start at ``initial_resolution`` and are upsampled (trilinearly, in
place of the parameters) at the steps of ``upsample_steps`` up to ``resolution``; the optimiser
must then be rebuilt (:meth:`GridField.maybe_upsample` says when). Regularisers:
:func:`total_variation` of a grid and :func:`cauchy_sparsity` of densities.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.encoding import PositionalEncoding
from nerf.fields.protocol import FieldBase
from nerf.fields.sparse import accumulate_rows_, is_row_sparse, mark_row_sparse, weighted_rows

__all__ = [
    "GridField",
    "GridFieldOptions",
    "cauchy_sparsity",
    "total_variation",
    "trilinear_corners",
    "trilinear_interpolate",
]


@dataclass
class GridFieldOptions:
    """The voxel-grid field (the ``field.grid`` section of a config when ``field.kind = grid``)."""

    aabb: list[float] = field(default_factory=lambda: [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    """Scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` covered by the grids; zero density
    outside."""
    resolution: int = 128
    """Final vertices per side of both grids."""
    initial_resolution: int = 64
    """Vertices per side at the start of training."""
    upsample_steps: list[int] = field(default_factory=lambda: [300, 600])
    """Training steps at which the grids grow; resolutions are spaced geometrically from
    ``initial_resolution`` to ``resolution`` over these steps."""
    upsample_progress: list[float] | None = None
    """Alternative schedule in fractions of the training budget (e.g. ``[0.15, 0.4]``), used by
    trainers that pass ``progress`` to :meth:`GridField.maybe_upsample`; replaces
    ``upsample_steps`` then. A time budget gives an unknown step count, so a step schedule would
    fire too late (or never) on a slow machine."""
    density_activation: str = "softplus"
    """``softplus`` (DVGO) or ``exp`` (instant-ngp's, clamped): ``exp`` grows a density by the
    same factor per optimiser step at every scale, so surfaces become opaque in tens of steps
    rather than hundreds (the budget of a one-minute run)."""
    n_features: int = 12
    """Channels of the feature grid decoded into colour."""
    view_dependent: bool = True
    """Colour depends on the view direction (through the MLP); otherwise only on features."""
    direction_frequencies: int = 2
    """Octaves of the view-direction encoding fed to the colour MLP."""
    mlp_width: int = 64
    """Hidden width of the colour MLP."""
    mlp_depth: int = 2
    """Hidden layers of the colour MLP."""
    initial_alpha: float = 1e-4
    """Opacity of one ``initial_step`` interval at initialisation (sets the softplus shift)."""
    initial_step: float = 0.01
    """Interval length (scene units) that ``initial_alpha`` refers to."""
    grid_lr: float = 0.1
    """Learning rate suggested for the grids by :meth:`GridField.param_groups`."""
    mlp_lr: float = 1e-3
    """Learning rate suggested for the colour MLP."""
    tv_density: float = 1e-5
    """Weight of the total variation of the density grid in :meth:`GridField.regularization`."""
    tv_features: float = 1e-6
    """Weight of the total variation of the feature grid."""
    sparse_updates: bool = True
    """Row-sparse grids (:mod:`nerf.train.optim`): backward passes accumulate into a persistent
    gradient and mark the vertices they touch, and :class:`nerf.train.optim.RowSparseAdam` updates
    only those (lazy Adam). Off: dense gradients and dense Adam."""

    def __post_init__(self) -> None:
        if len(self.aabb) != 6 or not all(
            hi > lo for lo, hi in zip(self.aabb[:3], self.aabb[3:], strict=True)
        ):
            raise ValueError(f"aabb must be [xmin, ymin, zmin, xmax, ymax, zmax], got {self.aabb}")
        if not 2 <= self.initial_resolution <= self.resolution:
            raise ValueError(
                f"need 2 <= initial_resolution <= resolution, got {self.initial_resolution}, "
                f"{self.resolution}"
            )
        if self.n_features < 1 or self.mlp_width < 1 or self.mlp_depth < 0:
            raise ValueError(
                f"need n_features >= 1, mlp_width >= 1, mlp_depth >= 0, got {self.n_features}, "
                f"{self.mlp_width}, {self.mlp_depth}"
            )
        if not 0.0 < self.initial_alpha < 1.0 or self.initial_step <= 0:
            raise ValueError(
                f"need 0 < initial_alpha < 1 and initial_step > 0, got {self.initial_alpha}, "
                f"{self.initial_step}"
            )
        if self.density_activation not in ("softplus", "exp"):
            raise ValueError(
                f"density_activation must be softplus or exp, got {self.density_activation!r}"
            )
        if self.upsample_progress is not None and sorted(self.upsample_progress) != list(
            self.upsample_progress
        ):
            raise ValueError(f"upsample_progress must be increasing, got {self.upsample_progress}")
        if sorted(self.upsample_steps) != list(self.upsample_steps):
            raise ValueError(f"upsample_steps must be increasing, got {self.upsample_steps}")
        if self.direction_frequencies < 0:
            raise ValueError(
                f"direction_frequencies must be >= 0, got {self.direction_frequencies}"
            )

    def parameter_count(self, resolution: int | None = None) -> int:
        """Parameters of the field at ``resolution`` vertices a side (default: the final one):
        the density and feature tables and the colour MLP."""
        res = self.resolution if resolution is None else resolution
        count = res**3 * (1 + self.n_features)
        in_dim = self.n_features + (3 + 6 * self.direction_frequencies) * self.view_dependent
        for _ in range(self.mlp_depth):
            count += (in_dim + 1) * self.mlp_width
            in_dim = self.mlp_width
        return count + (in_dim + 1) * 3


_CORNERS = torch.tensor(
    [[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], dtype=torch.bool
)  # (8, 3)


def trilinear_corners(
    positions: torch.Tensor, aabb: torch.Tensor, resolution: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Corner indices and trilinear weights of points in a vertex grid over a box.

    The grid has ``resolution`` vertices per side, the first and last on the box faces
    (``align_corners=True``); vertex ``(i, j, k)`` is row ``(i R + j) R + k`` of a table.

    Args:
        positions: ``(N, 3)`` points.
        aabb: ``(6,)`` box.
        resolution: vertices per side ``R >= 2``.

    Returns:
        ``(indices (N, 8) int64, weights (N, 8), inside (N,) bool)``; weights sum to one, points
        outside the box are clamped to it and flagged.
    """
    lo, hi = aabb[:3], aabb[3:]
    x = (positions - lo) * ((resolution - 1) / (hi - lo))  # (N, 3) in vertex units
    inside = ((x >= 0) & (x <= resolution - 1)).all(dim=-1)
    x = x.clamp(0.0, resolution - 1)
    base = x.floor().clamp_max(resolution - 2)
    frac = x - base  # (N, 3) in [0, 1]
    base = base.long()
    flat = (base[:, 0] * resolution + base[:, 1]) * resolution + base[:, 2]
    corners = _CORNERS.to(positions.device)
    step = torch.tensor([resolution * resolution, resolution, 1], device=positions.device)
    offsets = (corners.long() * step).sum(-1)  # (8,)
    indices = flat[:, None] + offsets  # (N, 8)
    weights = torch.where(corners, frac[:, None, :], 1.0 - frac[:, None, :]).prod(dim=-1)
    return indices, weights, inside


def trilinear_interpolate(
    table: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Interpolate a channels-last vertex table at points given by :func:`trilinear_corners`.

    Args:
        table: ``(R^3, C)`` vertex values.
        indices, weights: ``(N, 8)`` corners and trilinear weights.

    Returns:
        ``(N, C)``; differentiable with respect to ``table`` (not to the weights).
    """
    if indices.shape != weights.shape or indices.shape[-1] != 8:
        raise ValueError(
            f"indices {tuple(indices.shape)} and weights {tuple(weights.shape)} must be (N, 8)"
        )
    return weighted_rows(table, indices, weights)


class _TotalVariation(torch.autograd.Function):
    """Full-grid TV with an in-place backward: one zero gradient and two slice updates per axis
    instead of autograd's full-size zero tensor per slice."""

    @staticmethod
    def forward(ctx, table, resolution):
        grid = table.reshape(resolution, resolution, resolution, -1)
        diffs = [
            grid.narrow(a, 1, resolution - 1) - grid.narrow(a, 0, resolution - 1) for a in range(3)
        ]
        ctx.save_for_backward(*diffs)
        ctx.resolution, ctx.table_shape = resolution, table.shape
        ctx.table = table if is_row_sparse(table) else None
        return sum(d.square().sum() / d.numel() for d in diffs)

    @staticmethod
    def backward(ctx, grad_out):
        res = ctx.resolution
        table = ctx.table
        if table is not None and table.grad is None:
            table.grad = torch.zeros_like(table)
        grad = grad_out.new_zeros(ctx.table_shape) if table is None else table.grad
        view = grad.view(res, res, res, -1)
        for axis, d in enumerate(ctx.saved_tensors):
            scaled = d * (2.0 * grad_out / d.numel())
            view.narrow(axis, 1, res - 1).add_(scaled)
            view.narrow(axis, 0, res - 1).sub_(scaled)
        if table is not None:  # accumulated in place: every row is touched
            table.touched_rows.fill_(True)
            return None, None
        return grad, None


class _EdgeVariation(torch.autograd.Function):
    """``3 mean((table[hi] - table[lo])^2)`` over given edges, with an ``index_add_`` backward."""

    @staticmethod
    def forward(ctx, table, lo, hi):
        d = table[hi] - table[lo]
        ctx.save_for_backward(d, lo, hi)
        ctx.table_shape = table.shape
        ctx.table = table if is_row_sparse(table) else None
        return 3.0 * d.square().mean()

    @staticmethod
    def backward(ctx, grad_out):
        d, lo, hi = ctx.saved_tensors
        scaled = d * (6.0 * grad_out / max(d.numel(), 1))
        if ctx.table is not None:
            accumulate_rows_(ctx.table, torch.cat([hi, lo]), torch.cat([scaled, -scaled]))
            return None, None, None
        grad = grad_out.new_zeros(ctx.table_shape)
        grad.index_add_(0, hi, scaled)
        grad.index_add_(0, lo, -scaled)
        return grad, None, None


def total_variation(
    table: torch.Tensor, resolution: int, vertices: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean squared difference between neighbouring vertices of a grid, summed over the 3 axes.

    ``TV = sum_axes mean((v[i+1] - v[i])^2)`` over all channels; with ``vertices``, over the
    edges from those vertices to their ``+x``, ``+y`` and ``+z`` neighbours only (three times
    the mean over those edges -- equal to the full TV when every vertex is given), so the cost
    follows the region that matters (e.g. the occupied cells) rather than the grid.

    Args:
        table: ``(R^3, C)`` vertex values.
        resolution: ``R``.
        vertices: optional flat vertex indices ``(M,)``.

    Returns:
        Scalar loss.
    """
    if vertices is None:
        return _TotalVariation.apply(table, resolution)
    res = resolution
    coords = (vertices // (res * res), (vertices // res) % res, vertices % res)
    lo = torch.cat([vertices[c < res - 1] for c in coords])
    hi = torch.cat(
        [
            vertices[c < res - 1] + stride
            for c, stride in zip(coords, (res * res, res, 1), strict=True)
        ]
    )
    if lo.numel() == 0:
        return table.new_zeros(())
    return _EdgeVariation.apply(table, lo, hi)


def cauchy_sparsity(sigma: torch.Tensor, scale: float = 2.0) -> torch.Tensor:
    """Plenoxels' sparsity prior on densities, ``mean(log(1 + scale sigma^2))`` (scalar)."""
    return torch.log1p(scale * sigma.square()).mean()


class GridField(FieldBase):
    """Dense voxel grids of density and features with a tiny view-dependent colour MLP.

    ``sigma = softplus(interp(density_grid) + shift)`` (zero outside the box) and
    ``rgb = sigmoid(MLP([features, PE(direction)]))``. The shift makes the initial density give
    opacity ``initial_alpha`` over ``initial_step``: ``shift = log(expm1(-log1p(-a) / step))``.
    """

    has_separable_color = True

    def __init__(self, options: GridFieldOptions | None = None) -> None:
        super().__init__()
        self.options = options = options or GridFieldOptions()
        self.register_buffer("aabb", torch.tensor(options.aabb, dtype=torch.float32))
        res = options.initial_resolution
        self.resolution = res
        self.density_grid = self._table(torch.zeros(res**3, 1))
        self.feature_grid = self._table(torch.zeros(res**3, options.n_features))
        with torch.no_grad():
            # Small random features break the symmetry of the colour MLP's inputs.
            self.feature_grid.normal_(0.0, 0.1)
        sigma0 = -math.log1p(-options.initial_alpha) / options.initial_step
        if options.density_activation == "exp":
            self.shift = math.log(sigma0)
        else:
            self.shift = math.log(math.expm1(sigma0))
        in_dim = options.n_features
        if options.view_dependent:
            self.direction_encoding = PositionalEncoding(3, options.direction_frequencies)
            in_dim += self.direction_encoding.out_dim
        layers: list[nn.Module] = []
        for _ in range(options.mlp_depth):
            layers += [nn.Linear(in_dim, options.mlp_width), nn.ReLU(inplace=True)]
            in_dim = options.mlp_width
        layers.append(nn.Linear(in_dim, 3))
        self.color_mlp = nn.Sequential(*layers)

    def _table(self, values: torch.Tensor) -> nn.Parameter:
        table = nn.Parameter(values)
        return mark_row_sparse(table) if self.options.sparse_updates else table

    # ------------------------------------------------------------------ evaluation
    def _corners(self, positions: torch.Tensor):
        flat = positions.reshape(-1, 3).float()
        return trilinear_corners(flat, self.aabb, self.resolution)

    def _sigma(self, indices, weights, inside) -> torch.Tensor:
        raw = trilinear_interpolate(self.density_grid, indices, weights)[:, 0]
        if self.options.density_activation == "exp":
            # Clamped at e^15 ~ 3e6 per unit length: opaque within any interval, finite gradient.
            return torch.exp((raw + self.shift).clamp_max(15.0)) * inside
        return F.softplus(raw + self.shift) * inside

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``sigma`` ``(...)`` at ``positions`` ``(..., 3)``; zero outside the box."""
        indices, weights, inside = self._corners(positions)
        return self._sigma(indices, weights, inside).reshape(positions.shape[:-1])

    def forward(
        self, positions: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: positions ``(..., 3)``, unit directions ``(..., 3)``.

        Returns: ``(rgb (..., 3) in (0, 1), sigma (...) >= 0)``.
        """
        shape = positions.shape[:-1]
        indices, weights, inside = self._corners(positions)
        sigma = self._sigma(indices, weights, inside)
        rgb = self._rgb(indices, weights, directions)
        return rgb.reshape(*shape, 3), sigma.reshape(shape)

    def color(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Colour alone, ``rgb (..., 3)`` in ``(0, 1)``, at ``positions`` seen along unit
        ``directions`` (both ``(..., 3)``): for renderers that decode colour only where the
        weight is non-negligible (:func:`nerf.render.packed.render_packed_deferred`)."""
        indices, weights, _ = self._corners(positions)
        return self._rgb(indices, weights, directions).reshape(*positions.shape[:-1], 3)

    def _rgb(self, indices, weights, directions: torch.Tensor) -> torch.Tensor:
        features = trilinear_interpolate(self.feature_grid, indices, weights)  # (N, C)
        if self.options.view_dependent:
            encoded = self.direction_encoding(directions.reshape(-1, 3).to(features.dtype))
            features = torch.cat([features, encoded], dim=-1)
        return torch.sigmoid(self.color_mlp(features).float())  # (N, 3)

    # ------------------------------------------------------------------ training helpers
    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: the grids at ``grid_lr``, the MLP at ``mlp_lr``; their own
        rates (``lr``, the config's base rate, only scales them through the schedule)."""
        return [
            {"params": [self.density_grid, self.feature_grid], "lr": self.options.grid_lr},
            {"params": list(self.color_mlp.parameters()), "lr": self.options.mlp_lr},
        ]

    def resolution_at(self, step: int, progress: float | None = None) -> int:
        """The scheduled grid resolution after ``step`` training steps (or at ``progress`` of the
        budget, with ``upsample_progress`` set)."""
        opts = self.options
        if opts.upsample_progress is not None and progress is not None:
            n = len(opts.upsample_progress)
            done = sum(progress >= p for p in opts.upsample_progress)
        else:
            n = len(opts.upsample_steps)
            done = sum(step >= s for s in opts.upsample_steps)
        if n == 0 or done == 0:
            return opts.initial_resolution if n else opts.resolution
        ratio = opts.resolution / opts.initial_resolution
        return round(opts.initial_resolution * ratio ** (done / n))

    def maybe_upsample(self, step: int, progress: float | None = None) -> bool:
        """Upsample to the scheduled resolution; True when the grids changed (rebuild the
        optimiser then: the grid parameters are new tensors)."""
        target = self.resolution_at(step, progress)
        if target == self.resolution:
            return False
        self.upsample(target)
        return True

    @torch.no_grad()
    def upsample(self, resolution: int) -> None:
        """Resample both grids trilinearly to ``resolution`` vertices per side."""
        old = self.resolution

        def resize(table: torch.Tensor) -> torch.Tensor:
            grid = table.detach().reshape(old, old, old, -1).permute(3, 0, 1, 2)[None]
            grid = F.interpolate(grid, size=(resolution,) * 3, mode="trilinear", align_corners=True)
            return grid[0].permute(1, 2, 3, 0).reshape(resolution**3, -1).contiguous()

        self.density_grid = self._table(resize(self.density_grid))
        self.feature_grid = self._table(resize(self.feature_grid))
        self.resolution = resolution

    def regularization(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted total variation of both grids (scalar), with the weights of the options;
        over the edges of ``vertices`` only when given (see :func:`total_variation`)."""
        opts = self.options
        loss = self.density_grid.new_zeros(())
        if opts.tv_density > 0:
            tv = total_variation(self.density_grid, self.resolution, vertices)
            loss = loss + opts.tv_density * tv
        if opts.tv_features > 0:
            tv = total_variation(self.feature_grid, self.resolution, vertices)
            loss = loss + opts.tv_features * tv
        return loss

    @property
    def regularized(self) -> bool:
        """Whether :meth:`regularization` has a non-zero weight."""
        return self.options.tv_density > 0 or self.options.tv_features > 0

    @torch.no_grad()
    def vertices_where(self, inside: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Flat indices of the grid vertices at which ``inside(points (N, 3)) -> (N,) bool`` is
        true, e.g. :meth:`nerf.render.occupancy.OccupancyGrid.is_occupied` (the region to
        regularise)."""
        res = self.resolution
        axes = [torch.linspace(float(self.aabb[i]), float(self.aabb[i + 3]), res) for i in range(3)]
        points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        # Vertices on the box faces sit on the grid boundary: nudge them inside for the lookup.
        lo, hi = self.aabb[:3], self.aabb[3:]
        points = torch.minimum(torch.maximum(points, lo + 1e-6), hi - 1e-6)
        return inside(points).nonzero()[:, 0]

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # A checkpoint may hold grids of another (upsampled) resolution: adopt its size.
        key = prefix + "density_grid"
        if key in state_dict:
            res = round(state_dict[key].shape[0] ** (1.0 / 3.0))
            if res != self.resolution:
                self.upsample(res)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
