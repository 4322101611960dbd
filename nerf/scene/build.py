"""From a scene description to a ``nerf.reference.Scene`` and a renderer callable.

This is the only module of ``nerf.scene`` that talks to the reference renderer. It turns each
volume, surface, light and the environment of a :class:`SceneDescription` into the reference's
objects, keeps the analytic ground truth (blob parameters, density grids, world-space meshes) for
the dataset writer, and wraps the integrators into a :data:`nerf.scene.views.RenderFn` that
returns the scene's own radiance (Blender ``film_transparent``: the environment seen directly
through the volume is removed, while it still lights the scene).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import trimesh

from nerf import reference as ref
from nerf.cameras import Rays
from nerf.errors import SceneError

from .description import SceneDescription
from .lights import DirectionalLightSpec, GradientEnvironment, PointLightSpec, UniformEnvironment
from .procedural import (
    CheckerTexture,
    GaussianBlobs,
    NoiseTexture,
    fbm,
    random_gaussian_blobs,
    sdf_box,
    sdf_capsule,
    sdf_cylinder,
    sdf_sphere,
    sdf_to_density,
    sdf_torus,
    smooth_union,
)
from .shapes import (
    Box,
    Capsule,
    Cylinder,
    MeshFile,
    SdfShapeSpec,
    ShapeSpec,
    Sphere,
    Torus,
    Transform,
)
from .surfaces import CheckerSpec, MaterialSpec, NoiseSpec
from .views import RayRender
from .volumes import CloudVolume, GaussiansVolume, SdfVolume

__all__ = [
    "BuiltScene",
    "build_mesh",
    "build_scene",
    "gaussian_blobs",
    "make_render_fn",
    "sdf_volume_distance",
    "shape_distance",
    "volume_coefficients",
]

MediumFn = Callable[[torch.Tensor], dict[str, torch.Tensor]]
"""``fn(positions (N, 3)) -> {"sigma_t": (N,), "albedo": (N, 3), "emission": (N, 3)}``."""


@dataclass
class BuiltScene:
    """A reference scene plus what the dataset writer stores as ground truth.

    Attributes:
        scene: the ``nerf.reference.Scene``.
        description: the resolved description it was built from.
        blobs: ``(volume index, GaussianBlobs)`` of every Gaussian-mixture volume.
        media: the reference media, in description order (their ``sigma_t`` is the truth).
        meshes: world-space meshes of the surfaces, in description order.
    """

    scene: Any
    description: SceneDescription
    blobs: list[tuple[int, GaussianBlobs]] = field(default_factory=list)
    media: list[Any] = field(default_factory=list)
    meshes: list[trimesh.Trimesh] = field(default_factory=list)

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """Total extinction of all volumes at ``points (..., 3)``: ``(...)`` (1 / scene unit)."""
        flat = points.reshape(-1, 3).to(torch.float64)
        total = torch.zeros(flat.shape[0], dtype=torch.float64)
        for medium in self.media:
            total = total + medium.sigma_t(flat).mean(-1)  # RGB extinction; gray media agree
        return total.reshape(points.shape[:-1]).to(points.dtype)


# --------------------------------------------------------------------------------------------
# Surfaces
# --------------------------------------------------------------------------------------------


def build_mesh(shape: ShapeSpec) -> trimesh.Trimesh:
    """The world-space triangle mesh of a shape (object mesh, then its transform)."""
    creation = trimesh.creation
    if isinstance(shape, Sphere):
        mesh = creation.icosphere(subdivisions=shape.subdivisions, radius=shape.radius)
    elif isinstance(shape, Box):
        mesh = creation.box(extents=shape.size)
    elif isinstance(shape, Torus):
        mesh = creation.torus(
            shape.major_radius,
            shape.minor_radius,
            major_sections=shape.major_sections,
            minor_sections=shape.minor_sections,
        )
    elif isinstance(shape, Capsule):
        mesh = creation.capsule(height=shape.height, radius=shape.radius, count=[32, 32])
    elif isinstance(shape, Cylinder):
        mesh = creation.cylinder(radius=shape.radius, height=shape.height, sections=shape.sections)
    elif isinstance(shape, MeshFile):
        mesh = _load_mesh(shape)
    else:  # pragma: no cover - every shape of the family is a mesh
        raise TypeError(f"no mesh for shape {type(shape).__name__}")
    mesh = mesh.copy()
    mesh.apply_transform(shape.transform.matrix())
    return mesh


def _load_mesh(spec: MeshFile) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(spec.path, force="mesh")
    except Exception as error:  # trimesh raises many kinds for bad files
        raise SceneError(f"{spec.path}: cannot load mesh: {error}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise SceneError(f"{spec.path}: the file holds no triangles")
    if spec.fit is not None:
        lo, hi = loaded.bounds
        loaded.apply_translation(-(lo + hi) / 2)
        loaded.apply_scale(spec.fit / float(np.max(hi - lo)))
    return loaded


def _albedo(albedo: Any) -> Any:
    if isinstance(albedo, CheckerSpec):
        return CheckerTexture(albedo.color_a, albedo.color_b, albedo.scale)
    if isinstance(albedo, NoiseSpec):
        return NoiseTexture(
            albedo.color_a, albedo.color_b, albedo.seed, albedo.frequency, albedo.octaves
        )
    return tuple(albedo)


def _material(spec: MaterialSpec) -> Any:
    return ref.Material(
        kind=spec.kind,
        albedo=_albedo(spec.albedo),
        specular=spec.specular,
        roughness=spec.roughness,
        emission=tuple(spec.emission),
    )


# --------------------------------------------------------------------------------------------
# Volumes
# --------------------------------------------------------------------------------------------


def gaussian_blobs(spec: GaussiansVolume) -> GaussianBlobs:
    """The blob parameters of a Gaussian volume: explicit, or drawn from its (resolved) seed."""
    if spec.blobs is not None:
        f64 = torch.float64
        return GaussianBlobs(
            torch.tensor([b.center for b in spec.blobs], dtype=f64),
            torch.tensor([b.radius for b in spec.blobs], dtype=f64),
            torch.tensor([b.peak_density for b in spec.blobs], dtype=f64),
            torch.tensor([b.color for b in spec.blobs], dtype=f64),
        )
    if spec.seed is None:
        raise ValueError("resolve() the description first: the Gaussian volume has no seed")
    return random_gaussian_blobs(
        spec.seed,
        spec.count,
        center=spec.center,
        spread=spec.spread,
        radius_range=spec.radius_range,
        peak_density_range=spec.peak_density_range,
        saturation=spec.saturation,
    )


def _blob_box(blobs: GaussianBlobs, bbox, cutoff: float = 6.0):
    """The blobs' ``centre +- cutoff r`` box, clipped to the scene box (media live inside it)."""
    pad = cutoff * blobs.radii[:, None]
    lo = torch.maximum((blobs.centers - pad).amin(0), torch.tensor(bbox[0], dtype=torch.float64))
    hi = torch.minimum((blobs.centers + pad).amax(0), torch.tensor(bbox[1], dtype=torch.float64))
    if bool((hi <= lo).any()):
        raise SceneError(
            f"the Gaussian blobs at {blobs.centers.tolist()} lie outside the scene box"
        )
    return lo, hi


def _to_local(points: torch.Tensor, transform: Transform) -> tuple[torch.Tensor, float]:
    """World points in the primitive's frame, plus the (uniform) scale to bring distances back."""
    rotation = torch.as_tensor(transform.rotation, dtype=points.dtype)
    translate = torch.as_tensor(transform.translate, dtype=points.dtype)
    scale = float(transform.scale_vector[0])
    return (points - translate) @ rotation / scale, scale


def shape_distance(shape: SdfShapeSpec, points: torch.Tensor) -> torch.Tensor:
    """Signed distance to a shape (its transform applied): ``points (N, 3) -> (N,)``."""
    local, scale = _to_local(points, shape.transform)
    origin = (0.0, 0.0, 0.0)
    if isinstance(shape, Sphere):
        d = sdf_sphere(local, origin, shape.radius)
    elif isinstance(shape, Box):
        d = sdf_box(local, origin, tuple(0.5 * s for s in shape.size))
    elif isinstance(shape, Torus):
        d = sdf_torus(local, origin, shape.major_radius, shape.minor_radius)
    elif isinstance(shape, Capsule):
        half = 0.5 * shape.height
        d = sdf_capsule(local, (0.0, 0.0, -half), (0.0, 0.0, half), shape.radius)
    elif isinstance(shape, Cylinder):
        d = sdf_cylinder(local, origin, shape.radius, 0.5 * shape.height)
    else:  # pragma: no cover - the loader admits only shapes with SDF
        raise TypeError(f"no signed distance for shape {type(shape).__name__}")
    return d * scale


def sdf_volume_distance(spec: SdfVolume, points: torch.Tensor) -> torch.Tensor:
    """Signed distance of the (smooth) union of an SDF volume's shapes: ``(N, 3) -> (N,)``."""
    distance = shape_distance(spec.shapes[0], points)
    for shape in spec.shapes[1:]:
        distance = smooth_union(distance, shape_distance(shape, points), spec.blend)
    return distance


def _cloud_density(spec: CloudVolume, points: torch.Tensor) -> torch.Tensor:
    q = (points - torch.as_tensor(spec.center, dtype=points.dtype)) / torch.as_tensor(
        spec.radii, dtype=points.dtype
    )
    envelope = 1.0 - q.norm(dim=-1)
    noise = fbm(
        points,
        spec.seed,
        octaves=spec.octaves,
        frequency=spec.frequency,
        lacunarity=spec.lacunarity,
        gain=spec.gain,
    )
    x = ((envelope + spec.noise_amplitude * noise) / spec.edge).clamp(0.0, 1.0)
    return spec.density * x * x * (3.0 - 2.0 * x)  # smoothstep(0, edge, .)


def volume_coefficients(spec: CloudVolume | SdfVolume) -> MediumFn:
    """The coefficient function of a grid-baked volume (see :data:`MediumFn`)."""

    def fn(points: torch.Tensor) -> dict[str, torch.Tensor]:
        if isinstance(spec, CloudVolume):
            sigma = _cloud_density(spec, points)
        else:
            sigma = sdf_to_density(sdf_volume_distance(spec, points), spec.density, spec.softness)
        n = points.shape[0]
        return {
            "sigma_t": sigma,
            "albedo": torch.as_tensor(spec.albedo, dtype=points.dtype).expand(n, 3),
            "emission": torch.as_tensor(spec.emission, dtype=points.dtype).expand(n, 3),
        }

    return fn


# --------------------------------------------------------------------------------------------
# The scene
# --------------------------------------------------------------------------------------------


def build_scene(description: SceneDescription) -> BuiltScene:
    """Builds the reference scene of a resolved description.

    Raises:
        SceneError: a mesh file cannot be loaded.
    """
    built = BuiltScene(scene=None, description=description)
    for index, volume in enumerate(description.volumes):
        if isinstance(volume, GaussiansVolume):
            blobs = gaussian_blobs(volume)
            built.blobs.append((index, blobs))
            medium = ref.GaussianMixtureMedium(
                blobs.centers,
                blobs.radii,
                blobs.peak_densities,
                blobs.colors * volume.emission_scale,
                albedo=tuple(volume.albedo),
                g=volume.g,
                bbox=_blob_box(blobs, description.bbox),
            )
        else:
            # The baked grid (trilinear between nodes) is what is rendered: the ground truth.
            medium = ref.bake_medium(
                volume_coefficients(volume), description.bbox, volume.resolution, g=volume.g
            )
        built.media.append(medium)
    surfaces = []
    for surface in description.surfaces:
        mesh = build_mesh(surface.shape)
        built.meshes.append(mesh)
        surfaces.append(ref.Surface(mesh, _material(surface.material)))
    lights = []
    for light in description.lights:
        if isinstance(light, PointLightSpec):
            lights.append(ref.PointLight(position=light.position, intensity=light.intensity))
        elif isinstance(light, DirectionalLightSpec):
            lights.append(
                ref.DirectionalLight(direction=light.direction, irradiance=light.irradiance)
            )
    env = description.environment
    if isinstance(env, UniformEnvironment):
        environment = ref.EnvironmentLight(kind="uniform", color=env.color)
    elif isinstance(env, GradientEnvironment):
        environment = ref.EnvironmentLight(kind="gradient", top=env.top, bottom=env.bottom)
    built.scene = ref.Scene(
        media=built.media,
        surfaces=surfaces,
        lights=lights,
        environment=environment,
        bbox=description.bbox,
    )
    return built


def make_render_fn(built: BuiltScene, spp: int | None = None) -> Callable[[Rays, int], RayRender]:
    """The renderer callable of the dataset writer for a built scene.

    ``spp`` overrides the scene's samples per pixel (the writer uses ``render.eval_spp`` for the
    val and test views).

    ``rgb`` is the integrator's radiance minus the environment seen directly through the scene,
    ``(1 - alpha) L_env(d)``; what remains is the scene's own radiance premultiplied by alpha.
    ``depth``: the rays whose distance is wanted (:data:`~nerf.scene.views.RenderFn`).
    """
    settings = built.description.render
    has_surfaces = bool(built.meshes)
    environment = built.scene.environment

    def render(rays: Rays, seed: int, depth: torch.Tensor | None = None) -> RayRender:
        if settings.integrator == "path":
            result = ref.path_trace(
                built.scene,
                rays,
                spp=settings.spp if spp is None else spp,
                max_depth=settings.max_depth,
                seed=seed,
                tracking=settings.tracking,
                guiding=settings.guiding,
                progress=False,
                primary_tol=settings.tolerance,
                depth=depth,
            )
        else:
            result = ref.render_emission_absorption(built.scene, rays, tol=settings.tolerance)
        directions = rays.directions.to(torch.float64)
        if environment is None:
            background = torch.zeros_like(directions)
        else:
            background = environment.radiance(directions)
        alpha = result.alpha.clamp(0.0, 1.0)
        # Not clamped here: a ray's estimate may lie below the environment it removes (one path
        # that is absorbed), and clamping it per ray would bias the pixel upwards. The pixel's
        # mean is clamped once, after averaging (render_view).
        rgb = result.rgb - (1.0 - alpha)[:, None] * background
        normals = result.normals if has_surfaces else None
        # The EA quadrature's error estimate is not a noise level: only Monte Carlo has one.
        error = result.rgb_error if settings.integrator == "path" else None
        return RayRender(rgb, alpha, result.depth_distance, normals, error)

    return render
