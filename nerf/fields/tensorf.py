"""A factorised tensor radiance field (TensoRF's vector-matrix decomposition) for the CPU.

Density and appearance are two tensors over the scene box, each written as three plane-line
products (:mod:`nerf.fields.factors`):

    raw(x) = sum_{p, r} M_{p,r}^sigma(x_p) v_{p,r}^sigma(x_p'),
    sigma  = act(raw + shift) (zero outside the box; ``act`` exp or softplus, as the grid's),
    a(x)   = [M_{p,r}^app(x_p) v_{p,r}^app(x_p')]_{p, r}          (3 R_app features),
    rgb    = sigmoid(MLP([B a(x), PE(d)]))                         (B: the basis matrix).

A sample reads 18 table rows (3 planes x 4 bilinear taps, 3 lines x 2 linear taps) of each
tensor and needs no density MLP: the density is the factors' sum itself. Memory grows with the
square of the resolution (``3 R^2 + 3 R`` rows of ``R_sigma + R_app`` values), so a 257-vertex
field costs what a 64^3 voxel grid does. Coarse-to-fine: the factors start at
``initial_resolution`` and are resampled at the fractions of the budget in
``upsample_progress`` (:meth:`TensorfField.maybe_upsample`; the optimiser is rebuilt then, its
moments restart, as in TensoRF). Regulariser: TensoRF's L1 of the density components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.encoding import PositionalEncoding
from nerf.fields.factors import VectorMatrixFactors, vm_coordinates
from nerf.fields.protocol import FieldBase

__all__ = ["TensorfField", "TensorfFieldOptions"]


@dataclass
class TensorfFieldOptions:
    """The factorised field (the ``field.tensorf`` section of a config when ``field.kind =
    tensorf``).

    Memory: ``3 R^2 + 3 R`` rows of ``density_components + appearance_components`` float32
    values at the final ``resolution`` ``R``, the basis matrix and the colour MLP; training keeps
    each parameter four times (value, gradient, two Adam moments: 16 bytes) plus one byte a row
    of each table marking the rows a step touched. ``R = 257`` with 16 + 48 components is ~12.7 M
    parameters, ~205 MB with the optimiser (:meth:`parameter_count`; ``nerf.train.budget``
    checks it before training starts).
    """

    aabb: list[float] = field(default_factory=lambda: [-1.5, -1.5, -1.5, 1.5, 1.5, 1.5])
    """Scene box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` covered by the factors; zero density
    outside. Replaced by the dataset's box when it has one."""
    resolution: int = 257
    """Final vertices a side of every plane and line."""
    initial_resolution: int = 65
    """Vertices a side at the start of training."""
    upsample_progress: list[float] = field(default_factory=lambda: [0.1, 0.3])
    """Fractions of the training budget at which the factors grow; the cells a side
    (``resolution - 1``) are spaced geometrically from the initial to the final count over these
    steps, so 64 -> 128 -> 256 cells nest (every old cell splits into whole new ones and the field
    is kept exactly, :meth:`nerf.fields.factors.VectorMatrixFactors.upsample`). ``[]``: the
    final resolution from the start."""
    density_components: int = 16
    """Components ``R_sigma`` of each density plane-line pair."""
    appearance_components: int = 48
    """Components ``R_app`` of each appearance pair (``3 R_app`` features a point)."""
    appearance_dim: int = 27
    """Outputs of the basis matrix ``B`` (TensoRF's ``data_dim_color``)."""
    init_std: float = 0.1
    """Standard deviation of the factors' normal initialisation (TensoRF's ``init_scale``)."""
    density_activation: str = "exp"
    """``exp`` (instant-ngp's, clamped at ``e^15``) or ``softplus`` (TensoRF's, DVGO's); the
    same conventions as ``field.grid.density_activation``."""
    initial_alpha: float = 1e-2
    """Opacity of one ``initial_step`` interval at initialisation (sets the density shift)."""
    initial_step: float = 0.01
    """Interval length (scene units) that ``initial_alpha`` refers to."""
    view_dependent: bool = True
    """Colour depends on the view direction; otherwise only on the appearance features."""
    direction_frequencies: int = 2
    """Octaves of the view-direction encoding fed to the colour MLP (TensoRF's ``view_pe``)."""
    mlp_width: int = 64
    """Hidden width of the colour MLP."""
    mlp_depth: int = 2
    """Hidden layers of the colour MLP."""
    factor_lr: float = 2e-2
    """Learning rate of the planes and lines (TensoRF's ``lr_init``)."""
    mlp_lr: float = 1e-3
    """Learning rate of the basis matrix and the colour MLP (TensoRF's ``lr_basis``)."""
    l1_density: float = 0.0
    """Weight of the L1 norm of the density components in :meth:`TensorfField.regularization`
    (TensoRF's ``L1_weight``, e.g. 8e-5; it sparsifies free space)."""
    sparse_updates: bool = True
    """Row-sparse planes and lines (:mod:`nerf.train.optim`): Adam updates only the rows a step
    read; off: dense Adam."""

    def __post_init__(self) -> None:
        if len(self.aabb) != 6 or not all(
            hi > lo for lo, hi in zip(self.aabb[:3], self.aabb[3:], strict=True)
        ):
            raise ValueError(f"aabb must be [xmin, ymin, zmin, xmax, ymax, zmax], got {self.aabb}")
        if self.initial_resolution < 2:
            raise ValueError(f"initial_resolution must be >= 2, got {self.initial_resolution}")
        if self.resolution < self.initial_resolution:
            raise ValueError(
                f"resolution must be >= initial_resolution ({self.initial_resolution}), got "
                f"{self.resolution}"
            )
        if self.resolution > 8192:
            raise ValueError(f"resolution must be <= 8192, got {self.resolution}")
        progress = list(self.upsample_progress)
        if sorted(progress) != progress or not all(0.0 < p < 1.0 for p in progress):
            raise ValueError(
                f"upsample_progress must be increasing fractions in (0, 1), got {progress}"
            )
        for name in ("density_components", "appearance_components", "appearance_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.mlp_width < 1:
            raise ValueError(f"mlp_width must be >= 1, got {self.mlp_width}")
        for name in ("mlp_depth", "direction_frequencies"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.density_activation not in ("exp", "softplus"):
            raise ValueError(
                f"density_activation must be exp or softplus, got {self.density_activation!r}"
            )
        if not 0.0 < self.initial_alpha < 1.0 or self.initial_step <= 0:
            raise ValueError(
                f"initial_alpha must be in (0, 1) with initial_step > 0, got {self.initial_alpha}, "
                f"{self.initial_step}"
            )
        if not self.init_std > 0:
            raise ValueError(f"init_std must be > 0, got {self.init_std}")
        if not self.factor_lr > 0 or not self.mlp_lr > 0:
            raise ValueError(
                f"factor_lr and mlp_lr must be > 0, got {self.factor_lr}, {self.mlp_lr}"
            )
        if not self.l1_density >= 0:
            raise ValueError(f"l1_density must be >= 0, got {self.l1_density}")

    def table_rows(self, resolution: int | None = None) -> int:
        """Rows of one tensor's plane and line tables at ``resolution`` (default: the final)."""
        res = self.resolution if resolution is None else resolution
        return 3 * res * res + 3 * res

    def parameter_count(self, resolution: int | None = None) -> int:
        """Parameters at ``resolution`` vertices a side (default: the final one): both tensors'
        factors, the basis matrix and the colour MLP."""
        count = self.table_rows(resolution) * (self.density_components + self.appearance_components)
        count += 3 * self.appearance_components * self.appearance_dim  # the basis, no bias
        in_dim = self.appearance_dim + (3 + 6 * self.direction_frequencies) * self.view_dependent
        for _ in range(self.mlp_depth):
            count += (in_dim + 1) * self.mlp_width
            in_dim = self.mlp_width
        return count + (in_dim + 1) * 3

    def resolution_at(self, progress: float) -> int:
        """Vertices a side scheduled at ``progress`` of the budget: after ``k`` of ``n``
        upsampling points, ``c0 (c1 / c0)^(k / n)`` cells (rounded) plus one."""
        n = len(self.upsample_progress)
        done = sum(progress >= p for p in self.upsample_progress)
        if n == 0:
            return self.resolution
        cells0, cells1 = self.initial_resolution - 1, self.resolution - 1
        return round(cells0 * (cells1 / cells0) ** (done / n)) + 1


class TensorfField(FieldBase):
    """Density and appearance as VM factors, a basis matrix and a colour MLP (see the module).

    The shift makes the initial density give opacity ``initial_alpha`` over ``initial_step``:
    ``sigma0 = -log1p(-a) / step``, ``shift = log(sigma0)`` (exp) or ``log(expm1(sigma0))``
    (softplus). Computes in the dtype of its parameters (``.double()`` gives a float64 field).
    """

    has_separable_color = True

    def __init__(self, options: TensorfFieldOptions | None = None) -> None:
        super().__init__()
        self.options = options = options or TensorfFieldOptions()
        self.register_buffer("aabb", torch.tensor(options.aabb, dtype=torch.float32))
        res = options.initial_resolution if options.upsample_progress else options.resolution
        sparse = options.sparse_updates
        self.density_factors = VectorMatrixFactors(
            res, options.density_components, options.init_std, sparse_updates=sparse
        )
        self.appearance_factors = VectorMatrixFactors(
            res, options.appearance_components, options.init_std, sparse_updates=sparse
        )
        sigma0 = -math.log1p(-options.initial_alpha) / options.initial_step
        if options.density_activation == "exp":
            self.shift = math.log(sigma0)
        else:
            self.shift = math.log(math.expm1(sigma0))
        self.basis = nn.Linear(3 * options.appearance_components, options.appearance_dim, False)
        self.direction_encoding = PositionalEncoding(3, options.direction_frequencies)
        in_dim = options.appearance_dim
        if options.view_dependent:
            in_dim += self.direction_encoding.out_dim
        layers: list[nn.Module] = []
        for _ in range(options.mlp_depth):
            layers += [nn.Linear(in_dim, options.mlp_width), nn.ReLU(inplace=True)]
            in_dim = options.mlp_width
        layers.append(nn.Linear(in_dim, 3))
        self.color_mlp = nn.Sequential(*layers)

    @property
    def resolution(self) -> int:
        """Vertices a side of the factors now."""
        return self.density_factors.resolution

    # ------------------------------------------------------------------ evaluation
    def _coordinates(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(N, 3)`` in vertex units (clamped into the box) and whether they were in."""
        flat = positions.reshape(-1, 3).to(self.density_factors.planes.dtype)
        return vm_coordinates(flat, self.aabb, self.resolution)

    def raw_density(self, positions: torch.Tensor) -> torch.Tensor:
        """The density tensor before activation, ``raw (...)``: the sum of the density
        factors' plane-line products at ``positions (..., 3)`` (clamped into the box)."""
        coords, _ = self._coordinates(positions)
        return self.density_factors(coords, summed=True).reshape(positions.shape[:-1])

    def _sigma(self, coords: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        raw = self.density_factors(coords, summed=True).float()  # (N,)
        if self.options.density_activation == "exp":
            # Clamped at e^15 ~ 3e6 per unit length: opaque within any interval, finite gradient.
            return torch.exp((raw + self.shift).clamp_max(15.0)) * inside
        return F.softplus(raw + self.shift) * inside

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``sigma`` ``(...)`` at ``positions`` ``(..., 3)``; zero outside the box."""
        return self._sigma(*self._coordinates(positions)).reshape(positions.shape[:-1])

    def appearance_features(self, positions: torch.Tensor) -> torch.Tensor:
        """The appearance factors' products, ``(..., 3 R_app)`` (pair-major), at positions
        ``(..., 3)``: the input of the basis matrix."""
        products = self.appearance_factors(self._coordinates(positions)[0])  # (N, 3, R_app)
        return products.reshape(*positions.shape[:-1], 3 * self.options.appearance_components)

    def forward(
        self, positions: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: positions ``(..., 3)``, unit directions ``(..., 3)``.

        Returns: ``(rgb (..., 3) in (0, 1), sigma (...) >= 0)``.
        """
        shape = positions.shape[:-1]
        coords, inside = self._coordinates(positions)
        sigma = self._sigma(coords, inside)
        rgb = self._rgb(coords, directions)
        return rgb.reshape(*shape, 3), sigma.reshape(shape)

    def color(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Colour alone, ``rgb (..., 3)`` in ``(0, 1)``, at ``positions`` seen along unit
        ``directions`` (both ``(..., 3)``), for deferred colour
        (:func:`nerf.render.packed.render_packed_deferred`): only the appearance factors run."""
        coords, _ = self._coordinates(positions)
        return self._rgb(coords, directions).reshape(*positions.shape[:-1], 3)

    def _rgb(self, coords: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        products = self.appearance_factors(coords)  # (N, 3, R_app)
        features = products.reshape(coords.shape[0], 3 * self.options.appearance_components)
        features = self.basis(features)  # (N, appearance_dim)
        if self.options.view_dependent:
            encoded = self.direction_encoding(directions.reshape(-1, 3).to(features.dtype))
            features = torch.cat([features, encoded], dim=-1)
        return torch.sigmoid(self.color_mlp(features).float())  # (N, 3)

    # ------------------------------------------------------------------ training helpers
    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: the factors at ``factor_lr``, the basis and the MLP at
        ``mlp_lr`` (``lr``, the config's base rate, only scales them through the schedule)."""
        factors = [*self.density_factors.parameters(), *self.appearance_factors.parameters()]
        dense = [*self.basis.parameters(), *self.color_mlp.parameters()]
        return [
            {"params": factors, "lr": self.options.factor_lr},
            {"params": dense, "lr": self.options.mlp_lr},
        ]

    def maybe_upsample(self, step: int, progress: float | None = None) -> bool:
        """Resample the factors to the resolution scheduled at ``progress``; True when they
        changed (the trainer then rebuilds the optimiser: the tables are new tensors)."""
        if progress is None:
            return False
        target = self.options.resolution_at(progress)
        if target <= self.resolution:
            return False
        self.upsample(target)
        return True

    def upsample(self, resolution: int) -> None:
        """Resample both tensors' factors to ``resolution`` vertices a side."""
        self.density_factors.upsample(resolution)
        self.appearance_factors.upsample(resolution)

    @property
    def regularized(self) -> bool:
        """Whether :meth:`regularization` has a non-zero weight."""
        return self.options.l1_density > 0

    def regularization(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """``l1_density`` times the L1 norm of the density components (TensoRF's, over the
        whole tables: ``vertices`` is ignored, the factors have no per-vertex region)."""
        if not self.regularized:
            return self.density_factors.planes.new_zeros(())
        return self.options.l1_density * self.density_factors.l1()
