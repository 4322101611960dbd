"""Surfaces: shapes made triangle meshes, with a material (and its texture).

A surface is written flat, the shape's keys inline next to ``material``::

    surfaces:
      - shape: sphere            # or icosphere: any shape of nerf.scene.shapes
        radius: 0.4
        transform: {translate: [0, 0, 0.2]}
        material: {kind: glossy, albedo: {type: checker, scale: 6}, roughness: 0.2}

An emissive material makes the surface an area light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from nerf.schema import INLINE

from .shapes import ShapeSpec
from .values import Vec3, check_color

__all__ = ["CheckerSpec", "MaterialSpec", "NoiseSpec", "Surface"]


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
        check_color("color_a", self.color_a, upper=1.0)
        check_color("color_b", self.color_b, upper=1.0)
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
        check_color("color_a", self.color_a, upper=1.0)
        check_color("color_b", self.color_b, upper=1.0)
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
            check_color("albedo", self.albedo, upper=1.0)
        check_color("emission", self.emission)
        if not 0.0 <= self.specular <= 1.0:
            raise ValueError(f"specular must be in [0, 1], got {self.specular}")
        if not 0.0 < self.roughness <= 1.0:
            raise ValueError(f"roughness must be in (0, 1], got {self.roughness}")


@dataclass(kw_only=True)
class Surface:
    """A shape as a triangle mesh (``nerf.scene.build.build_mesh``) with a material."""

    shape: ShapeSpec = field(metadata=INLINE)
    """The shape, its keys written inline: ``shape: sphere|box|torus|capsule|cylinder|mesh``
    and the shape's parameters and ``transform``."""
    material: MaterialSpec = field(default_factory=MaterialSpec)
    """The surface material."""
