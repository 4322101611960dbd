"""The scene description: typed dataclasses loaded strictly from YAML.

A scene file lists volumes (emission-absorption or scattering media), surfaces (shapes made
meshes, with materials), lights, an environment, the camera rig and the render settings::

    seed: 0
    volumes:
      - type: gaussians        # emissive blobs, exact analytic ground truth
        count: 6
    surfaces:
      - shape: sphere          # the shape family of nerf.scene.shapes, its keys inline
        radius: 0.4
        transform: {translate: [0, 0, 0.2]}
        material: {kind: diffuse, albedo: {type: checker, scale: 6}}
    lights:
      - {type: directional, direction: [-1, -1, -2], irradiance: [3, 3, 3]}
    environment: {type: gradient, top: [0.4, 0.5, 0.8], bottom: [0.3, 0.3, 0.3]}
    camera: {resolution: 100, views: {train: 100, val: 10, test: 20}}
    render: {integrator: path, spp: 16}

The parts live by concept: :mod:`.shapes` (the shape family and ``Transform``), :mod:`.surfaces`
(materials, textures, surfaces), :mod:`.volumes`, :mod:`.lights` (lights and the environment),
:mod:`.rig` (the camera); this module holds the render and ground-truth settings, the whole
scene, loading, seeds and dumping, and re-exports the parts.

Loading is strict (:mod:`nerf.schema`, the loader of the training configs too): an unknown key is
an error naming the file, the dotted key and the nearest valid key; a value of the wrong type or
out of range likewise (:class:`SceneError`, a ``ValueError``). Tagged unions are chosen by a key
(``type:`` for volumes, lights, environments and textures, ``shape:`` for shapes).

:func:`resolve` applies command-line overrides and replaces every unset seed by one derived from
the scene seed, so the resolved description (written next to a dataset) reproduces it exactly.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from nerf import schema
from nerf.errors import SceneError
from nerf.reference.guiding import Guiding
from nerf.resources import read_preset_yaml

from .lights import (
    DirectionalLightSpec,
    EnvironmentSpec,
    GradientEnvironment,
    LightSpec,
    PointLightSpec,
    UniformEnvironment,
)
from .procedural import derive_seed
from .rig import RigConfig
from .shapes import (
    Box,
    Capsule,
    Cylinder,
    MeshFile,
    SdfShapeSpec,
    Shape,
    ShapeSpec,
    Sphere,
    Torus,
    Transform,
)
from .surfaces import CheckerSpec, MaterialSpec, NoiseSpec, Surface
from .values import Vec3
from .volumes import CloudVolume, GaussianBlobSpec, GaussiansVolume, SdfVolume, VolumeSpec

__all__ = [
    "Box",
    "Capsule",
    "CheckerSpec",
    "CloudVolume",
    "Cylinder",
    "DirectionalLightSpec",
    "EnvironmentSpec",
    "GaussianBlobSpec",
    "GaussiansVolume",
    "GradientEnvironment",
    "GroundTruthConfig",
    "LightSpec",
    "MaterialSpec",
    "MeshFile",
    "NoiseSpec",
    "PointLightSpec",
    "RenderConfig",
    "SceneDescription",
    "SceneError",
    "SdfShapeSpec",
    "SdfVolume",
    "Shape",
    "ShapeSpec",
    "Sphere",
    "Surface",
    "Torus",
    "Transform",
    "UniformEnvironment",
    "VolumeSpec",
    "load_scene_description",
    "parse_scene_description",
    "resolve",
    "scene_to_dict",
    "scene_to_yaml",
]


# --------------------------------------------------------------------------------------------
# Render settings and the whole scene
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class RenderConfig:
    """How the reference renderer makes the images."""

    integrator: Literal["emission_absorption", "path"] = "emission_absorption"
    """``emission_absorption`` (deterministic quadrature) or ``path`` (Monte Carlo)."""
    backend: Literal["reference", "mitsuba"] = "reference"
    """Who path traces: ``reference`` (``nerf.reference.path_trace``) or ``mitsuba`` (Mitsuba 3's
    ``volpath``, ``pip install ".[mitsuba]"``; ``nerf.scene.mitsuba``) for scenes it expresses
    exactly: homogeneous and grid media without emission, constant or checker albedos, closed
    emitters. Alpha, depth and normals come from the reference's primary pass either way; the
    images agree per pixel within Monte Carlo error. Needs ``integrator: path``;
    ``tracking`` and ``guiding`` are the reference's own."""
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
    depth_samples: int | None = 16
    """Of a pixel's rays, the first this many give its distance and z-depth (the mean over
    those that hit something); ``null``: all of them. Alpha, colour and normals use every ray.
    Beyond a few dozen rays the mean depth hardly changes, while in a scene with media each
    ray's depth costs a second integral along it: the others integrate the transmittance alone
    (about 40 % of the work through a density grid). A pixel that none of its first rays hit
    takes its depth from its later ones, so a pixel with alpha has a depth. Scenes without media
    compute every depth anyway, at no cost."""
    max_depth: int = 8
    """Maximum scattering/bounce events per path."""
    tracking: Literal["delta", "spectral", "decomposition"] = "delta"
    """Free-flight sampling of the path tracer (``nerf.reference.path_trace``)."""
    guiding: Guiding | None = None
    """Volume path guiding of the path tracer (``nerf.reference.guiding``): ``null`` (off), or
    its options, e.g. ``{}`` for the defaults or ``{roulette: false}``. Guided and unguided
    renders have the same expectation; guiding trades a training phase for lower variance in
    dense, bright, scattering media."""
    seed: int | None = None
    """Seed of the path tracer; ``null`` derives one from the scene seed."""
    tolerance: float = 1e-4
    """Absolute tolerance of the deterministic quadratures' step doubling: the radiance of
    ``emission_absorption``, the primary-ray alpha and depth of ``path``."""
    chunk_rays: int = 131072
    """Rays per renderer call (the memory bound: a render worker peaked at 0.45 GB on ``solids``
    and 0.95 GB on ``cloud``, Python and torch included). The path tracer's per-operation
    overhead is spread over a chunk; 16k-ray chunks ran at a third of the paths/s of 128k."""

    def __post_init__(self) -> None:
        if self.spp < 1 or self.max_depth < 1 or self.chunk_rays < 1:
            raise ValueError("spp, max_depth and chunk_rays must be >= 1")
        if self.pixel_samples is not None and self.pixel_samples < 1:
            raise ValueError(f"pixel_samples must be >= 1 or null, got {self.pixel_samples}")
        if self.depth_samples is not None and self.depth_samples < 1:
            raise ValueError(f"depth_samples must be >= 1 or null, got {self.depth_samples}")
        if self.eval_spp is not None and self.eval_spp < 1:
            raise ValueError(f"eval_spp must be >= 1 or null, got {self.eval_spp}")
        if self.tolerance <= 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")
        if self.backend == "mitsuba":
            if self.integrator != "path":
                raise ValueError("the Mitsuba backend path traces: it needs integrator: path")
            if self.tracking != "delta" or self.guiding is not None:
                raise ValueError(
                    "with the Mitsuba backend tracking must be delta and guiding null: they "
                    "choose the reference renderer's estimators, Mitsuba samples its own"
                )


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
    surfaces: list[Surface] = field(default_factory=list)
    """Meshes: ``{shape: sphere|box|torus|capsule|cylinder|mesh, ..., material: {...}}``."""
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
        guiding = self.render.guiding
        if guiding is not None and guiding.distance:
            emissive = [
                k
                for k, v in enumerate(self.volumes)
                if (any(v.emission) if hasattr(v, "emission") else v.emission_scale > 0)
            ]
            if emissive:
                raise ValueError(
                    f"render.guiding.distance needs volumes without emission; volume(s) "
                    f"{emissive} emit (set their emission to 0, or distance: false)"
                )
        if self.render.integrator == "emission_absorption" and self.surfaces:
            raise ValueError(
                "render.integrator 'emission_absorption' renders media only; scenes with "
                "surfaces need integrator: path"
            )


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def parse_scene_description(data: Any, file: str = "<scene>") -> SceneDescription:
    """Builds a :class:`SceneDescription` from parsed YAML data.

    Args:
        data: the mapping at the top of the YAML file.
        file: the file name used in error messages.

    Raises:
        SceneError: unknown key, wrong type, missing required key or invalid value.
    """
    if data is None:
        raise SceneError(f"{file}: the file is empty")
    return schema.load(SceneDescription, data, source=file, error=SceneError)


def load_scene_description(
    path: str | os.PathLike, overrides: Sequence[str] = ()
) -> SceneDescription:
    """Loads and validates a scene YAML file.

    Relative mesh paths are resolved against the file's folder and must exist. The scene
    ``name`` defaults to the file's stem.

    Args:
        path: the scene file.
        overrides: ``key.sub=value`` strings (``render.spp=4``, ``camera.views.train=10``),
            applied in order after the file and checked against the schema.

    Raises:
        SceneError: the file is missing, unreadable, not valid YAML, or fails validation. The
            message is one line naming the file (or the override) and the key.
    """
    path, data = read_preset_yaml(path, "scenes", "scene", SceneError)
    scene = parse_scene_description(data, str(path))  # errors of the file itself name the file
    if overrides:
        tree = schema.apply_overrides(dict(data), overrides, SceneDescription, error=SceneError)
        scene = parse_scene_description(tree, f"{path} with overrides {' '.join(overrides)}")
    if not scene.name:
        scene.name = path.stem
    for index, surface in enumerate(scene.surfaces):
        if isinstance(surface.shape, MeshFile):
            mesh_path = Path(surface.shape.path)
            if not mesh_path.is_absolute():
                mesh_path = (path.parent / mesh_path).resolve()
            if not mesh_path.is_file():
                raise SceneError(
                    f"{path}: key 'surfaces[{index}].path' names no such mesh file "
                    f"{str(mesh_path)!r}"
                )
            surface.shape.path = str(mesh_path)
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
    backend: str | None = None,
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
        backend: new ``render.backend`` (``reference`` or ``mitsuba``).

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
        if backend is not None:
            if backend not in ("reference", "mitsuba"):
                raise ValueError(f"backend must be 'reference' or 'mitsuba', got {backend!r}")
            out.render = dataclasses.replace(out.render, backend=backend)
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


def scene_to_dict(scene: SceneDescription) -> dict[str, Any]:
    """The description as plain data (tags included); ``parse_scene_description`` inverts it."""
    return schema.dump(scene)


def scene_to_yaml(scene: SceneDescription) -> str:
    """The description as YAML text, every key explicit (``load`` gives the same scene back)."""
    return yaml.safe_dump(scene_to_dict(scene), sort_keys=False, default_flow_style=None, width=100)
