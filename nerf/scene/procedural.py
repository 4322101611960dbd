"""Seeded procedural content as pure torch functions: noise, signed distances, textures, blobs.

Nothing here touches a global random number generator: every random quantity comes from an integer
seed, through :func:`derive_seed` (a hash, stable across machines and Python versions) and a local
``torch.Generator``. The same seed always gives the same values, bit for bit, on one machine.

* Gradient noise is Ken Perlin's *improved noise* (2002): a seeded permutation of 256 lattice
  hashes, 12 cube-edge gradients and the quintic fade ``6t^5 - 15t^4 + 10t^3``. It is zero on the
  integer lattice, C2-continuous, zero-mean, and bounded by 1 in magnitude.
* :func:`fbm` sums octaves of it, each with its own seed, rotation and offset so that the lattice
  zeros of different octaves do not line up; the sum is normalised back into ``[-1, 1]``.
* Signed distances follow the usual conventions (negative inside, exact Euclidean distance
  outside for sphere, box, torus, capsule and capped cylinder).
* Textures are callables ``(points (N, 3), normals (N, 3)) -> (N, 3)`` in world space: solid
  textures, so that they need no UV parameterisation and work on any mesh.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from nerf.reference import native

__all__ = [
    "CheckerTexture",
    "GaussianBlobs",
    "NoiseTexture",
    "derive_seed",
    "fbm",
    "gradient_noise",
    "random_gaussian_blobs",
    "sdf_box",
    "sdf_capsule",
    "sdf_cylinder",
    "sdf_sphere",
    "sdf_to_density",
    "sdf_torus",
    "smooth_union",
]

Vec3 = Sequence[float] | torch.Tensor


# --------------------------------------------------------------------------------------------
# Seeds
# --------------------------------------------------------------------------------------------


def derive_seed(seed: int, *keys: object) -> int:
    """A child seed in ``[0, 2**63)`` from a parent seed and any labels (``"octave", 3``).

    A BLAKE2 hash of the textual keys: stable across runs, machines and Python versions (unlike
    ``hash()``), and independent streams for different labels.
    """
    text = "/".join([str(int(seed)), *(str(k) for k in keys)])
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


# --------------------------------------------------------------------------------------------
# Gradient noise
# --------------------------------------------------------------------------------------------

# The 12 edge midpoints of the cube, Perlin's improved-noise gradient set (each of length sqrt 2).
_GRADIENTS = torch.tensor(
    [
        [1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0],
        [1, 0, 1], [-1, 0, 1], [1, 0, -1], [-1, 0, -1],
        [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1],
    ],
    dtype=torch.float64,
)  # fmt: skip


# Gradient of every hash value (0..255): Perlin's ``hash % 12``.
_GRADIENT_OF_HASH = _GRADIENTS[torch.arange(256) % 12]


@functools.lru_cache(maxsize=64)
def _permutation(seed: int) -> torch.Tensor:
    """The doubled lattice hash table ``(512,)`` for a seed (cached; treat as read-only)."""
    perm = torch.randperm(256, generator=_generator(seed))
    return torch.cat([perm, perm])


def _fade(t: torch.Tensor) -> torch.Tensor:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def gradient_noise(points: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Perlin's improved 3-D gradient noise at ``points``.

    ``n(p) = sum_corners w(p - c) <g(c), p - c>`` over the 8 lattice corners ``c`` of the cell of
    ``p``, with ``g(c)`` a gradient chosen by a seeded hash of ``c`` and ``w`` the product of
    quintic fades. ``n`` is zero at integer points, has zero mean and ``|n| <= 1``.

    Args:
        points: ``(..., 3)`` positions in noise units (one lattice cell per unit).
        seed: selects the hash permutation.

    Returns:
        ``(...)`` noise values, in the dtype of ``points`` (float32 or float64).
    """
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must be (..., 3), got {tuple(points.shape)}")
    dtype = points.dtype if points.is_floating_point() else torch.float32
    p = points.to(torch.float64)
    perm = _permutation(int(seed))
    fast = native.gradient_noise(p, perm) if p.device.type == "cpu" else None
    if fast is not None:  # the same operations in C, bit for bit
        return fast.to(dtype)
    cell = torch.floor(p)
    frac = p - cell  # (..., 3) in [0, 1)
    index = cell.to(torch.int64) & 255
    fade = _fade(frac)
    xi, yi, zi = index.unbind(-1)
    fx, fy, fz = fade.unbind(-1)
    ox, oy, oz = frac.unbind(-1)
    # The lattice hash level by level (x, then y, then z): 14 gathers for the 8 corners.
    hx = [perm[xi + dx] for dx in (0, 1)]
    hxy = [perm[hx[dx] + yi + dy] for dy in (0, 1) for dx in (0, 1)]  # index dx + 2 dy
    result = torch.zeros(p.shape[:-1], dtype=torch.float64)
    for corner in range(8):
        dx, dy, dz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        hashed = perm[hxy[dx + 2 * dy] + zi + dz]
        g = _GRADIENT_OF_HASH[hashed]  # (..., 3); the gradients' entries are 0 and +-1
        # <g, p - c> with exact products, so the order of the three terms cannot matter.
        dot = g[..., 0] * (ox - dx) + g[..., 1] * (oy - dy) + g[..., 2] * (oz - dz)
        weight = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy) * (fz if dz else 1.0 - fz)
        result = result + weight * dot
    return result.to(dtype)


def _random_rotation(seed: int) -> torch.Tensor:
    """A rotation matrix ``(3, 3)`` from a seed (QR of a Gaussian matrix, sign-fixed)."""
    a = torch.randn(3, 3, generator=_generator(seed), dtype=torch.float64)
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@functools.lru_cache(maxsize=256)
def _octave(seed: int, k: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Octave ``k`` of :func:`fbm`: ``(R_k^T (3, 3), 256 o_k (3,), noise seed)``, derived from
    ``seed`` once (cached: a texture is evaluated at every surface vertex; treat as read-only)."""
    rotation = _random_rotation(derive_seed(seed, "fbm-rotation", k))
    offset = torch.rand(3, generator=_generator(derive_seed(seed, "fbm-offset", k)))
    return (
        rotation.T.contiguous(),
        256.0 * offset.to(torch.float64),
        derive_seed(seed, "fbm-octave", k),
    )


def fbm(
    points: torch.Tensor,
    seed: int = 0,
    *,
    octaves: int = 5,
    frequency: float = 1.0,
    lacunarity: float = 2.0,
    gain: float = 0.5,
) -> torch.Tensor:
    """Fractional Brownian motion: a normalised sum of octaves of :func:`gradient_noise`.

    ``f(p) = sum_k a_k n_k(R_k (frequency lacunarity^k p) + o_k) / sum_k a_k`` with
    ``a_k = gain^k``; each octave ``k`` has its own seed, rotation ``R_k`` and offset ``o_k``,
    all derived from ``seed``. ``|f| <= 1`` and ``f`` is smooth.

    Args:
        points: ``(..., 3)`` positions (scene units).
        seed: the noise seed.
        octaves: number of octaves, >= 1.
        frequency: lattice cells per scene unit of the first octave.
        lacunarity: frequency ratio between octaves.
        gain: amplitude ratio between octaves.

    Returns:
        ``(...)`` values in ``[-1, 1]``, dtype of ``points``.
    """
    if octaves < 1:
        raise ValueError(f"octaves must be >= 1, got {octaves}")
    dtype = points.dtype if points.is_floating_point() else torch.float32
    p = points.to(torch.float64)
    total = torch.zeros(p.shape[:-1], dtype=torch.float64)
    norm = 0.0
    for k in range(octaves):
        rotation_t, offset, octave_seed = _octave(int(seed), k)
        q = (frequency * lacunarity**k) * p @ rotation_t + offset
        amplitude = gain**k
        total = total + amplitude * gradient_noise(q, octave_seed)
        norm += amplitude
    return (total / norm).to(dtype)


# --------------------------------------------------------------------------------------------
# Signed distance functions (negative inside)
# --------------------------------------------------------------------------------------------


def _vec(value: Vec3, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(value, dtype=like.dtype).reshape(3)


def sdf_sphere(points: torch.Tensor, center: Vec3 = (0, 0, 0), radius: float = 1.0):
    """``d(p) = |p - c| - r``. Args: ``points (..., 3)``. Returns: ``(...)``."""
    return (points - _vec(center, points)).norm(dim=-1) - radius


def sdf_box(points: torch.Tensor, center: Vec3 = (0, 0, 0), half_size: Vec3 = (1, 1, 1)):
    """Exact distance to an axis-aligned box of half extents ``b``.

    ``q = |p - c| - b``; ``d = |max(q, 0)| + min(max_i q_i, 0)``.
    Args: ``points (..., 3)``. Returns: ``(...)``.
    """
    q = (points - _vec(center, points)).abs() - _vec(half_size, points)
    outside = q.clamp_min(0.0).norm(dim=-1)
    inside = q.amax(dim=-1).clamp_max(0.0)
    return outside + inside


def sdf_torus(
    points: torch.Tensor,
    center: Vec3 = (0, 0, 0),
    major_radius: float = 1.0,
    minor_radius: float = 0.25,
):
    """Torus around the z axis (the orientation of ``trimesh.creation.torus``).

    ``d = |(|p_xy| - R, p_z)| - r``. Args: ``points (..., 3)``. Returns: ``(...)``.
    """
    p = points - _vec(center, points)
    ring = p[..., :2].norm(dim=-1) - major_radius
    return torch.stack([ring, p[..., 2]], dim=-1).norm(dim=-1) - minor_radius


def sdf_capsule(points: torch.Tensor, a: Vec3, b: Vec3, radius: float):
    """Distance to the segment ``ab`` minus ``radius``.

    ``h = clamp(<p - a, b - a> / |b - a|^2, 0, 1)``; ``d = |p - a - h (b - a)| - r``.
    Args: ``points (..., 3)``. Returns: ``(...)``.
    """
    a_, b_ = _vec(a, points), _vec(b, points)
    pa, ba = points - a_, b_ - a_
    h = ((pa * ba).sum(-1) / (ba * ba).sum().clamp_min(1e-30)).clamp(0.0, 1.0)
    return (pa - h[..., None] * ba).norm(dim=-1) - radius


def sdf_cylinder(
    points: torch.Tensor, center: Vec3 = (0, 0, 0), radius: float = 1.0, half_height: float = 1.0
):
    """Exact distance to a capped cylinder along z (the orientation of trimesh's cylinder).

    ``q = (|p_xy| - r, |p_z| - h)``; ``d = min(max(q), 0) + |max(q, 0)|``.
    Args: ``points (..., 3)``. Returns: ``(...)``.
    """
    p = points - _vec(center, points)
    q = torch.stack([p[..., :2].norm(dim=-1) - radius, p[..., 2].abs() - half_height], dim=-1)
    return q.amax(dim=-1).clamp_max(0.0) + q.clamp_min(0.0).norm(dim=-1)


def smooth_union(d1: torch.Tensor, d2: torch.Tensor, k: float = 0.1) -> torch.Tensor:
    """Polynomial smooth minimum of two distances, blending over a band of width ``k``.

    ``h = clamp(1/2 + (d2 - d1) / (2k), 0, 1)``; ``d = lerp(d2, d1, h) - k h (1 - h)``.
    ``k = 0`` is the plain union ``min(d1, d2)``. The result is never above ``min(d1, d2)``.
    """
    if k <= 0:
        return torch.minimum(d1, d2)
    h = (0.5 + 0.5 * (d2 - d1) / k).clamp(0.0, 1.0)
    return d2 + (d1 - d2) * h - k * h * (1.0 - h)


def sdf_to_density(distance: torch.Tensor, sigma_max: float, softness: float) -> torch.Tensor:
    """Density of a solid with a soft boundary: ``sigma = sigma_max * sigmoid(-d / eps)``.

    Inside (``d << -eps``) the density approaches ``sigma_max``; at the surface it is half of it.

    Args:
        distance: ``(...)`` signed distances (scene units).
        sigma_max: density deep inside (1 / scene unit), >= 0.
        softness: ``eps``, the boundary width (scene units), > 0.

    Returns:
        ``(...)`` densities (1 / scene unit).
    """
    if softness <= 0:
        raise ValueError(f"softness must be > 0, got {softness}")
    if sigma_max < 0:
        raise ValueError(f"sigma_max must be >= 0, got {sigma_max}")
    return sigma_max * torch.sigmoid(-distance / softness)


# --------------------------------------------------------------------------------------------
# Solid textures (usable as Material.albedo)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckerTexture:
    """A 3-D (solid) checkerboard: ``color_a`` where ``sum_i floor(scale p_i)`` is even.

    Attributes:
        color_a, color_b: linear RGB albedos of the two cell kinds.
        scale: cells per scene unit.
    """

    color_a: tuple[float, float, float] = (0.9, 0.9, 0.9)
    color_b: tuple[float, float, float] = (0.1, 0.1, 0.1)
    scale: float = 4.0

    @property
    def native_checker(self) -> tuple[float, tuple, tuple]:
        """``(scale, color_a, color_b)``: what the reference renderer's compiled surface
        kernels need to evaluate this texture themselves (the same values as ``__call__``)."""

        def clamped(color):  # as Material.albedo_at clamps a texture's values
            return tuple(min(max(float(c), 0.0), 1.0) for c in color)

        return float(self.scale), clamped(self.color_a), clamped(self.color_b)

    def __call__(self, points: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        """Args: ``points (N, 3)`` world positions, ``normals (N, 3)`` (unused). Returns ``(N, 3)``."""
        # A tiny shift keeps faces that lie exactly on cell boundaries (box faces at +-0.5 with an
        # integer scale) away from the floor() discontinuity, so they get one colour, not noise.
        cells = torch.floor(points.to(torch.float64) * self.scale + 1e-4).sum(dim=-1)
        even = torch.remainder(cells, 2.0) < 0.5
        a = torch.tensor(self.color_a, dtype=points.dtype)
        b = torch.tensor(self.color_b, dtype=points.dtype)
        return torch.where(even[..., None], a, b)


@dataclass(frozen=True)
class NoiseTexture:
    """Colour modulated by fBm: ``lerp(color_a, color_b, clamp(1/2 + fbm(p), 0, 1))``.

    Attributes:
        color_a, color_b: linear RGB albedos at fBm = -1 and +1.
        seed: noise seed.
        frequency: lattice cells per scene unit of the first octave.
        octaves: fBm octaves.
    """

    color_a: tuple[float, float, float] = (0.8, 0.3, 0.1)
    color_b: tuple[float, float, float] = (0.95, 0.85, 0.3)
    seed: int = 0
    frequency: float = 3.0
    octaves: int = 4

    def __call__(self, points: torch.Tensor, normals: torch.Tensor | None = None) -> torch.Tensor:
        """Args: ``points (N, 3)`` world positions, ``normals (N, 3)`` (unused). Returns ``(N, 3)``."""
        value = fbm(points, self.seed, octaves=self.octaves, frequency=self.frequency)
        # fBm rarely leaves [-0.5, 0.5]; the slope of 1 (not 1/2) uses the whole colour range.
        t = (0.5 + value).clamp(0.0, 1.0)[..., None]
        a = torch.tensor(self.color_a, dtype=points.dtype)
        b = torch.tensor(self.color_b, dtype=points.dtype)
        return a + (b - a) * t


# --------------------------------------------------------------------------------------------
# Gaussian blobs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GaussianBlobs:
    """Parameters of an isotropic Gaussian mixture density.

    ``sigma(x) = sum_k peak_k exp(-|x - c_k|^2 / (2 r_k^2))``.

    Attributes:
        centers: ``(K, 3)`` blob centres.
        radii: ``(K,)`` standard deviations ``r_k`` (scene units).
        peak_densities: ``(K,)`` densities at the centres (1 / scene unit).
        colors: ``(K, 3)`` linear RGB per blob (emitted colour or albedo).
    """

    centers: torch.Tensor
    radii: torch.Tensor
    peak_densities: torch.Tensor
    colors: torch.Tensor

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """``sigma(points)``: ``(..., 3) -> (...)``."""
        d2 = ((points[..., None, :] - self.centers.to(points.dtype)) ** 2).sum(-1)  # (..., K)
        r2 = self.radii.to(points.dtype) ** 2
        return (self.peak_densities.to(points.dtype) * torch.exp(-0.5 * d2 / r2)).sum(-1)


def _hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    k = torch.stack([(5 + h * 6) % 6, (3 + h * 6) % 6, (1 + h * 6) % 6], dim=-1)
    channel = 1.0 - torch.minimum(k, 4 - k).clamp(0.0, 1.0)
    return v[..., None] * (1.0 - s[..., None] * channel)


def random_gaussian_blobs(
    seed: int,
    count: int,
    *,
    center: Vec3 = (0.0, 0.0, 0.0),
    spread: float = 0.6,
    radius_range: tuple[float, float] = (0.15, 0.35),
    peak_density_range: tuple[float, float] = (10.0, 30.0),
    saturation: float = 0.7,
    value: float = 1.0,
) -> GaussianBlobs:
    """Random blobs from a seed: centres uniform in a ball, radii/peaks uniform in their ranges.

    Colours have uniformly random hues at the given HSV saturation and value.

    Args:
        seed: the only source of randomness.
        count: number of blobs, >= 1.
        center: ``(3,)`` centre of the ball holding the blob centres.
        spread: radius of that ball (scene units).
        radius_range: ``(min, max)`` blob standard deviations.
        peak_density_range: ``(min, max)`` peak densities.
        saturation, value: HSV saturation and value of the colours, in ``[0, 1]``.

    Returns:
        :class:`GaussianBlobs` in float64.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not 0 < radius_range[0] <= radius_range[1]:
        raise ValueError(f"radius_range must be 0 < min <= max, got {radius_range}")
    if not 0 <= peak_density_range[0] <= peak_density_range[1]:
        raise ValueError(f"peak_density_range must be 0 <= min <= max, got {peak_density_range}")
    g = _generator(derive_seed(seed, "gaussian-blobs"))
    f64 = torch.float64
    direction = torch.randn(count, 3, generator=g, dtype=f64)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    distance = spread * torch.rand(count, generator=g, dtype=f64) ** (1.0 / 3.0)
    centers = torch.as_tensor(center, dtype=f64) + distance[:, None] * direction
    lo, hi = radius_range
    radii = lo + (hi - lo) * torch.rand(count, generator=g, dtype=f64)
    lo, hi = peak_density_range
    peaks = lo + (hi - lo) * torch.rand(count, generator=g, dtype=f64)
    hue = torch.rand(count, generator=g, dtype=f64)
    colors = _hsv_to_rgb(hue, torch.full_like(hue, saturation), torch.full_like(hue, value))
    return GaussianBlobs(centers, radii, peaks, colors)
