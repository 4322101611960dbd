"""Mitsuba 3 as a rendering backend of the scene datasets (``render.backend: mitsuba``).

A built reference scene is translated, object by object, into a Mitsuba 3 scene and each view's
radiance is rendered by Mitsuba's ``volpath`` integrator (``scalar_rgb``, one thread per
process), in up to :data:`MAX_PASSES` independent passes whose spread gives the standard
error. What is deterministic in a view -- alpha ``1 - T``, depth, normals, and the environment
seen directly through the scene, which the datasets leave out (Blender ``film_transparent``) --
comes from the reference renderer's own primary pass (:func:`nerf.reference.primary_pass`),
area-sampled exactly as the reference backend does, so the two backends write the same files
with the same meaning. The reference renderer stays the default; Mitsuba is a cross-check and
a fast path for users who have it (``pip install ".[mitsuba]"``).

Only what Mitsuba expresses *exactly* is translated (:func:`unsupported` lists the rest, and
:func:`check_expressible` turns it into one-line errors):

* media: homogeneous (a box, or a sphere) and trilinear grids (``bake_medium`` volumes), neither
  emissive; at most one medium at any point. A grid's nodes become the voxel centres of a
  Mitsuba ``gridvolume`` whose box is ours grown by half a node spacing, bounded by a cube over
  our box (so the interpolants agree everywhere inside and both are empty outside).
* surfaces: Lambertian (``twosided`` ``diffuse``) and the glossy blend (``blendbsdf`` of the
  diffuse lobe and a GGX ``roughconductor`` with ``material: none``, reflectance 1: our BRDF has
  no Fresnel factor). Mitsuba's GGX masking is the separable Smith term, ours the
  height-correlated one; they differ by under 1 % unless both directions graze. Albedo:
  constant, or a solid checkerboard, exact after slicing the mesh along the checker planes.
  Emissive surfaces must be closed meshes with outward normals: Mitsuba's area lights emit on
  the front side only, ours on both, which is the same where the inside is never seen.
* lights: point, directional, uniform environment, and the vertical gradient as a lat-long
  ``envmap`` of :data:`ENVIRONMENT_ROWS` rows (linear interpolation between rows of a function
  linear in ``cos theta``: error below 2e-6 of ``top - bottom``).
* cameras: pinholes with square pixels and no lens distortion; a camera inside a medium starts
  its paths in it.

Mitsuba's ``max_depth`` counts path segments, one more than our vertices; its free flights and
roulette are its own (``render.tracking``/``guiding`` are the reference's). Both are unbiased:
their images agree per pixel within Monte Carlo error (``tests/test_scene_mitsuba.py``).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from nerf import reference as ref
from nerf.cameras import Intrinsics, Rays
from nerf.errors import SceneError

from .procedural import CheckerTexture, derive_seed
from .views import ALPHA_EPSILON, RayRender, ViewImages, render_view

__all__ = [
    "ENVIRONMENT_ROWS",
    "MAX_PASSES",
    "MitsubaViews",
    "check_expressible",
    "mitsuba_available",
    "sensor_dict",
    "unsupported",
]

VARIANT = "scalar_rgb"
MAX_PASSES = 8  # independent Mitsuba renders per view: their spread is the standard error
ENVIRONMENT_ROWS = 1024  # rows of the lat-long map of a gradient environment
_CHECKER_SHIFT = 1e-4  # CheckerTexture's floor(scale p + 1e-4): its cell faces


def mitsuba_available() -> bool:
    """Whether Mitsuba 3 can be imported (checked without importing it)."""
    return importlib.util.find_spec("mitsuba") is not None


# --------------------------------------------------------------------------------------------
# What can be translated
# --------------------------------------------------------------------------------------------


def _medium_form(medium: ref.Medium) -> tuple[int, list[float], Any, Any] | None:
    if isinstance(medium, ref.HomogeneousMedium | ref.GridMedium):
        return medium.native_form()
    return None


def _boxes_overlap(a: ref.Medium, b: ref.Medium) -> bool:
    lo = torch.maximum(a.bbox_min, b.bbox_min)
    hi = torch.minimum(a.bbox_max, b.bbox_max)
    return bool((hi > lo).all())


def unsupported(scene: ref.Scene) -> list[str]:
    """What of ``scene`` Mitsuba cannot render exactly, one phrase each (empty: all of it)."""
    reasons = []
    for k, medium in enumerate(scene.media):
        form = _medium_form(medium)
        if form is None:
            reasons.append(
                f"volume {k} is a {type(medium).__name__} (Mitsuba takes homogeneous and grid "
                "media)"
            )
            continue
        if medium.emits():
            reasons.append(f"volume {k} is emissive (Mitsuba's volpath has no medium emission)")
        if form[0] == 1:
            radii = medium.bbox_max - medium.bbox_min
            if float(radii.max() - radii.min()) > 1e-9 * float(radii.max()):
                reasons.append(f"volume {k} is an ellipsoid that is not a sphere")
        for j in range(k):
            if _boxes_overlap(scene.media[j], medium):
                reasons.append(f"volumes {j} and {k} overlap (Mitsuba has one medium per point)")
    for k, surface in enumerate(scene.surfaces):
        material = surface.material
        if callable(material.albedo) and not isinstance(material.albedo, CheckerTexture):
            reasons.append(
                f"surface {k} has a {type(material.albedo).__name__} albedo (only constant and "
                "checker albedos translate exactly)"
            )
        if material.is_emissive:
            mesh = surface.mesh
            closed = mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
            if not closed:
                reasons.append(
                    f"surface {k} is emissive but not a closed mesh with outward normals "
                    "(Mitsuba's area lights are one-sided)"
                )
    return reasons


def check_expressible(scene: ref.Scene, name: str = "the scene") -> None:
    """Raises :class:`SceneError` (one line) unless Mitsuba can render ``scene`` exactly and is
    installed."""
    reasons = unsupported(scene)
    if reasons:
        raise SceneError(
            f"{name}: render.backend 'mitsuba' cannot express it: {'; '.join(reasons)}; "
            "use backend 'reference'"
        )
    if not mitsuba_available():
        raise SceneError(
            f"{name}: render.backend 'mitsuba' needs Mitsuba 3: pip install 'nerf[mitsuba]' "
            "(or mitsuba>=3.5)"
        )


# --------------------------------------------------------------------------------------------
# The translation (in the rendering process, after ``mitsuba.set_variant``)
# --------------------------------------------------------------------------------------------


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}


def _box_transform(mi, lo, hi):
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return mi.ScalarTransform4f().translate(centre.tolist()) @ mi.ScalarTransform4f().scale(
        half.tolist()
    )


def _grid_volume(mi, nodes: np.ndarray, lo, hi) -> dict:
    """A ``gridvolume`` whose voxel centres are the nodes ``(Nx, Ny, Nz, C)`` of ``[lo, hi]``."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    count = np.asarray(nodes.shape[:3], dtype=np.float64)
    spacing = (hi - lo) / (count - 1.0)
    grid_lo, size = lo - 0.5 * spacing, (hi - lo) + spacing
    data = np.ascontiguousarray(nodes.transpose(2, 1, 0, 3), dtype=np.float32)  # [z, y, x, c]
    to_world = mi.ScalarTransform4f().translate(grid_lo.tolist()) @ mi.ScalarTransform4f().scale(
        size.tolist()
    )
    return {
        "type": "gridvolume",
        "grid": mi.VolumeGrid(data),
        "filter_type": "trilinear",
        "to_world": to_world,
    }


def _medium(mi, medium: ref.Medium) -> tuple[dict, dict]:
    """``(medium dict, bounding shape dict)`` of a homogeneous or grid medium."""
    kind, values, shape, data = _medium_form(medium)
    lo, hi = medium.bbox_min.tolist(), medium.bbox_max.tolist()
    phase = {"type": "hg", "g": float(medium.phase.g)}
    if kind in (0, 1):
        sigma_a, sigma_s = np.asarray(values[0:3]), np.asarray(values[3:6])
        sigma_t = sigma_a + sigma_s
        albedo = np.divide(sigma_s, sigma_t, out=np.zeros(3), where=sigma_t > 0)
        # Mitsuba reads an RGB in [0, 1] only: sigma_t is its scale times a normalised colour.
        scale = float(sigma_t.max())
        out = {
            "type": "homogeneous",
            "sigma_t": _rgb(sigma_t / scale if scale > 0 else sigma_t),
            "scale": scale,
            "albedo": _rgb(albedo),
        }
        if kind == 0:
            bound = {"type": "cube", "to_world": _box_transform(mi, lo, hi)}
        else:
            centre = [0.5 * (a + b) for a, b in zip(lo, hi, strict=True)]
            bound = {"type": "sphere", "center": centre, "radius": 0.5 * (hi[0] - lo[0])}
    else:
        nodes = data.numpy()
        k, albedo_at = shape[3], shape[4]
        scale = np.asarray(values[0:3])
        density = nodes[..., :k]
        if k == 1 and np.all(scale == scale[0]):
            sigma_t = density * scale[0]
        else:
            sigma_t = np.broadcast_to(density, (*density.shape[:3], 3)) * scale
        out = {
            "type": "heterogeneous",
            "sigma_t": _grid_volume(mi, sigma_t, lo, hi),
            "scale": 1.0,
            "albedo": (
                _rgb(values[3:6])
                if albedo_at < 0
                else _grid_volume(mi, nodes[..., albedo_at : albedo_at + 3], lo, hi)
            ),
        }
        bound = {"type": "cube", "to_world": _box_transform(mi, lo, hi)}
    out["phase"] = phase
    return out, bound


def _checker_parts(mesh: trimesh.Trimesh, texture: CheckerTexture) -> list[tuple[Any, Any]]:
    """The mesh cut along the checker's cell faces, split into its two colours."""
    pieces = mesh.copy()
    lo, hi = pieces.bounds
    for axis in range(3):
        normal = np.zeros(3)
        normal[axis] = 1.0
        first = math.floor(lo[axis] * texture.scale + _CHECKER_SHIFT) + 1
        last = math.floor(hi[axis] * texture.scale + _CHECKER_SHIFT)
        for cell in range(first, last + 1):
            origin = normal * (cell - _CHECKER_SHIFT) / texture.scale
            halves = []
            for sign in (1.0, -1.0):
                vertices, faces = trimesh.intersections.slice_faces_plane(
                    pieces.vertices, pieces.faces, sign * normal, origin
                )[:2]
                if len(faces):
                    halves.append(trimesh.Trimesh(vertices, faces, process=False))
            pieces = trimesh.util.concatenate(halves)
    centroids = torch.tensor(np.array(pieces.triangles_center), dtype=torch.float64)
    colour = texture(centroids)
    first_colour = torch.tensor(texture.color_a, dtype=torch.float64)
    is_a = (colour == first_colour).all(-1).numpy()
    parts = []
    for selection, albedo in ((is_a, texture.color_a), (~is_a, texture.color_b)):
        if selection.any():
            parts.append((pieces.submesh([np.nonzero(selection)[0]], append=True), albedo))
    return parts


def _bsdf(material: ref.Material, albedo) -> dict:
    diffuse = {"type": "diffuse", "reflectance": _rgb(albedo)}
    if material.specular == 0.0:
        return {"type": "twosided", "bsdf": diffuse}
    gloss = {
        "type": "roughconductor",
        "material": "none",
        "distribution": "ggx",
        "alpha": float(material.alpha),
    }
    blend = {"type": "blendbsdf", "weight": float(material.specular), "a": diffuse, "b": gloss}
    return {"type": "twosided", "bsdf": blend}


def _environment(mi, environment: ref.EnvironmentLight) -> dict:
    top, bottom = environment.top.numpy(), environment.bottom.numpy()
    if np.array_equal(top, bottom):
        return {"type": "constant", "radiance": _rgb(top)}
    # Row r of a lat-long map looks at polar angle pi (r + 1/2) / R from the map's +Y, which
    # the rotation turns into world +Z (our up axis).
    theta = math.pi * (np.arange(ENVIRONMENT_ROWS) + 0.5) / ENVIRONMENT_ROWS
    s = 0.5 * (np.cos(theta) + 1.0)
    rows = bottom[None] + s[:, None] * (top - bottom)[None]
    image = np.ascontiguousarray(np.repeat(rows[:, None], 8, axis=1), dtype=np.float32)
    return {
        "type": "envmap",
        "bitmap": mi.Bitmap(image),
        "to_world": mi.ScalarTransform4f().rotate([1.0, 0.0, 0.0], 90.0),
    }


def _scene_dict(mi, scene: ref.Scene, max_depth: int, folder: Path) -> tuple[dict, list]:
    """The Mitsuba scene dict (without sensor) and the loaded medium objects, by medium."""
    out: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth) + 1},
    }
    media = []
    for k, medium in enumerate(scene.media):
        medium_dict, bound = _medium(mi, medium)
        loaded = mi.load_dict(medium_dict)
        media.append(loaded)
        out[f"medium_{k}"] = {**bound, "bsdf": {"type": "null"}, "interior": loaded}
    for k, surface in enumerate(scene.surfaces):
        material = surface.material
        albedo = material.albedo
        if isinstance(albedo, CheckerTexture):
            parts = _checker_parts(surface.mesh, albedo)
        else:
            parts = [(surface.mesh, albedo.tolist())]
        for j, (mesh, part_albedo) in enumerate(parts):
            path = folder / f"surface_{k}_{j}.ply"
            mesh.export(path)
            shape = {
                "type": "ply",
                "filename": str(path),
                "face_normals": True,  # flat: the geometric normal, as ours
                "bsdf": _bsdf(material, part_albedo),
            }
            if material.is_emissive:
                shape["emitter"] = {"type": "area", "radiance": _rgb(material.emission)}
            out[f"surface_{k}_{j}"] = shape
    for k, light in enumerate(scene.lights):
        if isinstance(light, ref.PointLight):
            out[f"light_{k}"] = {
                "type": "point",
                "position": light.position.tolist(),
                "intensity": _rgb(light.intensity),
            }
        else:
            out[f"light_{k}"] = {
                "type": "directional",
                "direction": light.direction.tolist(),
                "irradiance": _rgb(light.irradiance),
            }
    if scene.environment is not None:
        out["environment"] = _environment(mi, scene.environment)
    return out, media


def sensor_dict(mi, intrinsics: Intrinsics, c2w, spp: int, medium=None) -> dict:
    """A Mitsuba ``perspective`` sensor that sends the rays of :func:`nerf.cameras.pixel_rays`
    (OpenGL ``c2w``: looking down -Z, +Y up) through a box-filtered film of ``spp`` samples."""
    if intrinsics.distortion is not None:
        raise SceneError("render.backend 'mitsuba': cameras with lens distortion")
    if abs(intrinsics.fx - intrinsics.fy) > 1e-9 * intrinsics.fx:
        raise SceneError("render.backend 'mitsuba': cameras with non-square pixels (fx != fy)")
    width, height = intrinsics.width, intrinsics.height
    pose = np.eye(4)
    pose[:3] = torch.as_tensor(c2w, dtype=torch.float64)[:3].numpy()
    to_world = pose @ np.diag([-1.0, 1.0, -1.0, 1.0])  # Mitsuba's camera looks down +Z, x left
    out = {
        "type": "perspective",
        "fov": math.degrees(2.0 * math.atan(width / (2.0 * intrinsics.fx))),
        "fov_axis": "x",
        "principal_point_offset_x": -(intrinsics.cx - 0.5 * width) / width,
        "principal_point_offset_y": -(intrinsics.cy - 0.5 * height) / height,
        "near_clip": 1e-6,
        "far_clip": 1e7,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": width,
            "height": height,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    if medium is not None:
        out["medium"] = medium
    return out


def _pass_counts(spp: int, passes: int) -> list[int]:
    count = max(1, min(passes, spp))
    return [spp // count + (k < spp % count) for k in range(count)]


# --------------------------------------------------------------------------------------------
# Views
# --------------------------------------------------------------------------------------------


class MitsubaViews:
    """Renders whole views of a reference scene with Mitsuba (the dataset writer calls
    :meth:`render_view` in place of :func:`nerf.scene.views.render_view`).

    Args:
        scene: a :class:`nerf.reference.Scene` that :func:`unsupported` accepts.
        spp: samples per pixel of every view.
        max_depth: scattering vertices per path (as the reference's ``max_depth``).
        tolerance: the primary pass's quadrature tolerance (``render.tolerance``).
        passes: independent Mitsuba renders per view (at most ``spp``).
        name: the scene's name, for error messages.
    """

    def __init__(
        self,
        scene: ref.Scene,
        spp: int,
        max_depth: int,
        tolerance: float = 1e-4,
        passes: int = MAX_PASSES,
        name: str = "the scene",
    ) -> None:
        check_expressible(scene, name)
        self.scene, self.spp, self.max_depth = scene, int(spp), int(max_depth)
        self.tolerance, self.passes = float(tolerance), int(passes)
        self._loaded: dict[str, Any] = {}  # pid, scene, media: shared by with_spp copies

    def with_spp(self, spp: int) -> MitsubaViews:
        """The same views at another ``spp``, sharing the translated scene (loaded once per
        process for all of them)."""
        other = copy.copy(self)
        other.spp = int(spp)
        return other

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_loaded": {}}  # Mitsuba objects stay in their process

    def _mitsuba(self):
        """``(mitsuba, loaded scene, media)``, loaded once per process (never across a fork:
        a forked worker loads its own)."""
        import drjit
        import mitsuba as mi

        if self._loaded.get("pid") != os.getpid():
            mi.set_variant(VARIANT)
            drjit.set_thread_count(max(1, torch.get_num_threads()))
            with tempfile.TemporaryDirectory() as folder:
                scene_dict, media = _scene_dict(mi, self.scene, self.max_depth, Path(folder))
                loaded = mi.load_dict(scene_dict)
            self._loaded.update(pid=os.getpid(), scene=loaded, media=media)
        return mi, self._loaded["scene"], self._loaded["media"]

    def radiance(
        self, intrinsics: Intrinsics, c2w, seed: int
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(mean (H, W, 3), standard error or None)`` float64: Mitsuba's pixel estimates of
        the radiance (environment included) from :meth:`passes` independent renders."""
        mi, loaded, media = self._mitsuba()
        origin = torch.as_tensor(c2w, dtype=torch.float64)[:3, 3]
        inside = [k for k, m in enumerate(self.scene.media) if bool(m.contains(origin[None])[0])]
        medium = media[inside[0]] if inside else None  # media do not overlap (unsupported())
        counts = _pass_counts(self.spp, self.passes)
        sensor = mi.load_dict(sensor_dict(mi, intrinsics, c2w, counts[0], medium))
        images = []
        for k, count in enumerate(counts):
            pass_seed = derive_seed(seed, "mitsuba", k) & 0x7FFFFFFF
            image = mi.render(loaded, sensor=sensor, seed=pass_seed, spp=count)
            images.append(torch.as_tensor(np.array(image), dtype=torch.float64))
        stack = torch.stack(images)
        weights = torch.tensor(counts, dtype=torch.float64)[:, None, None, None]
        mean = (weights * stack).sum(0) / self.spp
        if len(counts) < 2:
            return mean, None
        # Pass k's mean has variance sigma^2 / n_k: sum n_k (m_k - m)^2 / (K - 1) estimates sigma^2.
        variance = (weights * (stack - mean) ** 2).sum(0) / (len(counts) - 1)
        return mean, (variance / self.spp).sqrt()

    def _geometry(self, rays: Rays, seed: int, depth: torch.Tensor | None = None) -> RayRender:
        """The primary pass of ``rays``: alpha, depth (of the ``depth`` rays: the dataset
        writer's ``RenderFn``), normals, and (as ``rgb``) the environment seen through the
        scene, ``(1 - alpha) L_env(d)``."""
        o = rays.origins.reshape(-1, 3).to(torch.float64)
        d = torch.nn.functional.normalize(rays.directions.reshape(-1, 3).to(torch.float64), dim=-1)
        alpha, distance, normals = ref.primary_pass(self.scene, o, d, self.tolerance, depth=depth)
        alpha = alpha.clamp(0.0, 1.0)
        background = self.scene.environment_radiance(d)
        has_surfaces = bool(self.scene.surfaces)
        return RayRender(
            (1.0 - alpha)[:, None] * background, alpha, distance, normals if has_surfaces else None
        )

    def render_view(
        self,
        intrinsics: Intrinsics,
        c2w,
        seed: int,
        chunk_rays: int,
        pixel_samples: int,
        depth_samples: int | None = None,
    ) -> ViewImages:
        """A view as :func:`nerf.scene.views.render_view` makes it (same fields, same
        meaning): the geometry from the primary pass over ``pixel_samples`` area samples, the
        colour from Mitsuba's ``spp`` paths minus the environment seen directly."""
        geometry = render_view(
            self._geometry, intrinsics, c2w, seed, chunk_rays, pixel_samples, depth_samples
        )
        radiance, error = self.radiance(intrinsics, c2w, seed)
        empty = (geometry.alpha <= ALPHA_EPSILON)[..., None]
        rgb = (radiance - geometry.rgb.to(torch.float64)).clamp_min(0.0)
        rgb = torch.where(empty, 0.0, rgb).float()
        if error is not None:
            error = torch.where(empty, 0.0, error).float()
        return dataclasses.replace(geometry, rgb=rgb, rgb_error=error)
