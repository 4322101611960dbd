"""Voxel-grid media: coefficients trilinearly interpolated from a grid, and baking any medium
into one (for media without a closed form, and for the datasets' density ground truth)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from .majorant import MajorantGrid, cover_ranges, ray_box, reduce_ranges
from .media import Medium, box_tensors, rgb_coefficient
from .phase import HenyeyGreenstein

__all__ = ["GridMedium", "bake_medium", "sole_grid"]

_F64 = torch.float64


class GridMedium(Medium):
    """A medium on a regular grid of nodes, trilinearly interpolated.

    Node ``(i, j, k)`` of an ``(Nx, Ny, Nz)`` grid sits at ``bbox_min + (i, j, k) * h`` with
    ``h = (bbox_max - bbox_min) / (N - 1)``: the first and last nodes lie on the box faces. The
    extinction is ``sigma_t(x) = density_scale * sigma_t_rgb_scale * density(x)`` (``density`` may
    carry its own RGB axis), ``sigma_s = albedo * sigma_t``, ``sigma_a = (1 - albedo) sigma_t``.

    Trilinear interpolation attains its extremes at cell corners, so the max (min) over the nodes
    a majorant cell covers is its *exact* majorant (control extinction). Along a ray inside one
    cell it is a cubic polynomial of the distance, so the optical depth is exact too
    (:meth:`optical_depth`: two Gauss-Legendre nodes per piece between cell faces).

    Args:
        density: ``(Nx, Ny, Nz)`` or ``(Nx, Ny, Nz, 3)`` non-negative node values.
        bbox: ``(min (3,), max (3,))``.
        albedo: RGB triple or ``(Nx, Ny, Nz, 3)`` grid in [0, 1] (default: no scattering).
        emission: emitted radiance, RGB triple or ``(Nx, Ny, Nz, 3)`` grid.
        density_scale: scalar multiplier of the density.
        g: Henyey–Greenstein asymmetry.
        sigma_t_rgb_scale: per-channel extinction multiplier (chromatic extinction).
        majorant_resolution: cells per axis of the majorant grid (at most ``N - 1``).
    """

    # The optical depth is exact (below), but colour integrals of a piecewise-trilinear field
    # converge no faster by Gauss-Legendre panels than by the midpoint rule, which is cheaper.
    has_analytic_optical_depth = False
    piecewise_cubic = True

    def __init__(
        self,
        density: torch.Tensor,
        bbox,
        albedo=(0.0, 0.0, 0.0),
        emission=(0.0, 0.0, 0.0),
        density_scale: float = 1.0,
        g: float = 0.0,
        sigma_t_rgb_scale=(1.0, 1.0, 1.0),
        majorant_resolution: int = 16,
    ) -> None:
        density = torch.as_tensor(density, dtype=_F64)
        if density.ndim == 4 and density.shape[-1] == 3:
            chromatic_density = True
        elif density.ndim == 3:
            chromatic_density = False
        else:
            raise ValueError(
                f"density must be (Nx, Ny, Nz) or (Nx, Ny, Nz, 3), got {tuple(density.shape)}"
            )
        self.node_shape = tuple(density.shape[:3])
        if min(self.node_shape) < 2:
            raise ValueError(f"density grid needs at least 2 nodes per axis, got {self.node_shape}")
        if bool((density < 0).any()) or density_scale < 0:
            raise ValueError("density and density_scale must be non-negative")
        self.bbox_min, self.bbox_max = box_tensors(bbox)
        self.phase = HenyeyGreenstein(g)
        self.density_scale = float(density_scale)
        self.rgb_scale = rgb_coefficient(sigma_t_rgb_scale, "sigma_t_rgb_scale")
        self.majorant_resolution = int(majorant_resolution)
        channels = [density.reshape(*self.node_shape, -1)]
        self._albedo = self._constant_or_grid(albedo, "albedo", channels)
        self._emission = self._constant_or_grid(emission, "emission", channels)
        self._n_density = channels[0].shape[-1]
        # grid_sample wants (1, C, D=z, H=y, W=x).
        self._volume = torch.cat(channels, -1).permute(3, 2, 1, 0)[None].contiguous()
        albedo_values = self._albedo if self._albedo is not None else channels[1]
        self.is_gray = bool(
            not chromatic_density
            and (self.rgb_scale == self.rgb_scale[0]).all()
            and (albedo_values == albedo_values[..., :1]).all()
        )
        self._density = density
        # The extinction channels alone, for optical depths: (1, 1 or 3, z, y, x).
        self._sigma_t_volume = self._sigma_t_nodes().permute(3, 2, 1, 0)[None].contiguous()
        if self._sigma_t_volume.shape[1] == 3 and not chromatic_density:
            if bool((self.rgb_scale == self.rgb_scale[0]).all()):
                self._sigma_t_volume = self._sigma_t_volume[:, :1].contiguous()
        self._extinction_nodes: torch.Tensor | None = None
        self._node_channels: torch.Tensor | None = None

    def __repr__(self) -> str:
        return f"GridMedium(nodes={self.node_shape}, density_scale={self.density_scale})"

    def _constant_or_grid(self, value, name, channels) -> torch.Tensor | None:
        t = torch.as_tensor(value, dtype=_F64)
        if t.shape == (*self.node_shape, 3):
            channels.append(t)
            return None
        return rgb_coefficient(t, name)

    def _sigma_t_nodes(self) -> torch.Tensor:
        """``(Nx, Ny, Nz, 3)`` extinction at the nodes."""
        d = self._density if self._density.ndim == 4 else self._density[..., None]
        return d * self.density_scale * self.rgb_scale

    def coefficients(self, points):
        n = points.shape[0]
        rel = (points - self.bbox_min) / (self.bbox_max - self.bbox_min) * 2.0 - 1.0
        grid = rel.reshape(1, 1, 1, n, 3)
        values = F.grid_sample(self._volume, grid, mode="bilinear", align_corners=True)
        values = values.reshape(-1, n).T  # (N, C)
        values = values * self.contains(points)[:, None]
        k = self._n_density
        density = values[:, :k].expand(n, 3) if k == 1 else values[:, :k]
        sigma_t = density * (self.density_scale * self.rgb_scale)
        offset = k
        if self._albedo is None:
            albedo = values[:, offset : offset + 3]
            offset += 3
        else:
            albedo = self._albedo.expand(n, 3)
        emission = values[:, offset : offset + 3] if self._emission is None else self._emission
        emission = emission * self.contains(points)[:, None]
        sigma_s = albedo * sigma_t
        return sigma_t - sigma_s, sigma_s, emission

    def _sigma_t_at(self, points: torch.Tensor) -> torch.Tensor:
        """``sigma_t (N, 3)`` at points inside the box (no mask: callers clip to the box)."""
        n = points.shape[0]
        rel = (points - self.bbox_min) / (self.bbox_max - self.bbox_min) * 2.0 - 1.0
        volume = self._sigma_t_volume
        values = F.grid_sample(volume, rel.reshape(1, 1, 1, n, 3), align_corners=True)
        return values.reshape(volume.shape[1], n).T.expand(n, 3)

    def breakpoints(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Distances ``(N, P)`` where the rays cross node planes: ``sigma_t`` is a cubic of the
        distance between consecutive ones (``+-inf`` for planes parallel to a ray)."""
        planes = []
        for axis in range(3):
            nodes = torch.linspace(
                float(self.bbox_min[axis]), float(self.bbox_max[axis]), self.node_shape[axis],
                dtype=_F64,
            )  # fmt: skip
            d = directions[:, axis : axis + 1]
            d = torch.where(d.abs() < 1e-300, 1e-300, d)
            planes.append((nodes[None] - origins[:, axis : axis + 1]) / d)
        return torch.cat(planes, 1)

    def extinction_nodes(self) -> torch.Tensor:
        """``(Nx, Ny, Nz, C)`` contiguous extinction at the nodes, ``C = 1`` where one channel
        serves all three (as in the optical depths), else 3."""
        if self._extinction_nodes is None:
            nodes = self._sigma_t_volume[0].permute(3, 2, 1, 0)
            self._extinction_nodes = nodes.contiguous()
        return self._extinction_nodes

    def node_channels(self) -> torch.Tensor:
        """``(Nx, Ny, Nz, C)`` contiguous node values of every interpolated channel: density
        (1 or 3), then albedo (3) and emission (3) where they are grids."""
        if self._node_channels is None:
            self._node_channels = self._volume[0].permute(3, 2, 1, 0).contiguous()
        return self._node_channels

    def native_form(self):
        data = self.node_channels()
        k = self._n_density
        albedo = -1 if self._albedo is not None else k
        emission = -1 if self._emission is not None else k + (3 if self._albedo is None else 0)
        zeros = torch.zeros(3, dtype=_F64)
        constant_albedo = self._albedo if self._albedo is not None else zeros
        constant_emission = self._emission if self._emission is not None else zeros
        values = torch.cat(
            [self.density_scale * self.rgb_scale, constant_albedo, constant_emission]
        )
        shape = [*self.node_shape, k, albedo, emission, data.shape[3]]
        return 2, values.tolist(), shape, data

    def sigma_t(self, points: torch.Tensor) -> torch.Tensor:
        """Extinction ``(N, 3)`` alone (one interpolated channel for gray media), 0 outside."""
        return self._sigma_t_at(points) * self.contains(points)[:, None]

    def optical_depth(self, origins, directions, t0, t1):
        """Exact ``int_{t0}^{t1} sigma_t ds`` ``(N, M, 3)`` for ``t1 (N, M)`` (see the class).

        The ray's part inside the box is cut at every node plane it crosses; each piece lies in
        one cell, where the integrand is cubic and two Gauss-Legendre nodes integrate it exactly.
        A query distance inside a piece adds the exact integral of that piece's start.
        """
        n, m = t1.shape
        t_in, t_out = ray_box(origins, directions, self.bbox_min, self.bbox_max)
        start = torch.maximum(t0, t_in)
        stop = torch.minimum(t1.amax(-1), t_out)
        empty = ~(stop > start)  # misses the box, or an empty (possibly infinite) interval
        start = torch.where(empty, 0.0, start)
        stop = torch.where(empty, start, stop)
        # Distances of all node-plane crossings, clamped into [start, stop] and sorted.
        cuts = torch.cat([start[:, None], self.breakpoints(origins, directions), stop[:, None]], 1)
        cuts = torch.sort(torch.minimum(torch.maximum(cuts, start[:, None]), stop[:, None]), 1)[0]
        lo, hi = cuts[:, :-1], cuts[:, 1:]  # (n, S) pieces
        piece_tau = self._gauss_legendre_2(origins, directions, lo, hi)  # (n, S, 3)
        cumulative = torch.cat([piece_tau.new_zeros(n, 1, 3), torch.cumsum(piece_tau, 1)], 1)
        # The piece holding each query, and the exact partial integral from its start.
        query = torch.minimum(torch.maximum(t1, start[:, None]), stop[:, None])  # (n, M)
        piece = (torch.searchsorted(cuts.contiguous(), query.contiguous(), right=True) - 1).clamp(
            0, lo.shape[1] - 1
        )
        piece_start = lo.gather(1, piece)
        partial = self._gauss_legendre_2(origins, directions, piece_start, query)
        before = cumulative.gather(1, piece[..., None].expand(n, m, 3))
        return before + partial

    def _gauss_legendre_2(self, origins, directions, lo, hi) -> torch.Tensor:
        """``int_lo^hi sigma_t`` ``(n, K, 3)`` by the two-node rule on each ``[lo, hi] (n, K)``."""
        n, k = lo.shape
        half = 0.5 * (hi - lo)
        mid = 0.5 * (hi + lo)
        offset = half / 3.0**0.5
        t = torch.stack([mid - offset, mid + offset], -1)  # (n, K, 2)
        points = origins[:, None, None] + t[..., None] * directions[:, None, None]
        sigma_t = self._sigma_t_at(points.reshape(-1, 3)).reshape(n, k, 2, 3)
        return sigma_t.sum(2) * half[..., None]

    def _build_majorant(self) -> MajorantGrid:
        nodes = self._sigma_t_nodes()
        top, bottom = nodes.amax(-1), nodes.amin(-1)
        res = [min(self.majorant_resolution, n - 1) for n in self.node_shape]
        ranges = []
        for a in range(3):
            edges = torch.linspace(
                float(self.bbox_min[a]), float(self.bbox_max[a]), res[a] + 1, dtype=_F64
            )
            spacing = float(self.bbox_max[a] - self.bbox_min[a]) / (self.node_shape[a] - 1)
            ranges.append(
                cover_ranges(
                    edges[:-1],
                    edges[1:],
                    float(self.bbox_min[a]),
                    spacing,
                    self.node_shape[a],
                    kind="nodes",
                )
            )
        return MajorantGrid(
            self.bbox_min,
            self.bbox_max,
            reduce_ranges(top, ranges, "max"),
            reduce_ranges(bottom, ranges, "min"),
        )


def sole_grid(scene) -> GridMedium | None:
    """The scene's medium where it has one and that one is a :class:`GridMedium` (what the
    compiled grid walks take whole), else ``None``."""
    media = scene.media
    return media[0] if len(media) == 1 and isinstance(media[0], GridMedium) else None


def bake_medium(
    fn: Callable[[torch.Tensor], dict[str, torch.Tensor]],
    bbox,
    resolution: int | Sequence[int],
    *,
    g: float = 0.0,
    majorant_resolution: int = 16,
    chunk: int = 1 << 18,
) -> GridMedium:
    """Sample a procedural field on grid nodes: the baked :class:`GridMedium` *is* the ground truth.

    Args:
        fn: ``positions (N, 3) -> {"sigma_t": (N,) or (N, 3), "albedo": (N, 3), "emission":
            (N, 3)}``; ``albedo`` and ``emission`` are optional (default 0).
        bbox: ``(min (3,), max (3,))``.
        resolution: nodes per axis (int or three ints, each >= 2).
        g: Henyey–Greenstein asymmetry.
        majorant_resolution: cells per axis of the majorant grid.
        chunk: points per call of ``fn``.
    """
    lo, hi = box_tensors(bbox)
    res = (
        (int(resolution),) * 3 if isinstance(resolution, int) else tuple(int(r) for r in resolution)
    )
    if len(res) != 3 or min(res) < 2:
        raise ValueError(f"resolution must be >= 2 nodes per axis, got {resolution}")
    axes = [torch.linspace(float(lo[a]), float(hi[a]), res[a], dtype=_F64) for a in range(3)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    out: dict[str, list[torch.Tensor]] = {"sigma_t": [], "albedo": [], "emission": []}
    for start in range(0, points.shape[0], chunk):
        values = fn(points[start : start + chunk])
        unknown = set(values) - set(out)
        if unknown or "sigma_t" not in values:
            raise ValueError(
                f"fn must return sigma_t (+ albedo, emission), got keys {sorted(values)}"
            )
        n = min(chunk, points.shape[0] - start)
        sigma_t = torch.as_tensor(values["sigma_t"], dtype=_F64)
        out["sigma_t"].append(sigma_t.reshape(n, -1))
        for key in ("albedo", "emission"):
            v = values.get(key)
            out[key].append(
                torch.zeros(n, 3, dtype=_F64)
                if v is None
                else torch.as_tensor(v, dtype=_F64).reshape(n, 3)
            )
    sigma_t = torch.cat(out["sigma_t"]).clamp_min(0.0)
    density = sigma_t.reshape(*res) if sigma_t.shape[1] == 1 else sigma_t.reshape(*res, 3)
    albedo = torch.cat(out["albedo"]).reshape(*res, 3)
    emission = torch.cat(out["emission"]).reshape(*res, 3)
    return GridMedium(
        density,
        (lo, hi),
        albedo=albedo,
        emission=emission,
        g=g,
        majorant_resolution=majorant_resolution,
    )
