"""Procedural scenes and the datasets rendered from them.

Pipeline: a YAML scene description (:mod:`.description`) -> seeded procedural content
(:mod:`.procedural`) -> a ``nerf.reference.Scene`` (:mod:`.build`) -> cameras (:mod:`.rig`) ->
a Blender-layout dataset on disk (:mod:`.dataset`). :func:`make_dataset` runs it all;
:func:`cli_main` is the ``nerf-make-scene`` command.
"""

from .cli import cli_main
from .dataset import DatasetError, RayRender, write_dataset
from .description import SceneDescription, SceneError, load_scene_description, resolve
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
    "cli_main",
    "load_scene_description",
    "make_dataset",
    "make_rig",
    "resolve",
    "write_dataset",
]
