"""Lights and the environment: point and directional lights, light from infinity.

Area lights are not here: they are surfaces with an emissive material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from .values import Vec3, check_color

__all__ = [
    "DirectionalLightSpec",
    "EnvironmentSpec",
    "GradientEnvironment",
    "LightSpec",
    "PointLightSpec",
    "UniformEnvironment",
]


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
        check_color("intensity", self.intensity)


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
        check_color("irradiance", self.irradiance)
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
        check_color("color", self.color)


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
        check_color("top", self.top)
        check_color("bottom", self.bottom)


EnvironmentSpec = UniformEnvironment | GradientEnvironment
