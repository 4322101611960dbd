"""Shapes: one family of geometric primitives, each a triangle mesh and/or a signed distance.

Every shape's parameters are declared once, here. What a shape becomes is decided by where the
scene file writes it, not by a key:

* under ``surfaces:`` it is a triangle mesh (``trimesh.creation``), with a material
  (:class:`nerf.scene.surfaces.Surface`, which writes the shape's keys inline);
* in the ``shapes:`` of an SDF volume (``volumes: - type: sdf``) it is a signed distance
  function, turned into density (:class:`nerf.scene.volumes.SdfVolume`).

``MESH`` and ``SDF`` say which a shape can be. The primitives (sphere, box, torus, capsule,
cylinder) can be both; a mesh file is a mesh only. The keys are the same either way::

    surfaces:
      - {shape: torus, major_radius: 0.4, minor_radius: 0.1, material: {albedo: [1, 0, 0]}}
    volumes:
      - {type: sdf, shapes: [{shape: torus, major_radius: 0.4, minor_radius: 0.1}]}

Parameters that only set the triangulation (``subdivisions``, ``sections``) are *mesh-only*: an
SDF is exact, so an SDF volume refuses them at any value other than their default. ``icosphere``
is another name of ``sphere`` (the mesh it becomes). :mod:`nerf.scene.build` makes the meshes and
the distance functions.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .values import Vec3

__all__ = [
    "SHAPES",
    "Box",
    "Capsule",
    "Cylinder",
    "MeshFile",
    "SdfShapeSpec",
    "Shape",
    "ShapeSpec",
    "Sphere",
    "Torus",
    "Transform",
]

_MESH_ONLY = {"mesh_only": True}
"""Field metadata of a parameter that only sets the triangulation of the mesh."""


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


@dataclass(kw_only=True)
class Shape:
    """What every shape has: its tag key, what it can become, and its placement."""

    TAG_KEY: ClassVar[str] = "shape"
    TAG: ClassVar[str | None] = None
    TAG_ALIASES: ClassVar[tuple[str, ...]] = ()
    MESH: ClassVar[bool] = True
    """The shape can be a triangle mesh (a surface)."""
    SDF: ClassVar[bool] = True
    """The shape can be a signed distance (inside an SDF volume)."""
    transform: Transform = field(default_factory=Transform)
    """Placement of the shape (an SDF takes a uniform scale only)."""

    def mesh_only_settings(self) -> list[str]:
        """The mesh-only parameters set to other than their default (meaningless for an SDF)."""
        return [
            f.name
            for f in dataclasses.fields(self)
            if f.metadata.get("mesh_only") and getattr(self, f.name) != f.default
        ]


@dataclass(kw_only=True)
class Sphere(Shape):
    """Sphere of ``radius`` centred at the origin; as a mesh, ``trimesh.creation.icosphere``."""

    TAG: ClassVar[str] = "sphere"
    TAG_ALIASES: ClassVar[tuple[str, ...]] = ("icosphere",)
    radius: float = 0.5
    """Sphere radius."""
    subdivisions: int = field(default=3, metadata=_MESH_ONLY)
    """Icosahedron subdivisions of the mesh (3 gives 1280 faces; mesh only)."""

    def __post_init__(self) -> None:
        if self.radius <= 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")
        if not 0 <= self.subdivisions <= 6:
            raise ValueError(f"subdivisions must be in [0, 6], got {self.subdivisions}")


@dataclass(kw_only=True)
class Box(Shape):
    """Box of full extents ``size`` centred at the origin (``trimesh.creation.box``)."""

    TAG: ClassVar[str] = "box"
    size: Vec3 = (1.0, 1.0, 1.0)
    """Full extents along x, y, z."""

    def __post_init__(self) -> None:
        if min(self.size) <= 0:
            raise ValueError(f"size must be > 0, got {list(self.size)}")


@dataclass(kw_only=True)
class Torus(Shape):
    """Torus around the z axis (``trimesh.creation.torus``)."""

    TAG: ClassVar[str] = "torus"
    major_radius: float = 0.5
    """Distance from the centre to the tube's centre line."""
    minor_radius: float = 0.15
    """Tube radius."""
    major_sections: int = field(default=48, metadata=_MESH_ONLY)
    """Mesh segments around the ring (mesh only)."""
    minor_sections: int = field(default=24, metadata=_MESH_ONLY)
    """Mesh segments around the tube (mesh only)."""

    def __post_init__(self) -> None:
        if not 0 < self.minor_radius < self.major_radius:
            raise ValueError("need 0 < minor_radius < major_radius")
        if self.major_sections < 3 or self.minor_sections < 3:
            raise ValueError("sections must be >= 3")


@dataclass(kw_only=True)
class Capsule(Shape):
    """Capsule along z: the segment from ``-height/2`` to ``+height/2`` inflated by ``radius``
    (``trimesh.creation.capsule``); its total length is ``height + 2 radius``."""

    TAG: ClassVar[str] = "capsule"
    radius: float = 0.25
    """Radius of the cylinder and of the round caps."""
    height: float = 0.5
    """Distance between the two cap centres."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.height < 0:
            raise ValueError("radius must be > 0 and height >= 0")


@dataclass(kw_only=True)
class Cylinder(Shape):
    """Capped cylinder along z, centred at the origin (``trimesh.creation.cylinder``)."""

    TAG: ClassVar[str] = "cylinder"
    radius: float = 0.3
    """Cylinder radius."""
    height: float = 0.8
    """Full height."""
    sections: int = field(default=48, metadata=_MESH_ONLY)
    """Mesh segments around the axis (mesh only)."""

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.height <= 0 or self.sections < 3:
            raise ValueError("radius and height must be > 0 and sections >= 3")


@dataclass(kw_only=True)
class MeshFile(Shape):
    """A mesh file (OBJ, PLY, STL, ... anything ``trimesh.load`` reads); a mesh only."""

    TAG: ClassVar[str] = "mesh"
    SDF: ClassVar[bool] = False
    path: str
    """The mesh file, relative to the scene YAML (resolved to an absolute path on load)."""
    fit: float | None = None
    """If set, recentre the mesh at the origin and scale its largest extent to this size."""

    def __post_init__(self) -> None:
        if not self.path:
            raise ValueError("path must not be empty")
        if self.fit is not None and self.fit <= 0:
            raise ValueError(f"fit must be > 0, got {self.fit}")


SHAPES: tuple[type[Shape], ...] = (Sphere, Box, Torus, Capsule, Cylinder, MeshFile)
"""The shape family, in the order error messages list them."""

ShapeSpec = Sphere | Box | Torus | Capsule | Cylinder | MeshFile
"""Any shape: ``{shape: sphere|box|torus|capsule|cylinder|mesh, ...}`` (those with ``MESH``)."""

SdfShapeSpec = Sphere | Box | Torus | Capsule | Cylinder
"""The shapes with ``SDF``: ``{shape: sphere|box|torus|capsule|cylinder, ...}``."""
