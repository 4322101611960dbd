"""The scene description: typed dataclasses loaded strictly from YAML.

A scene file lists volumes (emission-absorption or scattering media), surfaces (meshes with
materials), lights, an environment, the camera rig and the render settings::

    seed: 0
    volumes:
      - type: gaussians        # emissive blobs, exact analytic ground truth
        count: 6
    surfaces:
      - shape: icosphere
        radius: 0.4
        transform: {translate: [0, 0, 0.2]}
        material: {kind: diffuse, albedo: {type: checker, scale: 6}}
    lights:
      - {type: directional, direction: [-1, -1, -2], irradiance: [3, 3, 3]}
    environment: {type: gradient, top: [0.4, 0.5, 0.8], bottom: [0.3, 0.3, 0.3]}
    camera: {resolution: 100, views: {train: 100, val: 10, test: 20}}
    render: {integrator: path, spp: 16}

Loading is strict: an unknown key is an error naming the key, the nearest valid key and the file;
a value of the wrong type or out of range likewise (:class:`SceneError`, a ``ValueError``).
Tagged unions are chosen by a key (``type:`` for volumes, lights, environments and textures,
``shape:`` for surfaces and SDF primitives).

:func:`resolve` applies command-line overrides and replaces every unset seed by one derived from
the scene seed, so the resolved description (written next to a dataset) reproduces it exactly.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import yaml

from nerf.errors import SceneError

from .procedural import derive_seed
from .rig import RigConfig

__all__ = [
    "BoxSurface",
    "CapsuleSurface",
    "CheckerSpec",
    "CloudVolume",
    "CylinderSurface",
    "DirectionalLightSpec",
    "GaussianBlobSpec",
    "GaussiansVolume",
    "GradientEnvironment",
    "GroundTruthConfig",
    "IcosphereSurface",
    "MaterialSpec",
    "MeshSurface",
    "NoiseSpec",
    "PointLightSpec",
    "RenderConfig",
    "SceneDescription",
    "SceneError",
    "SdfBox",
    "SdfCapsule",
    "SdfCylinder",
    "SdfSphere",
    "SdfTorus",
    "SdfVolume",
    "TorusSurface",
    "Transform",
    "UniformEnvironment",
    "load_scene_description",
    "parse_scene_description",
    "resolve",
    "scene_to_dict",
    "scene_to_yaml",
]

Vec3 = tuple[float, float, float]


# --------------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------------


def _check_color(name: str, value: Vec3, *, upper: float | None = None) -> None:
    if any(not math.isfinite(c) or c < 0 for c in value):
        raise ValueError(f"{name} must be finite and >= 0, got {list(value)}")
    if upper is not None and any(c > upper for c in value):
        raise ValueError(f"{name} must be <= {upper}, got {list(value)}")


def _euler_xyz_matrix(degrees: Vec3) -> np.ndarray:
    """Rotation about x, then y, then z (extrinsic), ``R = Rz Ry Rx``; ``(3, 3)`` float64."""
    ax, ay, az = (math.radians(a) for a in degrees)
    cx, sx, cy, sy, cz, sz = (
        math.cos(ax),
        math.sin(ax),
        math.cos(ay),
        math.sin(ay),
        math.cos(az),
        math.sin(az),
    )
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(kw_only=True)
class Transform:
    """Object-to-world placement: scale, then rotate, then translate."""

    translate: Vec3 = (0.0, 0.0, 0.0)
    """World position of the object's origin."""
    rotate: Vec3 = (0.0, 0.0, 0.0)
    """Euler angles in degrees about world x, then y, then z."""
    scale: float | Vec3 = 1.0
    """Uniform scale, or per-axis ``[sx, sy, sz]``."""

    def __post_init__(self) -> None:
        scale = (self.scale,) * 3 if isinstance(self.scale, float | int) else self.scale
        if any(s <= 0 for s in scale):
            raise ValueError(f"scale must be > 0, got {self.scale}")

    @property
    def scale_vector(self) -> np.ndarray:
        """``(3,)`` per-axis scale."""
        if isinstance(self.scale, float | int):
            return np.full(3, float(self.scale))
        return np.asarray(self.scale, dtype=np.float64)

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` rotation matrix."""
        return _euler_xyz_matrix(self.rotate)

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 object-to-world matrix ``[R diag(s) | t]``."""
        m = np.eye(4)
        m[:3, :3] = self.rotation * self.scale_vector[None, :]
        m[:3, 3] = self.translate
        return m


# --------------------------------------------------------------------------------------------
# Materials and textures
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class CheckerSpec:
    """A solid 3-D checker albedo (``nerf.scene.procedural.CheckerTexture``)."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "checker"
    color_a: Vec3 = (0.9, 0.9, 0.9)
    """Linear RGB albedo of the even cells."""
    color_b: Vec3 = (0.1, 0.1, 0.1)
    """Linear RGB albedo of the odd cells."""
    scale: float = 4.0
    """Cells per scene unit."""

    def __post_init__(self) -> None:
        _check_color("color_a", self.color_a, upper=1.0)
        _check_color("color_b", self.color_b, upper=1.0)
        if self.scale <= 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")


@dataclass(kw_only=True)
class NoiseSpec:
    """An fBm-modulated albedo (``nerf.scene.procedural.NoiseTexture``)."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "noise"
    color_a: Vec3 = (0.8, 0.3, 0.1)
    """Linear RGB albedo at low noise values."""
    color_b: Vec3 = (0.95, 0.85, 0.3)
    """Linear RGB albedo at high noise values."""
    frequency: float = 3.0
    """Noise lattice cells per scene unit."""
    octaves: int = 4
    """fBm octaves."""
    seed: int | None = None
    """Noise seed; ``null`` derives one from the scene seed."""

    def __post_init__(self) -> None:
        _check_color("color_a", self.color_a, upper=1.0)
        _check_color("color_b", self.color_b, upper=1.0)
        if self.frequency <= 0 or self.octaves < 1:
            raise ValueError("frequency must be > 0 and octaves >= 1")


@dataclass(kw_only=True)
class MaterialSpec:
    """A surface material."""

    kind: Literal["diffuse", "glossy"] = "diffuse"
    """``diffuse`` (Lambertian) or ``glossy`` (diffuse base plus a microfacet lobe)."""
    albedo: Vec3 | CheckerSpec | NoiseSpec = (0.8, 0.8, 0.8)
    """Diffuse albedo: a linear RGB constant or a texture ``{type: checker|noise, ...}``."""
    specular: float = 0.04
    """Reflectance of the glossy lobe at normal incidence (glossy only)."""
    roughness: float = 0.3
    """Microfacet roughness in (0, 1] (glossy only)."""
    emission: Vec3 = (0.0, 0.0, 0.0)
    """Emitted radiance (linear RGB); non-zero makes the surface an area light."""

    def __post_init__(self) -> None:
        if isinstance(self.albedo, tuple):
            _check_color("albedo", self.albedo, upper=1.0)
        _check_color("emission", self.emission)
        if not 0.0 <= self.specular <= 1.0:
            raise ValueError(f"specular must be in [0, 1], got {self.specular}")
        if not 0.0 < self.roughness <= 1.0:
            raise ValueError(f"roughness must be in (0, 1], got {self.roughness}")


# --------------------------------------------------------------------------------------------
# Surfaces (trimesh meshes)
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class _SurfaceBase:
    TAG_KEY: ClassVar[str] = "shape"
    transform: Transform = field(default_factory=Transform)
    """Placement of the mesh."""
    material: MaterialSpec = field(default_factory=MaterialSpec)
    """The surface material."""


@dataclass(kw_only=True)
class IcosphereSurface(_SurfaceBase):
    """``trimesh.creation.icosphere`` centred at the origin."""

    TAG: ClassVar[str] = "icosphere"
    radius: float = 0.5
    """Sphere radius."""
    subdivisions: int = 3
    """Icosahedron subdivisions (3 gives 1280 faces)."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or not 0 <= self.subdivisions <= 6:
            raise ValueError("radius must be > 0 and subdivisions in [0, 6]")


@dataclass(kw_only=True)
class BoxSurface(_SurfaceBase):
    """``trimesh.creation.box`` centred at the origin."""

    TAG: ClassVar[str] = "box"
    size: Vec3 = (1.0, 1.0, 1.0)
    """Full extents along x, y, z."""

    def __post_init__(self) -> None:
        if min(self.size) <= 0:
            raise ValueError(f"size must be > 0, got {list(self.size)}")


@dataclass(kw_only=True)
class TorusSurface(_SurfaceBase):
    """``trimesh.creation.torus`` around the z axis."""

    TAG: ClassVar[str] = "torus"
    major_radius: float = 0.5
    """Distance from the centre to the tube's centre line."""
    minor_radius: float = 0.15
    """Tube radius."""
    major_sections: int = 48
    """Segments around the ring."""
    minor_sections: int = 24
    """Segments around the tube."""

    def __post_init__(self) -> None:
        if not 0 < self.minor_radius < self.major_radius:
            raise ValueError("need 0 < minor_radius < major_radius")
        if self.major_sections < 3 or self.minor_sections < 3:
            raise ValueError("sections must be >= 3")


@dataclass(kw_only=True)
class CapsuleSurface(_SurfaceBase):
    """``trimesh.creation.capsule`` along z: a cylinder of length ``height`` with round caps."""

    TAG: ClassVar[str] = "capsule"
    radius: float = 0.25
    """Radius of the cylinder and caps."""
    height: float = 0.5
    """Distance between the two cap centres (total length is ``height + 2 radius``)."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.height < 0:
            raise ValueError("radius must be > 0 and height >= 0")


@dataclass(kw_only=True)
class CylinderSurface(_SurfaceBase):
    """``trimesh.creation.cylinder`` along z, centred at the origin."""

    TAG: ClassVar[str] = "cylinder"
    radius: float = 0.3
    """Cylinder radius."""
    height: float = 0.8
    """Full height."""
    sections: int = 48
    """Segments around the axis."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.height <= 0 or self.sections < 3:
            raise ValueError("radius and height must be > 0 and sections >= 3")


@dataclass(kw_only=True)
class MeshSurface(_SurfaceBase):
    """A mesh file (OBJ, PLY, STL, ... anything ``trimesh.load`` reads)."""

    TAG: ClassVar[str] = "mesh"
    path: str
    """The mesh file, relative to the scene YAML (resolved to an absolute path on load)."""
    fit: float | None = None
    """If set, recentre the mesh at the origin and scale its largest extent to this size."""

    def __post_init__(self) -> None:
        if not self.path:
            raise ValueError("path must not be empty")
        if self.fit is not None and self.fit <= 0:
            raise ValueError(f"fit must be > 0, got {self.fit}")


SurfaceSpec = (
    IcosphereSurface | BoxSurface | TorusSurface | CapsuleSurface | CylinderSurface | MeshSurface
)


# --------------------------------------------------------------------------------------------
# Volumes
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class _MediumOptics:
    albedo: Vec3 = (0.0, 0.0, 0.0)
    """Single-scattering albedo ``sigma_s / sigma_t`` (0 = purely absorbing/emitting)."""
    g: float = 0.0
    """Henyey-Greenstein asymmetry in (-1, 1) (path tracing)."""

    def _check_optics(self) -> None:
        _check_color("albedo", self.albedo, upper=1.0)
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
        _check_color("color", self.color)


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
        _check_color("emission", self.emission)
        if min(self.radii) <= 0 or self.density < 0 or self.edge <= 0:
            raise ValueError("radii and edge must be > 0 and density >= 0")
        if self.octaves < 1 or self.frequency <= 0 or not 2 <= self.resolution <= 512:
            raise ValueError("octaves >= 1, frequency > 0 and resolution in [2, 512] required")


@dataclass(kw_only=True)
class _SdfBase:
    TAG_KEY: ClassVar[str] = "shape"
    transform: Transform = field(default_factory=Transform)
    """Placement (rotation and translation; scale must be uniform)."""

    def _check_uniform(self) -> None:
        s = self.transform.scale_vector
        if not np.allclose(s, s[0]):
            raise ValueError("SDF primitives take a uniform scale only")


@dataclass(kw_only=True)
class SdfSphere(_SdfBase):
    """Sphere of ``radius`` at the origin."""

    TAG: ClassVar[str] = "sphere"
    radius: float = 0.5
    """Sphere radius."""

    def __post_init__(self) -> None:
        self._check_uniform()
        if self.radius <= 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")


@dataclass(kw_only=True)
class SdfBox(_SdfBase):
    """Box of full extents ``size`` centred at the origin."""

    TAG: ClassVar[str] = "box"
    size: Vec3 = (1.0, 1.0, 1.0)
    """Full extents along x, y, z."""

    def __post_init__(self) -> None:
        self._check_uniform()
        if min(self.size) <= 0:
            raise ValueError(f"size must be > 0, got {list(self.size)}")


@dataclass(kw_only=True)
class SdfTorus(_SdfBase):
    """Torus around the z axis."""

    TAG: ClassVar[str] = "torus"
    major_radius: float = 0.5
    """Ring radius."""
    minor_radius: float = 0.15
    """Tube radius."""

    def __post_init__(self) -> None:
        self._check_uniform()
        if not 0 < self.minor_radius < self.major_radius:
            raise ValueError("need 0 < minor_radius < major_radius")


@dataclass(kw_only=True)
class SdfCapsule(_SdfBase):
    """Capsule along z: segment from ``-height/2`` to ``+height/2``, inflated by ``radius``."""

    TAG: ClassVar[str] = "capsule"
    radius: float = 0.25
    """Radius."""
    height: float = 0.5
    """Length of the core segment."""

    def __post_init__(self) -> None:
        self._check_uniform()
        if self.radius <= 0 or self.height < 0:
            raise ValueError("radius must be > 0 and height >= 0")


@dataclass(kw_only=True)
class SdfCylinder(_SdfBase):
    """Capped cylinder along z."""

    TAG: ClassVar[str] = "cylinder"
    radius: float = 0.3
    """Radius."""
    height: float = 0.8
    """Full height."""

    def __post_init__(self) -> None:
        self._check_uniform()
        if self.radius <= 0 or self.height <= 0:
            raise ValueError("radius and height must be > 0")


SdfShapeSpec = SdfSphere | SdfBox | SdfTorus | SdfCapsule | SdfCylinder


@dataclass(kw_only=True)
class SdfVolume(_MediumOptics):
    """A solid given by signed distances, as density ``sigma = density * sigmoid(-d / softness)``.

    ``d`` is the smooth union (band ``blend``) of the shapes; the density is baked to a grid.
    """

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "sdf"
    shapes: list[SdfShapeSpec]
    """The primitives, ``{shape: sphere|box|torus|capsule|cylinder, ...}``."""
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
        _check_color("emission", self.emission)
        if not self.shapes:
            raise ValueError("shapes must not be empty")
        if self.blend < 0 or self.density < 0 or self.softness <= 0:
            raise ValueError("blend >= 0, density >= 0 and softness > 0 required")
        if not 2 <= self.resolution <= 512:
            raise ValueError(f"resolution must be in [2, 512], got {self.resolution}")


VolumeSpec = GaussiansVolume | CloudVolume | SdfVolume


# --------------------------------------------------------------------------------------------
# Lights and environment
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class PointLightSpec:
    """An isotropic point light."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "point"
    position: Vec3
    """World position."""
    intensity: Vec3 = (10.0, 10.0, 10.0)
    """Radiant intensity (linear RGB, per steradian)."""

    def __post_init__(self) -> None:
        _check_color("intensity", self.intensity)


@dataclass(kw_only=True)
class DirectionalLightSpec:
    """A distant light (the sun)."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "directional"
    direction: Vec3 = (-0.5, -0.3, -1.0)
    """Direction the light travels in (from the light towards the scene); normalised on use."""
    irradiance: Vec3 = (3.0, 3.0, 3.0)
    """Irradiance on a surface facing the light (linear RGB)."""

    def __post_init__(self) -> None:
        _check_color("irradiance", self.irradiance)
        if math.hypot(*self.direction) == 0:
            raise ValueError("direction must be non-zero")


LightSpec = PointLightSpec | DirectionalLightSpec


@dataclass(kw_only=True)
class UniformEnvironment:
    """Constant radiance from every direction."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "uniform"
    color: Vec3 = (0.0, 0.0, 0.0)
    """Linear RGB radiance."""

    def __post_init__(self) -> None:
        _check_color("color", self.color)


@dataclass(kw_only=True)
class GradientEnvironment:
    """A sky: radiance linear in the direction's height, ``bottom`` (looking down) to ``top`` (+z)."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = "gradient"
    top: Vec3 = (0.35, 0.5, 0.9)
    """Radiance seen looking straight up (linear RGB)."""
    bottom: Vec3 = (0.2, 0.2, 0.2)
    """Radiance seen looking straight down (linear RGB)."""

    def __post_init__(self) -> None:
        _check_color("top", self.top)
        _check_color("bottom", self.bottom)


EnvironmentSpec = UniformEnvironment | GradientEnvironment


# --------------------------------------------------------------------------------------------
# Render settings and the whole scene
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class RenderConfig:
    """How the reference renderer makes the images."""

    integrator: Literal["emission_absorption", "path"] = "emission_absorption"
    """``emission_absorption`` (deterministic quadrature) or ``path`` (Monte Carlo)."""
    spp: int = 16
    """Samples per pixel of the training views (path tracing)."""
    eval_spp: int | None = None
    """Samples per pixel of the val and test views; ``null`` means ``4 * spp``. Evaluation
    images are the yardstick: their Monte Carlo noise caps the PSNR any model can score against
    them (the noise of training views is averaged out by the model), so they get more samples."""
    pixel_samples: int | None = None
    """Rays per pixel, each through a uniformly random point of the pixel: the image is the
    pixel's area average (a box filter, as a camera sensor and Blender's renders record it), not
    a point sample that aliases edges and textures. The path tracer's ``spp`` (and
    ``eval_spp``) are split evenly among them. ``null``: one per path for ``path`` (every path
    through its own point of the pixel, so the pixel's area is sampled as finely as its light),
    1 (the pixel centre) for ``emission_absorption`` (each extra ray costs a whole
    quadrature)."""
    max_depth: int = 8
    """Maximum scattering/bounce events per path."""
    tracking: Literal["delta", "spectral", "decomposition"] = "delta"
    """Free-flight sampling of the path tracer (``nerf.reference.path_trace``)."""
    seed: int | None = None
    """Seed of the path tracer; ``null`` derives one from the scene seed."""
    tolerance: float = 1e-4
    """Absolute tolerance of the deterministic quadratures' step doubling: the radiance of
    ``emission_absorption``, the primary-ray alpha and depth of ``path``."""
    chunk_rays: int = 16384
    """Rays per renderer call (memory bound)."""

    def __post_init__(self) -> None:
        if self.spp < 1 or self.max_depth < 1 or self.chunk_rays < 1:
            raise ValueError("spp, max_depth and chunk_rays must be >= 1")
        if self.pixel_samples is not None and self.pixel_samples < 1:
            raise ValueError(f"pixel_samples must be >= 1 or null, got {self.pixel_samples}")
        if self.eval_spp is not None and self.eval_spp < 1:
            raise ValueError(f"eval_spp must be >= 1 or null, got {self.eval_spp}")
        if self.tolerance <= 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")


@dataclass(kw_only=True)
class GroundTruthConfig:
    """What geometry ground truth to store next to the images."""

    density_resolution: int = 128
    """Voxels per axis of ``density_grid.npz`` (total density over the scene box)."""

    def __post_init__(self) -> None:
        if not 2 <= self.density_resolution <= 512:
            raise ValueError(
                f"density_resolution must be in [2, 512], got {self.density_resolution}"
            )


@dataclass(kw_only=True)
class SceneDescription:
    """A whole procedural scene: content, lights, cameras and render settings."""

    name: str = ""
    """Short name (defaults to the file name)."""
    description: str = ""
    """Free text."""
    seed: int = 0
    """The scene seed: every unset seed below is derived from it."""
    bbox: tuple[Vec3, Vec3] = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
    """Scene box ``[min, max]``: media live inside it; written as the dataset's ``aabb``."""
    volumes: list[VolumeSpec] = field(default_factory=list)
    """Media: ``{type: gaussians|fbm_cloud|sdf, ...}``."""
    surfaces: list[SurfaceSpec] = field(default_factory=list)
    """Meshes: ``{shape: icosphere|box|torus|capsule|cylinder|mesh, ...}``."""
    lights: list[LightSpec] = field(default_factory=list)
    """Lights: ``{type: point|directional, ...}`` (area lights are emissive surfaces)."""
    environment: EnvironmentSpec = field(default_factory=UniformEnvironment)
    """Light from infinity: ``{type: uniform|gradient, ...}``; never baked into the PNGs."""
    camera: RigConfig = field(default_factory=RigConfig)
    """The camera rig."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """Integrator settings."""
    ground_truth: GroundTruthConfig = field(default_factory=GroundTruthConfig)
    """Geometry ground truth settings."""

    def __post_init__(self) -> None:
        lo, hi = self.bbox
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(
                f"bbox min must be below max on every axis, got {[list(lo), list(hi)]}"
            )
        if not self.volumes and not self.surfaces:
            raise ValueError("the scene has no volumes and no surfaces")
        if self.render.integrator == "emission_absorption" and self.surfaces:
            raise ValueError(
                "render.integrator 'emission_absorption' renders media only; scenes with "
                "surfaces need integrator: path"
            )


# --------------------------------------------------------------------------------------------
# Strict conversion from plain YAML data
# --------------------------------------------------------------------------------------------

_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) < 40 else text[:37] + '...'}"


def _join(where: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else key


def _suggest(name: str, options: typing.Iterable[str]) -> str:
    options = list(options)
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    if close:
        return f"did you mean {close[0]!r}?"
    return "valid keys: " + ", ".join(options)


class _Context:
    def __init__(self, file: str):
        self.file = file

    def fail(self, where: str, message: str) -> typing.NoReturn:
        location = f"{self.file}: {where}" if where else self.file
        raise SceneError(f"{location}: {message}")


def _is_tagged_dataclass(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) and hasattr(tp, "TAG")


def _convert(tp: Any, value: Any, where: str, ctx: _Context) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _convert_union(args, value, where, ctx)
    if origin is Literal:
        if value not in args:
            hint = ""
            if isinstance(value, str):
                close = difflib.get_close_matches(value, [str(a) for a in args], n=1, cutoff=0.5)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
            ctx.fail(where, f"{value!r} is not one of {', '.join(map(repr, args))}{hint}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            ctx.fail(where, f"expected a list of {len(args)} values, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, _join(where, i), ctx) for i, v in enumerate(value))
        if len(value) != len(args):
            ctx.fail(where, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(
            _convert(a, v, _join(where, i), ctx)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is list:
        if not isinstance(value, list):
            ctx.fail(where, f"expected a list, got {_describe(value)}")
        return [_convert(args[0], v, _join(where, i), ctx) for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        return _build_dataclass(tp, value, where, ctx)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            ctx.fail(where, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            ctx.fail(where, f"expected a finite number, got {value}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            ctx.fail(where, f"expected an integer, got {_describe(value)}")
        return value
    if tp in (str, bool):
        if not isinstance(value, tp):
            ctx.fail(where, f"expected {_TYPE_NAMES[tp]}, got {_describe(value)}")
        return value
    if tp is type(None):
        if value is not None:
            ctx.fail(where, f"expected null, got {_describe(value)}")
        return None
    # Reaching this is a bug in the schema above, not in the user's file.
    raise TypeError(f"unsupported annotation {tp!r} at {where}")


def _convert_union(args: tuple, value: Any, where: str, ctx: _Context) -> Any:
    if value is None:
        if type(None) in args:
            return None
        ctx.fail(where, "must not be null")
    options = [a for a in args if a is not type(None)]
    tagged = [a for a in options if _is_tagged_dataclass(a)]
    if isinstance(value, dict) and tagged:
        key = tagged[0].TAG_KEY
        tags = {a.TAG: a for a in tagged}
        if key not in value:
            ctx.fail(where, f"missing {key!r} (one of {', '.join(map(repr, tags))})")
        tag = value[key]
        if tag not in tags:
            close = difflib.get_close_matches(str(tag), list(tags), n=1, cutoff=0.5)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            ctx.fail(
                _join(where, key),
                f"unknown {key} {tag!r}; expected one of {', '.join(map(repr, tags))}{hint}",
            )
        return _build_dataclass(tags[tag], {k: v for k, v in value.items() if k != key}, where, ctx)
    # Plain alternatives (e.g. a number or a 3-vector): the first that accepts the value wins; if
    # none does, report the error of the alternative whose kind (list / scalar) matches.
    errors = []
    for option in options:
        if _is_tagged_dataclass(option):
            continue
        try:
            return _convert(option, value, where, ctx)
        except SceneError as error:
            errors.append((option, error))
    wants_list = isinstance(value, list | tuple)
    for option, error in errors:
        if (typing.get_origin(option) in (tuple, list)) == wants_list:
            raise error
    names = " or ".join(_annotation_name(a) for a in options)
    ctx.fail(where, f"expected {names}, got {_describe(value)}")


def _annotation_name(tp: Any) -> str:
    if _is_tagged_dataclass(tp):
        return f"{{{tp.TAG_KEY}: {tp.TAG}, ...}}"
    if typing.get_origin(tp) is tuple:
        return f"a list of {len(typing.get_args(tp))} numbers"
    return _TYPE_NAMES.get(tp, getattr(tp, "__name__", str(tp)))


def _build_dataclass(cls: type, value: Any, where: str, ctx: _Context) -> Any:
    if not isinstance(value, dict):
        ctx.fail(where, f"expected a mapping, got {_describe(value)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    for key in value:
        if not isinstance(key, str):
            ctx.fail(where, f"keys must be strings, got {_describe(key)}")
        if key not in fields:
            ctx.fail(_join(where, key), f"unknown key {key!r}; {_suggest(key, fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in value:
            kwargs[name] = _convert(hints[name], value[name], _join(where, name), ctx)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            ctx.fail(where or "top level", f"missing required key {name!r}")
    try:
        return cls(**kwargs)
    except ValueError as error:
        ctx.fail(where or "top level", str(error))


def parse_scene_description(data: Any, file: str = "<scene>") -> SceneDescription:
    """Builds a :class:`SceneDescription` from parsed YAML data.

    Args:
        data: the mapping at the top of the YAML file.
        file: the file name used in error messages.

    Raises:
        SceneError: unknown key, wrong type, missing required key or invalid value.
    """
    ctx = _Context(file)
    if data is None:
        ctx.fail("", "the file is empty")
    return _build_dataclass(SceneDescription, data, "", ctx)


def load_scene_description(path: str | Path) -> SceneDescription:
    """Loads and validates a scene YAML file.

    Relative mesh paths are resolved against the file's folder and must exist. The scene
    ``name`` defaults to the file's stem.

    Raises:
        SceneError: the file is missing, unreadable, not valid YAML, or fails validation. The
            message is one line naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise SceneError(f"{path}: cannot read: {error}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        at = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise SceneError(f"{path}: invalid YAML: {at}{problem}") from None
    scene = parse_scene_description(data, str(path))
    if not scene.name:
        scene.name = path.stem
    for index, surface in enumerate(scene.surfaces):
        if isinstance(surface, MeshSurface):
            mesh_path = Path(surface.path)
            if not mesh_path.is_absolute():
                mesh_path = (path.parent / mesh_path).resolve()
            if not mesh_path.is_file():
                raise SceneError(
                    f"{path}: surfaces[{index}].path: no such mesh file {str(mesh_path)!r}"
                )
            surface.path = str(mesh_path)
    return scene


# --------------------------------------------------------------------------------------------
# Overrides, seeds and dumping
# --------------------------------------------------------------------------------------------


def resolve(
    scene: SceneDescription,
    *,
    seed: int | None = None,
    resolution: int | None = None,
    spp: int | None = None,
    views: dict[str, int] | None = None,
) -> SceneDescription:
    """A copy of ``scene`` with overrides applied and every unset seed made explicit.

    Unset seeds become ``derive_seed(scene.seed, <role>, <index>)``, so the resolved description
    gives the same content with or without this call; changing ``seed`` changes all of them.

    Args:
        scene: the loaded description (not modified).
        seed: new scene seed.
        resolution: new square image size in pixels.
        spp: new samples per pixel.
        views: new view counts, e.g. ``{"train": 10}``.

    Raises:
        SceneError: an override value is invalid.
    """
    out = _copy(scene)
    try:
        if seed is not None:
            if seed < 0:
                raise ValueError(f"seed must be >= 0, got {seed}")
            out.seed = int(seed)
        if resolution is not None:
            out.camera = dataclasses.replace(out.camera, resolution=int(resolution))
        if spp is not None:
            out.render = dataclasses.replace(out.render, spp=int(spp))
        if views:
            out.camera.views = dataclasses.replace(out.camera.views, **views)
    except (ValueError, TypeError) as error:
        raise SceneError(f"{scene.name or '<scene>'}: bad override: {error}") from None
    for index, volume in enumerate(out.volumes):
        if hasattr(volume, "seed") and volume.seed is None:
            volume.seed = derive_seed(out.seed, "volume", index)
    for index, surface in enumerate(out.surfaces):
        albedo = surface.material.albedo
        if isinstance(albedo, NoiseSpec) and albedo.seed is None:
            albedo.seed = derive_seed(out.seed, "surface-texture", index)
    if out.render.seed is None:
        out.render.seed = derive_seed(out.seed, "render")
    return out


def _copy(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return dataclasses.replace(
            obj, **{f.name: _copy(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
        )
    if isinstance(obj, list):
        return [_copy(v) for v in obj]
    return obj


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        out = {value.TAG_KEY: value.TAG} if hasattr(value, "TAG") else {}
        for f in dataclasses.fields(value):
            out[f.name] = _plain(getattr(value, f.name))
        return out
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def scene_to_dict(scene: SceneDescription) -> dict[str, Any]:
    """The description as plain data (tags included); ``parse_scene_description`` inverts it."""
    return _plain(scene)


def scene_to_yaml(scene: SceneDescription) -> str:
    """The description as YAML text, every key explicit (``load`` gives the same scene back)."""
    return yaml.safe_dump(scene_to_dict(scene), sort_keys=False, default_flow_style=None, width=100)
