"""Procedural scenes and the datasets rendered from them.

Pipeline: a YAML scene description (:mod:`.description`, made of :mod:`.shapes`,
:mod:`.surfaces`, :mod:`.volumes`, :mod:`.lights` and :mod:`.rig`) -> seeded procedural content
(:mod:`.procedural`) -> a ``nerf.reference.Scene`` (:mod:`.build`) -> cameras (:mod:`.rig`) ->
a Blender-layout dataset on disk (:mod:`.dataset`). :func:`make_dataset` runs it all
(the ``nerf-make-scene`` command, :func:`nerf.cli.make_scene_main`).
"""

from nerf.errors import DatasetError, SceneError

from .dataset import RayRender, write_dataset
from .description import SceneDescription, load_scene_description, resolve
from .generate import make_dataset
from .rig import BLENDER_CAMERA_ANGLE_X, Rig, RigConfig, make_rig

__all__ = [
    "BLENDER_CAMERA_ANGLE_X",
    "DatasetError",
    "RayRender",
    "Rig",
    "RigConfig",
    "SceneDescription",
    "SceneError",
    "load_scene_description",
    "make_dataset",
    "make_rig",
    "resolve",
    "write_dataset",
]
