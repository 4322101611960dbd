"""A hash-grid radiance field (instant-ngp's architecture) for fast training on the CPU.

The scene box is mapped to the unit cube and encoded by the multiresolution hash encoding
(:class:`nerf.fields.hashgrid.HashEncoding`); a tiny density MLP turns the ``L F`` features into
a raw density and ``geo_features`` geometry features, and a colour MLP decodes those with the
encoded view direction:

    raw, g = MLP_density(hash(x)),   sigma = exp(raw + shift) (zero outside the box),
    rgb = sigmoid(MLP_colour([g, PE(d)])).

Unlike a dense voxel grid its memory does not grow with the cube of the finest resolution: the
table has at most ``L 2^log2_hashmap_size`` rows however fine the finest level, so detail at
400x400 or 800x800 costs table rows that collide rather than memory. Coarse-to-fine: the finer
levels can be switched on over the first part of the budget (``level_progress``); until then
their features read as zero and are not computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.encoding import PositionalEncoding
from nerf.fields.hashgrid import HashEncoding, level_layout, level_resolutions
from nerf.fields.protocol import FieldBase

__all__ = ["HashField", "HashFieldOptions"]

MAX_LOG2_HASHMAP_SIZE = 26
"""Largest ``log2_hashmap_size``: the kernels index a level's rows in 32 bits, and 2^26 rows a
level is already gigabytes of table and Adam state."""


@dataclass
class HashFieldOptions:
    """The hash-grid field (the ``field.hash`` section of a config when ``field.kind = hash``).

    Memory: the table has ``sum_l min((N_l + 1)^3, 2^log2_hashmap_size)`` rows of ``n_features``
    float32 values; training keeps each parameter four times (value, gradient, two Adam moments,
    16 bytes) plus one byte a row marking the rows a step touched. 16 levels of 2 features at
    ``log2_hashmap_size: 19`` are ~11.4 M parameters, ~190 MB with the optimiser
    (:meth:`parameter_count`; ``nerf.train.budget`` checks it before training starts).
    """

    aabb: list[float] = field(default_factory=lambda: [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    """Scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` mapped to the unit cube of the
    encoding; zero density outside. Replaced by the dataset's box when it has one."""
    n_levels: int = 16
    """Levels ``L`` of the encoding."""
    n_features: int = 2
    """Features ``F`` per level."""
    log2_hashmap_size: int = 19
    """``log2`` of the rows ``T`` of a hashed level's table; coarse levels with fewer vertices
    than ``T`` are stored densely (one row per vertex, no collisions)."""
    base_resolution: int = 16
    """Cells a side of the coarsest level."""
    finest_resolution: int = 1024
    """Cells a side of the finest level (levels spaced geometrically in between)."""
    level_progress: float | None = None
    """Coarse-to-fine: levels are switched on one by one, evenly over this fraction of the
    budget (e.g. ``0.3``), starting with ``initial_levels``; ``null``: all from the start."""
    initial_levels: int = 4
    """Levels active at the start with ``level_progress`` (at most ``n_levels`` then)."""
    geo_features: int = 15
    """Geometry features the density MLP passes to the colour MLP."""
    density_width: int = 64
    """Hidden width of the density MLP."""
    density_depth: int = 1
    """Hidden layers of the density MLP."""
    color_width: int = 64
    """Hidden width of the colour MLP."""
    color_depth: int = 2
    """Hidden layers of the colour MLP."""
    view_dependent: bool = True
    """Colour depends on the view direction; otherwise only on the geometry features."""
    direction_frequencies: int = 4
    """Octaves of the view-direction encoding fed to the colour MLP."""
    initial_alpha: float = 1e-2
    """Opacity of one ``initial_step`` interval at initialisation (sets the density shift; the
    default makes it ~0: instant-ngp's start at ``sigma ~ 1``)."""
    initial_step: float = 0.01
    """Interval length (scene units) that ``initial_alpha`` refers to."""
    table_lr: float = 1e-2
    """Learning rate of the hash table (:meth:`HashField.param_groups`)."""
    mlp_lr: float = 1e-2
    """Learning rate of both MLPs."""
    sparse_updates: bool = True
    """Row-sparse table (:mod:`nerf.train.optim`): Adam updates only the rows a step read
    (instant-ngp skips entries with zero gradient likewise); off: dense Adam."""

    def __post_init__(self) -> None:
        if len(self.aabb) != 6 or not all(
            hi > lo for lo, hi in zip(self.aabb[:3], self.aabb[3:], strict=True)
        ):
            raise ValueError(f"aabb must be [xmin, ymin, zmin, xmax, ymax, zmax], got {self.aabb}")
        for name in ("n_levels", "n_features", "geo_features", "density_width", "color_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("density_depth", "color_depth", "direction_frequencies"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 4 <= self.log2_hashmap_size <= MAX_LOG2_HASHMAP_SIZE:
            raise ValueError(
                f"log2_hashmap_size must be in 4..{MAX_LOG2_HASHMAP_SIZE}, got "
                f"{self.log2_hashmap_size}"
            )
        if self.base_resolution < 1:
            raise ValueError(f"base_resolution must be >= 1, got {self.base_resolution}")
        if self.finest_resolution < self.base_resolution:
            raise ValueError(
                f"finest_resolution must be >= base_resolution ({self.base_resolution}), got "
                f"{self.finest_resolution}"
            )
        if self.finest_resolution > 2**20:
            raise ValueError(f"finest_resolution must be <= 2^20, got {self.finest_resolution}")
        if self.level_progress is not None and not 0.0 < self.level_progress <= 1.0:
            raise ValueError(f"level_progress must be in (0, 1] or null, got {self.level_progress}")
        top = self.n_levels if self.level_progress is not None else max(self.n_levels, 4)
        if not 1 <= self.initial_levels <= top:
            raise ValueError(
                f"initial_levels must be in 1..n_levels ({self.n_levels}), got "
                f"{self.initial_levels}"
            )
        if not 0.0 < self.initial_alpha < 1.0 or self.initial_step <= 0:
            raise ValueError(
                f"initial_alpha must be in (0, 1) with initial_step > 0, got {self.initial_alpha}, "
                f"{self.initial_step}"
            )
        if not self.table_lr > 0 or not self.mlp_lr > 0:
            raise ValueError(f"table_lr and mlp_lr must be > 0, got {self.table_lr}, {self.mlp_lr}")

    def level_layout(self) -> list[tuple[int, int, int]]:
        """``(cells a side, rows, first row)`` of each level (:func:`level_layout`)."""
        resolutions = level_resolutions(self.n_levels, self.base_resolution, self.finest_resolution)
        return level_layout(resolutions, self.log2_hashmap_size)

    def table_rows(self) -> int:
        """Rows of the hash table, all levels."""
        return sum(rows for _, rows, _ in self.level_layout())

    def parameter_count(self) -> int:
        """Parameters of the field: the table and both MLPs."""
        count = self.table_rows() * self.n_features
        count += _mlp_count(self.n_levels * self.n_features, self.density_width,
                            self.density_depth, 1 + self.geo_features)  # fmt: skip
        color_in = self.geo_features + (3 + 6 * self.direction_frequencies) * self.view_dependent
        return count + _mlp_count(color_in, self.color_width, self.color_depth, 3)


def _mlp_count(in_dim: int, width: int, depth: int, out_dim: int) -> int:
    count = 0
    for _ in range(depth):
        count += (in_dim + 1) * width
        in_dim = width
    return count + (in_dim + 1) * out_dim


def _mlp(in_dim: int, width: int, depth: int, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(in_dim, width), nn.ReLU(inplace=True)]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class HashField(FieldBase):
    """Hash-encoded positions, a density MLP and a view-dependent colour MLP (see the module).

    ``sigma = exp(min(raw + shift, 15))`` (instant-ngp's activation, clamped at ``e^15`` per unit
    length: opaque within any interval, finite gradient), where the shift makes the initial
    density give opacity ``initial_alpha`` over ``initial_step``:
    ``shift = log(-log1p(-a) / step)``. Computes in the dtype of its parameters (``.double()``
    gives a float64 field, e.g. for tests against a reference).
    """

    has_separable_color = True

    def __init__(self, options: HashFieldOptions | None = None) -> None:
        super().__init__()
        self.options = options = options or HashFieldOptions()
        self.register_buffer("aabb", torch.tensor(options.aabb, dtype=torch.float32))
        self.encoding = HashEncoding(
            options.n_levels,
            options.n_features,
            options.log2_hashmap_size,
            options.base_resolution,
            options.finest_resolution,
            sparse_updates=options.sparse_updates,
        )
        start = options.initial_levels if options.level_progress is not None else options.n_levels
        # A buffer, so a checkpoint carries how far the schedule got.
        self.register_buffer("active_levels", torch.tensor(start, dtype=torch.int64))
        self.shift = math.log(-math.log1p(-options.initial_alpha) / options.initial_step)
        self.density_mlp = _mlp(
            self.encoding.out_dim,
            options.density_width,
            options.density_depth,
            1 + options.geo_features,
        )
        self.direction_encoding = PositionalEncoding(3, options.direction_frequencies)
        color_in = options.geo_features
        if options.view_dependent:
            color_in += self.direction_encoding.out_dim
        self.color_mlp = _mlp(color_in, options.color_width, options.color_depth, 3)

    # ------------------------------------------------------------------ evaluation
    def _unit(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(N, 3)`` in the unit cube (clamped) and whether they were inside the box."""
        dtype = self.encoding.table.dtype
        flat = positions.reshape(-1, 3).to(dtype)
        lo, hi = self.aabb[:3].to(dtype), self.aabb[3:].to(dtype)
        unit = (flat - lo) / (hi - lo)
        inside = ((unit >= 0) & (unit <= 1)).all(dim=-1)
        return unit.clamp(0.0, 1.0), inside

    def _features(self, unit: torch.Tensor) -> torch.Tensor:
        active = int(self.active_levels)
        n_features = self.options.n_features
        if active >= self.options.n_levels:
            return self.encoding(unit)
        # Only the active levels are computed; the others read as zero features.
        coarse = self.encoding(unit, active)
        return F.pad(coarse, (0, (self.options.n_levels - active) * n_features))

    def _geometry(self, positions: torch.Tensor):
        unit, inside = self._unit(positions)
        out = self.density_mlp(self._features(unit))  # (N, 1 + geo_features)
        raw = out[:, 0].float()
        sigma = torch.exp((raw + self.shift).clamp_max(15.0)) * inside
        return sigma, out[:, 1:]

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``sigma`` ``(...)`` at ``positions`` ``(..., 3)``; zero outside the box."""
        return self._geometry(positions)[0].reshape(positions.shape[:-1])

    def forward(
        self, positions: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: positions ``(..., 3)``, unit directions ``(..., 3)``.

        Returns: ``(rgb (..., 3) in (0, 1), sigma (...) >= 0)``.
        """
        shape = positions.shape[:-1]
        sigma, geo = self._geometry(positions)
        rgb = self._rgb(geo, directions)
        return rgb.reshape(*shape, 3), sigma.reshape(shape)

    def color(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Colour alone, ``rgb (..., 3)`` in ``(0, 1)``, at ``positions`` seen along unit
        ``directions`` (both ``(..., 3)``), for deferred colour
        (:func:`nerf.render.packed.render_packed_deferred`): the encoding and density MLP run
        again at those samples only."""
        _, geo = self._geometry(positions)
        return self._rgb(geo, directions).reshape(*positions.shape[:-1], 3)

    def _rgb(self, geo: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        features = geo
        if self.options.view_dependent:
            encoded = self.direction_encoding(directions.reshape(-1, 3).to(geo.dtype))
            features = torch.cat([geo, encoded], dim=-1)
        return torch.sigmoid(self.color_mlp(features).float())  # (N, 3)

    # ------------------------------------------------------------------ training helpers
    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: the table at ``table_lr``, the MLPs at ``mlp_lr`` (``lr``, the
        config's base rate, only scales them through the schedule)."""
        mlps = [*self.density_mlp.parameters(), *self.color_mlp.parameters()]
        return [
            {"params": [self.encoding.table], "lr": self.options.table_lr},
            {"params": mlps, "lr": self.options.mlp_lr},
        ]

    def levels_at(self, progress: float | None) -> int:
        """Levels active at ``progress`` of the budget (all without ``level_progress``)."""
        opts = self.options
        if opts.level_progress is None:
            return opts.n_levels
        if progress is None:
            return int(self.active_levels)
        ramp = min(progress / opts.level_progress, 1.0)
        extra = math.floor(ramp * (opts.n_levels - opts.initial_levels) + 1e-9)
        return opts.initial_levels + extra

    def maybe_upsample(self, step: int, progress: float | None = None) -> bool:
        """Switches on the levels scheduled at ``progress``. Returns False: no parameter
        changes shape, so the optimiser is kept."""
        self.active_levels.fill_(max(int(self.active_levels), self.levels_at(progress)))
        return False
