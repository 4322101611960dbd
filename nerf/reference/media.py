"""Participating media: absorption, scattering and emission coefficients in world space.

Every medium is zero outside its box ``[bbox_min, bbox_max]`` and exposes, for points ``(N, 3)``:

* ``sigma_a(x), sigma_s(x)``: RGB absorption and scattering coefficients ``(N, 3)`` (1/length);
  the extinction is ``sigma_t = sigma_a + sigma_s``.
* ``emission(x)``: the emitted radiance ``L_e (N, 3)``; the source term of the radiative transfer
  equation is ``sigma_a L_e`` (an absorbing medium at temperature radiates what it absorbs).
* ``phase``: a :class:`~nerf.reference.phase.HenyeyGreenstein` phase function.
* ``majorant_grid()``: a coarse :class:`~nerf.reference.majorant.MajorantGrid` of per-cell bounds
  of ``sigma_t`` for free-flight sampling (delta, spectral, decomposition and ratio tracking live in
  :mod:`nerf.reference.tracking`).
* ``optical_depth(o, d, t0, t1)``: the exact ``int sigma_t ds`` where it has a closed form
  (homogeneous boxes and ellipsoids, Gaussian mixtures; piecewise cubic for
  :class:`~nerf.reference.grid.GridMedium`), else ``NotImplementedError``.
* ``breakpoints(o, d)``: for ``piecewise_cubic`` media (homogeneous, grids), distances
  ``(N, P)`` along the rays between which ``sigma_t`` is a cubic polynomial of the distance
  (a constant for ``piecewise_constant`` ones: homogeneous media).

All computation is float64.
"""

from __future__ import annotations

import math

import torch

from .majorant import MajorantGrid, ray_box
from .phase import HenyeyGreenstein
from .vectors import dot

__all__ = [
    "GaussianMixtureMedium",
    "HomogeneousMedium",
    "Medium",
]

_F64 = torch.float64


def rgb_coefficient(value, name: str) -> torch.Tensor:
    """``value`` (a scalar or an RGB triple) as a ``(3,)`` float64 tensor."""
    t = torch.as_tensor(value, dtype=_F64)
    if t.ndim == 0:
        t = t.expand(3)
    if t.shape != (3,):
        raise ValueError(f"{name} must be a scalar or an RGB triple, got shape {tuple(t.shape)}")
    return t.clone()


def box_tensors(bbox) -> tuple[torch.Tensor, torch.Tensor]:
    lo, hi = (torch.as_tensor(b, dtype=_F64) for b in bbox)
    if lo.shape != (3,) or hi.shape != (3,) or not bool((hi > lo).all()):
        raise ValueError(f"bbox must be ((3,), (3,)) with max > min, got {bbox}")
    return lo.clone(), hi.clone()


class Medium:
    """Base class of media (see the module docstring for the interface)."""

    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    phase: HenyeyGreenstein
    is_gray: bool
    """``True`` when ``sigma_a`` and ``sigma_s`` are the same in all channels (emission may be
    coloured): delta tracking can then carry all three channels on one path."""
    has_analytic_optical_depth: bool = False
    piecewise_cubic: bool = False
    piecewise_constant: bool = False
    """``sigma_t`` along any ray is a polynomial of degree <= 3 between the medium's
    ``breakpoints`` (the path tracer's primary rays are then integrated exactly)."""

    @property
    def bbox(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.bbox_min, self.bbox_max

    def coefficients(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(sigma_a, sigma_s, emission)``, each ``(N, 3)``, at ``points (N, 3)``."""
        raise NotImplementedError

    def sigma_a(self, points: torch.Tensor) -> torch.Tensor:
        return self.coefficients(points)[0]

    def sigma_s(self, points: torch.Tensor) -> torch.Tensor:
        return self.coefficients(points)[1]

    def sigma_t(self, points: torch.Tensor) -> torch.Tensor:
        sigma_a, sigma_s, _ = self.coefficients(points)
        return sigma_a + sigma_s

    def emission(self, points: torch.Tensor) -> torch.Tensor:
        return self.coefficients(points)[2]

    def majorant_grid(self) -> MajorantGrid:
        """The coarse grid of per-cell bounds of ``sigma_t`` (built once, cached)."""
        if getattr(self, "_majorant", None) is None:
            self._majorant = self._build_majorant()
        return self._majorant

    def _build_majorant(self) -> MajorantGrid:
        raise NotImplementedError

    def optical_depth(
        self, origins: torch.Tensor, directions: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor
    ) -> torch.Tensor:
        """Exact ``int_{t0}^{t1} sigma_t ds`` per channel.

        Args:
            origins, directions: ``(N, 3)`` rays with unit directions.
            t0: ``(N,)`` start distance.
            t1: ``(N, M)`` end distances (``>= t0``).

        Returns:
            ``(N, M, 3)`` optical depths.
        """
        raise NotImplementedError(f"{type(self).__name__} has no closed-form optical depth")

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """``(N,)`` whether ``points (N, 3)`` lie in the medium's support (its box here)."""
        return ((points >= self.bbox_min) & (points <= self.bbox_max)).all(-1)

    def native_form(self):
        """``(kind, values (9,), shape (7,), nodes)`` for the native volume walks
        (:mod:`nerf.reference.native`; the C ``Medium`` documents the fields), or ``None`` where
        the medium has no C form and the walks stay in PyTorch."""
        return None

    def emits(self) -> bool:
        """Whether the medium may emit light (one without a C form is assumed to)."""
        form = self.native_form()
        if form is None:
            return True
        kind, values, shape, data = form
        if any(v != 0.0 for v in values[6:9]):
            return True
        grid = kind == 2 and shape[5] >= 0
        return grid and bool((data[..., shape[5] : shape[5] + 3] != 0).any())


class HomogeneousMedium(Medium):
    """Constant coefficients inside a box, or inside the ellipsoid inscribed in it.

    Args:
        sigma_a, sigma_s: absorption and scattering coefficients (scalar or RGB, 1/length).
        emission: emitted radiance ``L_e`` (RGB).
        g: Henyey–Greenstein asymmetry.
        bbox: ``(min (3,), max (3,))``.
        shape: ``"box"`` fills the box; ``"ellipsoid"`` fills the ellipsoid inscribed in it (a
            sphere when the box is a cube), whose chord lengths are analytic too.
    """

    has_analytic_optical_depth = True
    piecewise_cubic = True
    piecewise_constant = True

    def __init__(
        self,
        sigma_a,
        sigma_s,
        emission=(0.0, 0.0, 0.0),
        g: float = 0.0,
        bbox=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        shape: str = "box",
    ) -> None:
        if shape not in ("box", "ellipsoid"):
            raise ValueError(f"shape must be 'box' or 'ellipsoid', got {shape!r}")
        self._sigma_a = rgb_coefficient(sigma_a, "sigma_a")
        self._sigma_s = rgb_coefficient(sigma_s, "sigma_s")
        self._emission = rgb_coefficient(emission, "emission")
        if bool((self._sigma_a < 0).any() or (self._sigma_s < 0).any()):
            raise ValueError("sigma_a and sigma_s must be non-negative")
        self.bbox_min, self.bbox_max = box_tensors(bbox)
        self.shape = shape
        self.phase = HenyeyGreenstein(g)
        self.is_gray = bool(
            (self._sigma_a == self._sigma_a[0]).all() and (self._sigma_s == self._sigma_s[0]).all()
        )
        self._center = 0.5 * (self.bbox_min + self.bbox_max)
        self._radii = 0.5 * (self.bbox_max - self.bbox_min)

    def __repr__(self) -> str:
        return (
            f"HomogeneousMedium(sigma_a={self._sigma_a.tolist()}, sigma_s={self._sigma_s.tolist()},"
            f" shape={self.shape!r})"
        )

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        if self.shape == "box":
            return super().contains(points)
        u = (points - self._center) / self._radii
        return dot(u, u) <= 1.0

    def sigma_t_constant(self) -> torch.Tensor:
        """``(3,)`` the extinction inside the medium."""
        return self._sigma_a + self._sigma_s

    def native_form(self):
        values = torch.cat([self._sigma_a, self._sigma_s, self._emission]).tolist()
        return (0 if self.shape == "box" else 1), values, None, None

    def coefficients(self, points):
        inside = self.contains(points)[:, None].to(_F64)
        return (
            inside * self._sigma_a,
            inside * self._sigma_s,
            inside * self._emission,
        )

    def chord(
        self, origins: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(t_in, t_out)`` of the medium's boundary along the rays (``t_in >= t_out``: miss)."""
        if self.shape == "box":
            return ray_box(origins, directions, self.bbox_min, self.bbox_max)
        o = (origins - self._center) / self._radii
        d = directions / self._radii
        a = dot(d, d)
        b = dot(o, d)
        c = dot(o, o) - 1.0
        disc = b * b - a * c
        root = disc.clamp_min(0.0).sqrt()
        t_in = torch.where(disc > 0, (-b - root) / a, torch.inf)
        t_out = torch.where(disc > 0, (-b + root) / a, -torch.inf)
        return t_in, t_out

    def breakpoints(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """``(N, 2)`` the chord's ends: ``sigma_t`` is constant between them."""
        return torch.stack(self.chord(origins, directions), 1)

    def optical_depth(self, origins, directions, t0, t1):
        t_in, t_out = self.chord(origins, directions)
        lo = torch.maximum(t0, t_in)[:, None]
        length = (torch.minimum(t1, t_out[:, None]) - lo).clamp_min(0.0)  # (N, M)
        return length[..., None] * (self._sigma_a + self._sigma_s)

    def _build_majorant(self) -> MajorantGrid:
        sigma_t = self._sigma_a + self._sigma_s
        hi, lo = float(sigma_t.max()), float(sigma_t.min())
        if self.shape == "box":
            one = torch.ones(1, 1, 1, dtype=_F64)
            return MajorantGrid(self.bbox_min, self.bbox_max, hi * one, lo * one)
        r = 8
        edges = torch.linspace(-1.0, 1.0, r + 1, dtype=_F64)  # normalised ellipsoid coordinates
        near = torch.where(
            edges[:-1] * edges[1:] <= 0, 0.0, torch.minimum(edges[:-1].abs(), edges[1:].abs())
        )
        far = torch.maximum(edges[:-1].abs(), edges[1:].abs())
        near2 = near[:, None, None] ** 2 + near[None, :, None] ** 2 + near[None, None, :] ** 2
        far2 = far[:, None, None] ** 2 + far[None, :, None] ** 2 + far[None, None, :] ** 2
        majorant = torch.where(near2 <= 1.0 + 1e-9, hi, 0.0)
        minorant = torch.where(far2 <= 1.0, lo, 0.0)
        return MajorantGrid(self.bbox_min, self.bbox_max, majorant, minorant)


class GaussianMixtureMedium(Medium):
    """A sum of isotropic Gaussian blobs of density, each with its own emitted colour.

    ``sigma_t(x) = sum_k a_k exp(-|x - mu_k|^2 / (2 r_k^2))`` (gray), the emitted radiance is the
    density-weighted colour ``L_e(x) = sum_k a_k G_k(x) c_k / sigma_t(x)``, so the source term is
    ``(1 - albedo) sum_k a_k G_k(x) c_k``; with the default ``albedo = 0`` this is exactly NeRF's
    emission-absorption model ``sigma(x) c(x)``. The density is cut to zero outside ``bbox``
    (default: ``mu_k +- cutoff r_k``), and the optical depth is exact with ``erf``:

        int_{t0}^{t1} a G(o + s d) ds = a exp(-b^2 / (2 r^2)) r sqrt(pi / 2)
                                        [erf((t1 - s_c) / (sqrt 2 r)) - erf((t0 - s_c) / (sqrt 2 r))]

    with ``s_c = (mu - o) . d`` the closest approach and ``b`` the distance of ``mu`` to the ray.

    Args:
        centers: ``(K, 3)``; radii: ``(K,)`` standard deviations; peak_densities: ``(K,)``;
        colors: ``(K, 3)`` emitted radiance per blob; albedo: RGB scattering albedo.
    """

    has_analytic_optical_depth = True

    def __init__(
        self,
        centers,
        radii,
        peak_densities,
        colors,
        albedo=(0.0, 0.0, 0.0),
        g: float = 0.0,
        bbox=None,
        cutoff: float = 6.0,
        majorant_resolution: int = 16,
    ) -> None:
        self.centers = torch.as_tensor(centers, dtype=_F64).reshape(-1, 3)
        k = self.centers.shape[0]
        self.radii = torch.as_tensor(radii, dtype=_F64).reshape(-1)
        self.peaks = torch.as_tensor(peak_densities, dtype=_F64).reshape(-1)
        self.colors = torch.as_tensor(colors, dtype=_F64).reshape(-1, 3)
        if not (self.radii.shape == self.peaks.shape == (k,) and self.colors.shape == (k, 3)):
            raise ValueError(
                f"centers {tuple(self.centers.shape)}, radii {tuple(self.radii.shape)}, peaks "
                f"{tuple(self.peaks.shape)} and colors {tuple(self.colors.shape)} disagree on K"
            )
        if bool((self.radii <= 0).any() or (self.peaks < 0).any()):
            raise ValueError("radii must be positive and peak densities non-negative")
        self.albedo = rgb_coefficient(albedo, "albedo")
        self.phase = HenyeyGreenstein(g)
        self.is_gray = bool((self.albedo == self.albedo[0]).all())
        if bbox is None:
            pad = cutoff * self.radii[:, None]
            bbox = ((self.centers - pad).amin(0), (self.centers + pad).amax(0))
        self.bbox_min, self.bbox_max = box_tensors(bbox)
        self.majorant_resolution = int(majorant_resolution)

    def __repr__(self) -> str:
        return f"GaussianMixtureMedium(K={self.centers.shape[0]})"

    def emits(self) -> bool:
        return bool((self.colors > 0).any()) and bool((self.albedo < 1).any())

    def _blobs(self, points: torch.Tensor) -> torch.Tensor:
        """``a_k G_k(x)`` of shape ``(N, K)`` (zero outside the box)."""
        d2 = torch.cdist(points, self.centers).square()
        g = self.peaks * torch.exp(-d2 / (2.0 * self.radii**2))
        return g * self.contains(points)[:, None]

    def coefficients(self, points):
        g = self._blobs(points)
        sigma = g.sum(-1, keepdim=True)  # (N, 1)
        colour = (g @ self.colors) / sigma.clamp_min(1e-300)
        sigma_t = sigma.expand(-1, 3)
        sigma_s = sigma_t * self.albedo
        return sigma_t - sigma_s, sigma_s, colour

    def source(self, points: torch.Tensor) -> torch.Tensor:
        """``sigma_a L_e = (1 - albedo) sum_k a_k G_k c_k``, ``(N, 3)``."""
        return (self._blobs(points) @ self.colors) * (1.0 - self.albedo)

    def optical_depth(self, origins, directions, t0, t1):
        t_in, t_out = ray_box(origins, directions, self.bbox_min, self.bbox_max)
        lo = torch.maximum(t0, t_in)  # (N,)
        hi = torch.minimum(t1, t_out[:, None]).clamp_min(lo[:, None])  # (N, M)
        rel = self.centers[None] - origins[:, None]  # (N, K, 3)
        s_c = dot(rel, directions[:, None])  # (N, K)
        b2 = dot(rel, rel) - s_c * s_c
        scale = math.sqrt(2.0) * self.radii  # (K,)
        amp = self.peaks * torch.exp(-b2.clamp_min(0.0) / (2.0 * self.radii**2))
        amp = amp * self.radii * math.sqrt(math.pi / 2.0)  # (N, K)
        e_hi = torch.erf((hi[:, :, None] - s_c[:, None]) / scale)  # (N, M, K)
        e_lo = torch.erf((lo[:, None, None] - s_c[:, None]) / scale)
        tau = ((e_hi - e_lo) * amp[:, None]).sum(-1)  # (N, M)
        return tau[..., None].expand(*tau.shape, 3)

    def _build_majorant(self) -> MajorantGrid:
        r = self.majorant_resolution
        edges = [
            torch.linspace(float(self.bbox_min[a]), float(self.bbox_max[a]), r + 1, dtype=_F64)
            for a in range(3)
        ]
        near2 = torch.zeros(r, r, r, self.centers.shape[0], dtype=_F64)
        far2 = torch.zeros_like(near2)
        for a in range(3):
            lo, hi = edges[a][:-1, None], edges[a][1:, None]  # (r, 1)
            c = self.centers[None, :, a]  # (1, K)
            near = (lo - c).clamp_min(0.0) + (c - hi).clamp_min(0.0)
            far = torch.maximum((c - lo).abs(), (hi - c).abs())
            shape = [1, 1, 1, -1]
            shape[a] = r
            near2 = near2 + (near**2).reshape(shape)
            far2 = far2 + (far**2).reshape(shape)
        inv = 1.0 / (2.0 * self.radii**2)
        top = (self.peaks * torch.exp(-near2 * inv)).sum(-1) * 1.000001
        bottom = (self.peaks * torch.exp(-far2 * inv)).sum(-1) * 0.999999
        return MajorantGrid(self.bbox_min, self.bbox_max, top, bottom)
