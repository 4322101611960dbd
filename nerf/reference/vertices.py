"""The vertex estimators of the path tracer: next-event estimation with MIS, surface BSDFs.

:func:`light_samples` samples one light group per vertex and weights area lights and the
environment against BSDF / phase sampling with the power heuristic; :func:`shadow_rays` traces
what they found. :func:`surface_vertex` is a whole batch of surface hits on several surfaces at
once (textures per surface, the lobes with per-row parameters, next-event estimation and BSDF
sampling), in compiled code where the native kernels are available.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import native
from .grid import sole_grid
from .scene import Scene
from .surfaces import lobes_eval, lobes_sample
from .tracking import transmittance
from .vectors import dot

__all__ = [
    "SurfaceVertex",
    "direct_light",
    "light_samples",
    "power_heuristic",
    "shading_point",
    "shadow_rays",
    "surface_albedo",
    "surface_vertex",
]

_F64 = torch.float64


def power_heuristic(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a2, b2 = a * a, b * b
    return torch.where(a2 + b2 > 0, a2 / (a2 + b2).clamp_min(1e-300), 1.0)


def surface_albedo(scene: Scene, surface, points, n):
    """Reflectance ``(n, 3)`` of hits on several surfaces: constant ones from the scene's table,
    textures evaluated once per vertex on their own rows."""
    albedo = scene.surface_albedo[surface.clamp_min(0)]
    for k in scene.textured_surfaces:
        sel = surface == k
        if bool(sel.any()):
            albedo[sel] = scene.surfaces[k].material.albedo_at(points[sel], n[sel])
    return albedo


def light_samples(scene: Scene, points, scatter_eval, u):
    """Next-event estimation's light samples at ``points (n, 3)`` before visibility:
    ``(wi, distance, contribution)``, where ``contribution (n, 3)`` is to be multiplied by the
    visibility and the throughput.

    One light group is chosen uniformly by ``u[:, 0]`` and sampled with ``u[:, 1:4]``; area
    lights and the environment are weighted against BSDF / phase sampling with the power
    heuristic, delta lights are not. ``scatter_eval(wi) -> (f * cos or phase (n, 3), pdf (n,))``
    evaluates the vertex. Each group samples its own rows; the vertex evaluation runs once.
    """
    n = points.shape[0]
    groups = scene.light_groups()
    choice = (u[:, 0] * len(groups)).long().clamp_max(len(groups) - 1)
    p_select = 1.0 / len(groups)
    wi = torch.zeros(n, 3, dtype=_F64)
    value = torch.zeros(n, 3, dtype=_F64)
    pdf_light = torch.zeros(n, dtype=_F64)
    dist = torch.zeros(n, dtype=_F64)
    for j, light in enumerate(groups):
        rows = torch.nonzero(choice == j).squeeze(1) if len(groups) > 1 else torch.arange(n)
        if rows.numel() == 0:
            continue
        sample = light.sample(points[rows], u[rows, 1:4])
        wi[rows], value[rows], pdf_light[rows] = sample.wi, sample.value, sample.pdf
        dist[rows] = sample.distance
    f, pdf_f = scatter_eval(wi)
    contribution = f * value / p_select
    mis = torch.where(pdf_light > 0, power_heuristic(p_select * pdf_light, pdf_f), 1.0)
    return wi, dist, contribution * mis[:, None]


def shadow_rays(scene: Scene, origin, wi, dist, contribution, settings) -> torch.Tensor:
    """``contribution (n, 3)`` times the visibility of the shadow rays from ``origin`` along
    ``wi`` to ``dist`` (``inf``: a light at infinity): occlusion by the intersector and the
    media's transmittance: exact where every medium has a closed-form optical depth, or where
    the one medium is a density grid and the compiled walk is available (each cell's cubic in
    closed form); ratio tracking otherwise. Rows of zero contribution trace nothing."""
    result = torch.zeros_like(contribution)
    live = torch.nonzero((contribution > 0).any(-1)).squeeze(1)
    if live.numel() == 0:
        return result
    origin, wi, dist, eps = origin[live], wi[live], dist[live], settings.eps
    visible = torch.ones(live.numel(), 3, dtype=_F64)
    if scene.intersector is not None:
        t_max = torch.where(torch.isfinite(dist), dist * (1.0 - 1e-6) - 2.0 * eps, dist)
        visible = visible * (~scene.intersector.occluded(origin, wi, t_max))[:, None]
    if scene.majorant is not None and scene.has_analytic_optical_depth:
        # Closed-form optical depth (homogeneous media, Gaussian mixtures): the exact
        # transmittance, no ratio-tracking noise.
        tau = scene.optical_depth(origin, wi, torch.zeros_like(dist), dist[:, None])[:, 0]
        visible = visible * torch.exp(-tau)
    elif scene.majorant is not None:
        # One density grid: its exact transmittance by the compiled walk, without ratio
        # tracking's noise for a little more time (the cross-check's grid cloud: 14 % less
        # variance per sample, the same time; `cloud` at 64 spp: a 1.4 dB higher noise ceiling
        # for up to 17 % more); the tracking mode only concerns free flights.
        grid = sole_grid(scene)
        walked = None
        if grid is not None:
            walked = native.grid_primary(grid, origin, wi, torch.zeros_like(dist), dist, False)
        if walked is not None:
            visible = visible * walked[0]
        else:
            visible = visible * transmittance(
                scene, origin, wi, dist, mode=settings.tracking, generator=settings.generator
            )
    result[live] = contribution[live] * visible
    return result


def direct_light(scene: Scene, points, scatter_eval, settings) -> torch.Tensor:
    """Next-event estimate ``(n, 3)`` (to be multiplied by the throughput) at the medium
    vertices ``points (n, 3)``: :func:`light_samples` (its own uniform numbers) and
    :func:`shadow_rays` from the points themselves."""
    n = points.shape[0]
    if not scene.light_groups() or n == 0:
        return torch.zeros(n, 3, dtype=_F64)
    u = torch.rand(n, 4, dtype=_F64, generator=settings.generator)
    wi, dist, contribution = light_samples(scene, points, scatter_eval, u)
    return shadow_rays(scene, points, wi, dist, contribution, settings)


@dataclass
class SurfaceVertex:
    """What a surface vertex gives its path (:func:`surface_vertex`), one row per hit.

    Attributes:
        shadow_origin, shadow_direction: ``(n, 3)`` next-event estimation's shadow ray (its
            origin offset along the shading normal).
        shadow_distance: ``(n,)`` distance to the sampled light point (``inf`` at infinity).
        contribution: ``(n, 3)`` the light sample's ``f cos L / pdf`` with its MIS weight,
            before visibility and throughput.
        next_origin, next_direction: ``(n, 3)`` the BSDF-sampled continuation.
        next_weight: ``(n, 3)`` its ``f cos / pdf``; next_pdf: ``(n,)`` its pdf.
    """

    shadow_origin: torch.Tensor
    shadow_direction: torch.Tensor
    shadow_distance: torch.Tensor
    contribution: torch.Tensor
    next_origin: torch.Tensor
    next_direction: torch.Tensor
    next_weight: torch.Tensor
    next_pdf: torch.Tensor


def shading_point(origin, direction, t, normal) -> tuple[torch.Tensor, torch.Tensor]:
    """``(points, shading normals)`` of rays ``origin, direction (n, 3)`` hitting at ``t (n,)``
    a face of geometric normal ``normal (n, 3)``: the normal flipped to the side of the viewer
    (surfaces are two-sided)."""
    points = origin + t[:, None] * direction
    return points, normal * torch.where(dot(normal, -direction) >= 0, 1.0, -1.0)[:, None]


def surface_vertex(scene: Scene, origin, direction, t, normal, surface, u, eps) -> SurfaceVertex:
    """The surface vertices of rays ``origin, direction (n, 3)`` hitting at ``t (n,)`` a face
    of geometric normal ``normal (n, 3)`` of surface index ``surface (n,)``, from the uniform
    numbers ``u (n, 7)``: light choice and sample (``u[:, :4]``, :func:`light_samples`), BSDF
    sample (``u[:, 4:]``). In compiled code where the native kernels are available
    (:mod:`nerf.reference.native_surfaces`, the same values from the same ``u``), else here."""
    from . import native_surfaces

    albedo = None
    if scene.textured_surfaces:
        points, shading = shading_point(origin, direction, t, normal)
        albedo = surface_albedo(scene, surface, points, shading)
    # The kernel finds the point and flips the normal itself.
    vertex = native_surfaces.surface_vertex(
        scene, origin, direction, t, normal, surface, albedo, u, eps
    )
    if vertex is not None:
        return SurfaceVertex(*vertex)
    points, normal = shading_point(origin, direction, t, normal)
    wo = -direction
    if albedo is None:
        albedo = scene.surface_albedo[surface.clamp_min(0)]
    specular, alpha = scene.surface_specular[surface], scene.surface_alpha[surface]
    offset = points + eps * normal
    n = points.shape[0]
    if scene.light_groups():

        def bsdf_eval(wi):
            f, pdf = lobes_eval(wo, wi, normal, albedo, specular, alpha)
            return f * dot(wi, normal).clamp_min(0.0)[:, None], pdf

        wi, dist, contribution = light_samples(scene, points, bsdf_eval, u)
    else:
        wi, dist = torch.zeros(n, 3, dtype=_F64), torch.zeros(n, dtype=_F64)
        contribution = torch.zeros(n, 3, dtype=_F64)
    next_wi, weight, pdf = lobes_sample(wo, normal, u[:, 4:], albedo, specular, alpha)
    return SurfaceVertex(offset, wi, dist, contribution, offset, next_wi, weight, pdf)
