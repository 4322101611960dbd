"""The physically based reference renderer: ground-truth images of procedural scenes.

Build a :class:`Scene` from media (:class:`HomogeneousMedium`, :class:`GridMedium`,
:class:`GaussianMixtureMedium`, or :func:`bake_medium` of a procedural field), surfaces
(:class:`Surface` = trimesh mesh + :class:`Material`; emissive ones are area lights), lights
(:class:`PointLight`, :class:`DirectionalLight`) and an :class:`EnvironmentLight`, then render
:class:`nerf.cameras.Rays` with

* :func:`render_emission_absorption`: NeRF's image model, exact for Gaussian mixtures;
* :func:`path_trace`: Monte Carlo solution of the full radiative transfer equation.

Conventions: world space, float64 internally, unit ray directions (``t`` is distance), RGB
coefficients in 1/length, radiance linear. Directions ``wo``/``wi`` point away from the
scattering point (:mod:`nerf.reference.phase`).
"""

from .grid import GridMedium, bake_medium
from .integrators import RenderResult, primary_pass, render_emission_absorption
from .intersect import Hit, MeshIntersector, embree_available
from .lights import AreaLights, DirectionalLight, EnvironmentLight, LightSample, PointLight
from .majorant import MajorantGrid
from .media import GaussianMixtureMedium, HomogeneousMedium, Medium
from .path_tracing import path_trace
from .phase import HenyeyGreenstein
from .scene import MediumCoefficients, Scene
from .surfaces import Material, Surface
from .tracking import TRACKING_MODES, Flight, sample_flight, transmittance

__all__ = [
    "TRACKING_MODES",
    "AreaLights",
    "DirectionalLight",
    "EnvironmentLight",
    "Flight",
    "GaussianMixtureMedium",
    "GridMedium",
    "HenyeyGreenstein",
    "Hit",
    "HomogeneousMedium",
    "LightSample",
    "MajorantGrid",
    "Material",
    "Medium",
    "MediumCoefficients",
    "MeshIntersector",
    "PointLight",
    "RenderResult",
    "Scene",
    "Surface",
    "bake_medium",
    "embree_available",
    "path_trace",
    "primary_pass",
    "render_emission_absorption",
    "sample_flight",
    "transmittance",
]
