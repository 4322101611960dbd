"""Volumes: participating media, as a Gaussian mixture, an fBm cloud or SDF shapes made density.

``volumes:`` lists media chosen by ``type:``; each is emissive, absorbing and (with a non-zero
``albedo``) scattering. Gaussian mixtures are rendered exactly; clouds and SDF volumes are baked
to a density grid over the scene box, which is then their ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .shapes import SdfShapeSpec
from .values import Vec3, check_color

__all__ = ["CloudVolume", "GaussianBlobSpec", "GaussiansVolume", "SdfVolume", "VolumeSpec"]


@dataclass(kw_only=True)
class _MediumOptics:
    albedo: Vec3 = (0.0, 0.0, 0.0)
    """Single-scattering albedo ``sigma_s / sigma_t`` (0 = purely absorbing/emitting)."""
    g: float = 0.0
    """Henyey-Greenstein asymmetry in (-1, 1) (path tracing)."""

    def _check_optics(self) -> None:
        check_color("albedo", self.albedo, upper=1.0)
        if not -1.0 < self.g < 1.0:
            raise ValueError(f"g must be in (-1, 1), got {self.g}")


@dataclass(kw_only=True)
class GaussianBlobSpec:
    """One explicit Gaussian blob."""

    center: Vec3
    """Blob centre."""
    radius: float
    """Standard deviation (scene units)."""
    peak_density: float
    """Density at the centre (1 / scene unit)."""
    color: Vec3 = (1.0, 1.0, 1.0)
    """Linear RGB emission colour."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.peak_density < 0:
            raise ValueError("radius must be > 0 and peak_density >= 0")
        check_color("color", self.color)


@dataclass(kw_only=True)
class GaussiansVolume(_MediumOptics):
    """An isotropic Gaussian mixture: explicit ``blobs`` or ``count`` random ones from a seed.

    Density ``sigma(x) = sum_k peak_k exp(-|x - c_k|^2 / (2 r_k^2))``; emitted radiance is the
    density-weighted mix of the blob colours times ``emission_scale``.
    """

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "gaussians"
    blobs: list[GaussianBlobSpec] | None = None
    """Explicit blobs; when given, the random-generation keys below are not used."""
    count: int = 6
    """Number of random blobs."""
    seed: int | None = None
    """Seed of the random blobs; ``null`` derives one from the scene seed."""
    center: Vec3 = (0.0, 0.0, 0.0)
    """Centre of the ball holding the random blob centres."""
    spread: float = 0.6
    """Radius of that ball."""
    radius_range: tuple[float, float] = (0.15, 0.35)
    """Range of the random blob standard deviations."""
    peak_density_range: tuple[float, float] = (10.0, 30.0)
    """Range of the random peak densities."""
    saturation: float = 0.7
    """HSV saturation of the random colours."""
    emission_scale: float = 1.0
    """Multiplier of the blob colours (emitted radiance)."""

    def __post_init__(self) -> None:
        self._check_optics()
        if self.count < 1 or self.spread < 0:
            raise ValueError("count must be >= 1 and spread >= 0")
        if self.blobs is not None and not self.blobs:
            raise ValueError("blobs must not be empty (omit it for random blobs)")
        if not 0 < self.radius_range[0] <= self.radius_range[1]:
            raise ValueError(f"radius_range must be 0 < min <= max, got {list(self.radius_range)}")
        if not 0 <= self.peak_density_range[0] <= self.peak_density_range[1]:
            raise ValueError("peak_density_range must be 0 <= min <= max")
        if not 0 <= self.saturation <= 1 or self.emission_scale < 0:
            raise ValueError("saturation must be in [0, 1] and emission_scale >= 0")


@dataclass(kw_only=True)
class CloudVolume(_MediumOptics):
    """An fBm cloud: an ellipsoidal falloff eroded by noise, baked to a density grid.

    ``sigma(x) = density * smoothstep(0, edge, 1 - |q| + noise_amplitude * fbm(x))`` with
    ``q = (x - center) / radii``.
    """

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "fbm_cloud"
    center: Vec3 = (0.0, 0.0, 0.0)
    """Cloud centre."""
    radii: Vec3 = (1.0, 1.0, 0.7)
    """Semi-axes of the ellipsoidal envelope."""
    density: float = 20.0
    """Density of the cloud's core (1 / scene unit)."""
    edge: float = 0.3
    """Width of the smooth density ramp at the boundary (in envelope units)."""
    noise_amplitude: float = 0.6
    """Strength of the fBm erosion."""
    frequency: float = 1.5
    """fBm cells per scene unit (first octave)."""
    octaves: int = 5
    """fBm octaves."""
    lacunarity: float = 2.0
    """fBm frequency ratio."""
    gain: float = 0.5
    """fBm amplitude ratio."""
    emission: Vec3 = (0.0, 0.0, 0.0)
    """Emitted radiance per unit density (linear RGB)."""
    resolution: int = 64
    """Voxels per axis of the baked grid (over the scene box)."""
    seed: int | None = None
    """Noise seed; ``null`` derives one from the scene seed."""

    def __post_init__(self) -> None:
        self._check_optics()
        check_color("emission", self.emission)
        if min(self.radii) <= 0 or self.density < 0 or self.edge <= 0:
            raise ValueError("radii and edge must be > 0 and density >= 0")
        if self.octaves < 1 or self.frequency <= 0 or not 2 <= self.resolution <= 512:
            raise ValueError("octaves >= 1, frequency > 0 and resolution in [2, 512] required")


@dataclass(kw_only=True)
class SdfVolume(_MediumOptics):
    """A solid given by signed distances, as density ``sigma = density * sigmoid(-d / softness)``.

    ``d`` is the smooth union (band ``blend``) of the shapes; the density is baked to a grid.
    """

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "sdf"
    shapes: list[SdfShapeSpec]
    """The shapes as signed distances (``nerf.scene.shapes``), ``{shape:
    sphere|box|torus|capsule|cylinder, ...}``; uniform scale only, no mesh-only parameters."""
    blend: float = 0.0
    """Smooth-union band width (0: hard union)."""
    density: float = 50.0
    """Density inside (1 / scene unit)."""
    softness: float = 0.02
    """Width of the boundary's density ramp (scene units)."""
    emission: Vec3 = (0.0, 0.0, 0.0)
    """Emitted radiance per unit density (linear RGB)."""
    resolution: int = 96
    """Voxels per axis of the baked grid (over the scene box)."""

    def __post_init__(self) -> None:
        self._check_optics()
        check_color("emission", self.emission)
        if not self.shapes:
            raise ValueError("shapes must not be empty")
        for index, shape in enumerate(self.shapes):
            scale = shape.transform.scale_vector
            if not np.allclose(scale, scale[0]):
                raise ValueError(f"shapes[{index}]: an SDF takes a uniform scale only")
            mesh_only = shape.mesh_only_settings()
            if mesh_only:
                raise ValueError(
                    f"shapes[{index}]: {', '.join(mesh_only)} set the mesh triangulation, "
                    "which an SDF does not have"
                )
        if self.blend < 0 or self.density < 0 or self.softness <= 0:
            raise ValueError("blend >= 0, density >= 0 and softness > 0 required")
        if not 2 <= self.resolution <= 512:
            raise ValueError(f"resolution must be in [2, 512], got {self.resolution}")


VolumeSpec = GaussiansVolume | CloudVolume | SdfVolume
