"""The gallery's scenes: the project's presets built by :mod:`nerf.scene`, a camera of each
preset's rig, and a chromatic variant of a volume preset for the tracking comparison.

Nothing here describes a scene of its own: a preset is loaded and resolved by
:func:`nerf.scene.load_scene_description` / :func:`nerf.scene.resolve`, built by
:func:`nerf.scene.build.build_scene` and photographed through :func:`nerf.scene.make_rig`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from nerf import reference as ref
from nerf.cameras import Rays, pixel_rays
from nerf.resources import find_preset
from nerf.scene import SceneDescription, load_scene_description, make_rig, resolve
from nerf.scene.build import build_scene, volume_coefficients
from nerf.scene.description import scene_to_dict
from nerf.scene.volumes import CloudVolume, SdfVolume

__all__ = ["GalleryScene", "camera_rays", "chromatic_variant", "load_preset"]

_F64 = torch.float64


@dataclass
class GalleryScene:
    """A built preset (or a variant of one).

    Attributes:
        name: the preset's name (``configs/scenes/<name>.yaml``), or the variant's.
        description: the resolved description it was built from.
        scene: the ``nerf.reference.Scene`` to render.
    """

    name: str
    description: SceneDescription
    scene: ref.Scene

    def resolved(self) -> dict[str, Any]:
        """The resolved description as plain data (for ``gallery.json``: every default and seed
        explicit, so the record holds the scene even if the preset changes)."""
        return scene_to_dict(self.description)


def _with_volume_nodes(description: SceneDescription, nodes: int | None) -> SceneDescription:
    """The description with every baked volume's grid at ``nodes`` per axis (``None``: as is);
    a small gallery bakes small grids, which is where a cloud's build time goes."""
    if nodes is None:
        return description
    volumes = [
        dataclasses.replace(v, resolution=nodes) if isinstance(v, CloudVolume | SdfVolume) else v
        for v in description.volumes
    ]
    return dataclasses.replace(description, volumes=volumes)


def load_preset(name: str, *, volume_nodes: int | None = None) -> GalleryScene:
    """Builds a scene preset (``configs/scenes``) or scene file.

    Args:
        name: the preset or file.
        volume_nodes: nodes per axis of baked volumes (``None``: the preset's).
    """
    description = resolve(load_scene_description(find_preset(name, "scenes")))
    description = _with_volume_nodes(description, volume_nodes)
    return GalleryScene(name, description, build_scene(description).scene)


def camera_rays(scene: GalleryScene, resolution: int, view: int = 0) -> Rays:
    """``(H, W)`` pixel-centre rays (float64) of test view ``view`` of the preset's rig (its
    spiral), at ``resolution`` pixels a side."""
    description = resolve(scene.description, resolution=resolution)
    rig = make_rig(description.camera, description.bbox, description.seed)
    test = rig.splits["test"]
    if not 0 <= view < len(test):
        raise ValueError(f"{scene.name}: view {view} is not one of {len(test)} test views")
    return pixel_rays(test.intrinsics, test.poses[view], dtype=_F64)


def chromatic_variant(
    base: GalleryScene,
    sigma_t_rgb_scale: tuple[float, float, float],
    albedo: tuple[float, float, float],
) -> GalleryScene:
    """The preset with its first baked volume made chromatic: extinction
    ``sigma_t_rgb = sigma_t * sigma_t_rgb_scale`` and single-scattering ``albedo`` per channel.

    The density field is the preset's own (:func:`nerf.scene.build.volume_coefficients`), baked
    at the preset's grid resolution; the other media, surfaces, lights and environment are the
    preset's. Where the channels' extinctions differ, delta and decomposition tracking follow
    one hero channel and spectral tracking all three (Kutz et al. 2017): what the tracking
    figure compares.

    Raises:
        ValueError: the preset has no baked (cloud or SDF) volume.
    """
    description = base.description
    baked = [i for i, v in enumerate(description.volumes) if isinstance(v, CloudVolume | SdfVolume)]
    if not baked:
        raise ValueError(f"{base.name}: no cloud or SDF volume to make chromatic")
    volume = description.volumes[baked[0]]
    gray = volume_coefficients(volume)
    scale = torch.tensor(sigma_t_rgb_scale, dtype=_F64)
    single_scattering = torch.tensor(albedo, dtype=_F64)

    def coefficients(points: torch.Tensor) -> dict[str, torch.Tensor]:
        values = gray(points)
        return {
            "sigma_t": values["sigma_t"][:, None] * scale,  # (N, 3)
            "albedo": single_scattering.expand(points.shape[0], 3),
            "emission": values["emission"],
        }

    media = list(base.scene.media)  # built in description order
    media[baked[0]] = ref.bake_medium(coefficients, description.bbox, volume.resolution, g=volume.g)
    scene = ref.Scene(
        media=media,
        surfaces=base.scene.surfaces,
        lights=base.scene.lights,
        environment=base.scene.environment,
        bbox=description.bbox,
    )
    return GalleryScene(f"{base.name}-chromatic", description, scene)
