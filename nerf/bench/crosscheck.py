"""Scenes that both the project's path tracer and Mitsuba 3 express, rendered by either.

Each scene is built twice from one set of numbers: as a :class:`nerf.reference.Scene` and as the
objects of a Mitsuba scene dictionary. Both renderers see the same camera (a pinhole at ``EYE``
looking at the origin, ``FOV_DEG`` across x) and send every path through its own uniformly random
point of its pixel (a box filter, as Mitsuba's film samples it), so their images estimate the
same pixel integrals and agree per pixel within Monte Carlo error.

* :func:`sphere`: issue 17's homogeneous, forward-scattering sphere under a uniform sky and a sun
  (:data:`nerf.bench.renderer.SPHERE`).
* :func:`grid_cloud`: a heterogeneous medium on a trilinear grid of nodes. Mitsuba's
  ``gridvolume`` puts its values at voxel *centres* (``data[z, y, x]`` at ``(i + 1/2) / N`` of its
  box, clamped at the edges), ours at the nodes of ``[lo, hi]``: Mitsuba's box is ours grown by
  half a node spacing on every side, and the density is 0 on the boundary nodes, so the clamped
  margin is empty in both.
* :func:`diffuse_solids`: Lambertian triangle meshes (flat normals) on a ground plane.

Conventions: Mitsuba's ``directional.direction`` is where the light travels, as ours;
``irradiance`` is measured on a surface facing the light; Mitsuba's ``max_depth`` counts path
segments, one more than our scattering vertices (``max_depth + 1`` is passed).
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nerf.cameras import Intrinsics, Rays, look_at, pixel_rays

__all__ = [
    "EYE",
    "FOV_DEG",
    "CrossScene",
    "diffuse_solids",
    "grid_cloud",
    "mitsuba_available",
    "render_mitsuba",
    "render_ours",
    "sphere",
]

EYE = (0.0, -4.0, 1.0)
FOV_DEG = 40.0


@dataclass
class CrossScene:
    """One scene for both renderers: ``ours`` (a :class:`nerf.reference.Scene`), a function
    returning the Mitsuba objects (emitters and shapes of the scene dict, built after
    ``mitsuba.set_variant``; meshes are written as PLY files into the folder it is given) and the
    scattering vertices per path."""

    name: str
    ours: Any
    mitsuba_objects: Any
    max_depth: int


def mitsuba_available() -> bool:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def _sample_variance(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel mean and unbiased sample variance of ``(spp, H, W, 3)`` samples."""
    return samples.mean(0), samples.var(0, ddof=1)


def _lights(sun_direction, sun_irradiance, sky):
    import nerf.reference as ref

    return (
        [ref.DirectionalLight(sun_direction, sun_irradiance)],
        ref.EnvironmentLight(kind="uniform", color=sky),
    )


def _mitsuba_lights(sun_direction, sun_irradiance, sky) -> dict:
    return {
        "environment": {"type": "constant", "radiance": {"type": "rgb", "value": list(sky)}},
        "sun": {
            "type": "directional",
            "direction": list(sun_direction),
            "irradiance": {"type": "rgb", "value": list(sun_irradiance)},
        },
    }


def sphere(spec: dict) -> CrossScene:
    """A homogeneous sphere of radius 1 at the origin (``spec``: ``sigma_t``, ``albedo``, ``g``,
    ``environment``, ``sun_direction``, ``sun_irradiance``, ``max_depth``)."""
    import nerf.reference as ref

    s = spec
    medium = ref.HomogeneousMedium(
        sigma_a=s["sigma_t"] * (1.0 - s["albedo"]),
        sigma_s=s["sigma_t"] * s["albedo"],
        g=s["g"],
        bbox=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        shape="ellipsoid",
    )
    lights, environment = _lights(s["sun_direction"], s["sun_irradiance"], s["environment"])
    scene = ref.Scene(media=[medium], lights=lights, environment=environment)

    def objects(folder: Path) -> dict:
        return {
            **_mitsuba_lights(s["sun_direction"], s["sun_irradiance"], s["environment"]),
            "sphere": {
                "type": "sphere",
                "radius": 1.0,
                "bsdf": {"type": "null"},
                "interior": {
                    "type": "homogeneous",
                    "albedo": {"type": "rgb", "value": [s["albedo"]] * 3},
                    "sigma_t": s["sigma_t"],
                    "phase": {"type": "hg", "g": s["g"]},
                },
            },
        }

    return CrossScene("sphere", scene, objects, s["max_depth"])


def _cloud_density(nodes: int) -> np.ndarray:
    """``(n, n, n)`` node densities on ``[-1, 1]^3``: a lumpy blob, 0 on the boundary nodes."""
    axis = np.linspace(-1.0, 1.0, nodes)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    r2 = x**2 + (1.3 * y) ** 2 + (1.6 * (z - 0.1)) ** 2
    lumps = 1.0 + 0.6 * np.sin(4.0 * x) * np.cos(3.0 * y + 1.0) * np.sin(5.0 * z + 0.5)
    density = np.clip(1.0 - r2, 0.0, None) * lumps * 6.0
    density[[0, -1]] = density[:, [0, -1]] = density[:, :, [0, -1]] = 0.0
    return density


def grid_cloud(nodes: int = 24, albedo: float = 0.85, g: float = 0.3) -> CrossScene:
    """A heterogeneous cloud on a trilinear grid over ``[-1, 1]^3`` (see the module docstring
    for the grids' conventions), under a sky and a sun."""
    import nerf.reference as ref

    density = _cloud_density(nodes)
    medium = ref.GridMedium(
        torch.as_tensor(density, dtype=torch.float64),
        ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        albedo=(albedo, albedo, albedo),
        g=g,
        majorant_resolution=8,
    )
    sun, irradiance, sky = (-0.5, 0.3, -1.0), (3.0, 2.8, 2.5), (0.3, 0.4, 0.6)
    lights, environment = _lights(sun, irradiance, sky)
    scene = ref.Scene(media=[medium], lights=lights, environment=environment)
    spacing = 2.0 / (nodes - 1)

    def objects(folder: Path) -> dict:
        import mitsuba

        lo, size = -1.0 - 0.5 * spacing, 2.0 + spacing
        to_grid = mitsuba.ScalarTransform4f().translate([lo] * 3) @ mitsuba.ScalarTransform4f(
        ).scale([size] * 3)  # fmt: skip
        data = np.ascontiguousarray(density.transpose(2, 1, 0)[..., None], dtype=np.float32)
        return {
            **_mitsuba_lights(sun, irradiance, sky),
            "cloud": {
                "type": "cube",  # [-1, 1]^3: the medium's own box
                "bsdf": {"type": "null"},
                "interior": {
                    "type": "heterogeneous",
                    "albedo": albedo,
                    "sigma_t": {
                        "type": "gridvolume",
                        "grid": mitsuba.VolumeGrid(data),
                        "filter_type": "trilinear",
                        "to_world": to_grid,
                    },
                    "scale": 1.0,
                    "phase": {"type": "hg", "g": g},
                },
            },
        }

    return CrossScene("grid cloud", scene, objects, 8)


def diffuse_solids() -> CrossScene:
    """Lambertian meshes (an icosphere, a box) on a ground slab under a sky and a sun."""
    import trimesh

    import nerf.reference as ref

    meshes = [
        (trimesh.creation.icosphere(subdivisions=3, radius=0.6), (0.8, 0.3, 0.2), (-0.5, 0, 0)),
        (trimesh.creation.box((0.7, 0.7, 0.9)), (0.2, 0.5, 0.8), (0.6, 0.3, -0.15)),
        (trimesh.creation.box((3.0, 3.0, 0.2)), (0.7, 0.7, 0.7), (0.0, 0.0, -0.7)),
    ]
    surfaces = []
    for mesh, albedo, offset in meshes:
        mesh.apply_translation(offset)
        surfaces.append(ref.Surface(mesh, ref.Material(albedo=albedo)))
    sun, irradiance, sky = (-0.4, 0.5, -1.0), (2.5, 2.4, 2.2), (0.35, 0.4, 0.5)
    lights, environment = _lights(sun, irradiance, sky)
    scene = ref.Scene(surfaces=surfaces, lights=lights, environment=environment)

    def objects(folder: Path) -> dict:
        out = _mitsuba_lights(sun, irradiance, sky)
        for k, (mesh, albedo, _) in enumerate(meshes):
            path = folder / f"mesh{k}.ply"
            mesh.export(path)
            out[f"mesh{k}"] = {
                "type": "ply",
                "filename": str(path),
                "face_normals": True,  # flat shading: the geometric normal, as ours
                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(albedo)}},
            }
        return out

    return CrossScene("diffuse solids", scene, objects, 3)


def _camera(resolution: int):
    intrinsics = Intrinsics.from_camera_angle_x(math.radians(FOV_DEG), resolution, resolution)
    pose = look_at(torch.tensor(EYE), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    return intrinsics, pose


def render_ours(
    scene: CrossScene, resolution: int, spp: int, seed: int, native: bool = True, **options
) -> dict:
    """``{"mean", "variance", "seconds"}`` (per-pixel mean and per-sample variance of ``spp``
    paths, path tracing seconds) by :func:`nerf.reference.path_trace` (``native=False``: the
    volume walks in PyTorch, :func:`nerf.reference.native.disabled`; ``options`` go to it)."""
    import nerf.reference as ref
    from nerf.reference import native as native_walks

    intrinsics, pose = _camera(resolution)
    generator = torch.Generator().manual_seed(seed)
    passes = [
        pixel_rays(
            intrinsics,
            pose,
            offsets=torch.rand(resolution, resolution, 2, generator=generator, dtype=torch.float64),
        )
        for _ in range(spp)
    ]
    rays = Rays(
        torch.stack([r.origins for r in passes]), torch.stack([r.directions for r in passes])
    )
    with contextlib.nullcontext() if native else native_walks.disabled():
        start = time.perf_counter()
        out = ref.path_trace(
            scene.ours, rays, spp=1, max_depth=scene.max_depth, seed=seed, progress=False,
            **options,
        )  # fmt: skip
        seconds = time.perf_counter() - start
    mean, variance = _sample_variance(out.rgb.numpy())
    return {"mean": mean, "variance": variance, "seconds": seconds}


def _load(scene: CrossScene, resolution: int, spp: int, folder: Path):
    import mitsuba

    transform = mitsuba.ScalarTransform4f().look_at(
        origin=list(EYE), target=[0, 0, 0], up=[0, 0, 1]
    )
    return mitsuba.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": scene.max_depth + 1},
            "sensor": {
                "type": "perspective",
                "fov": FOV_DEG,
                "fov_axis": "x",
                "to_world": transform,
                "film": {
                    "type": "hdrfilm",
                    "width": resolution,
                    "height": resolution,
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
            **scene.mitsuba_objects(folder),
        }
    )


def render_mitsuba(scene: CrossScene, resolution: int, spp: int, seed: int, passes: int = 8):
    """The same by Mitsuba 3 ``scalar_rgb`` ``volpath`` on one thread, in ``passes`` independent
    renders (their spread gives the per-sample variance); ``"spp"`` is the samples rendered."""
    import drjit
    import mitsuba

    mitsuba.set_variant("scalar_rgb")
    drjit.set_thread_count(1)
    with tempfile.TemporaryDirectory() as folder:
        loaded = _load(scene, resolution, spp, Path(folder))
    per_pass = max(1, spp // passes)
    start = time.perf_counter()
    images = [
        np.array(mitsuba.render(loaded, seed=seed * passes + k, spp=per_pass), dtype=np.float64)
        for k in range(passes)
    ]
    seconds = time.perf_counter() - start
    mean, pass_variance = _sample_variance(np.stack(images))
    return {
        "mean": mean,
        "variance": pass_variance * per_pass,
        "seconds": seconds,
        "spp": per_pass * passes,
    }
