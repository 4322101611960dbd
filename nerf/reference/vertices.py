"""The vertex estimators of the path tracer: next-event estimation with MIS, surface BSDFs.

:func:`direct_light` samples one light group per vertex and weights area lights and the
environment against BSDF / phase sampling with the power heuristic; the ``surface_*`` helpers
evaluate and sample a batch of hits on several surfaces at once (textures per surface, then the
lobes with per-row parameters).
"""

from __future__ import annotations

import torch

from .scene import Scene
from .surfaces import lobes_eval, lobes_sample
from .tracking import transmittance

__all__ = ["direct_light", "power_heuristic", "surface_albedo", "surface_eval", "surface_sample"]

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


def surface_eval(scene: Scene, surface, wo, wi, n, points, albedo):
    """BRDF ``f`` (n, 3) and pdf (n,) for hits on several surfaces, in one batch: the materials
    differ only in their lobe parameters once the albedo is known."""
    specular, alpha = scene.surface_specular[surface], scene.surface_alpha[surface]
    return lobes_eval(wo, wi, n, albedo, specular, alpha)


def surface_sample(scene: Scene, surface, wo, n, points, u, albedo):
    """``(wi, weight, pdf)`` sampled from the hits' materials (as :func:`surface_eval`)."""
    specular, alpha = scene.surface_specular[surface], scene.surface_alpha[surface]
    return lobes_sample(wo, n, u, albedo, specular, alpha)


def direct_light(scene: Scene, points, offset_normal, scatter_eval, hero, settings):
    """Next-event estimate ``(n, 3)`` (to be multiplied by the throughput) at ``points (n, 3)``.

    One light group is chosen uniformly; area lights and the environment are weighted against
    BSDF / phase sampling with the power heuristic, delta lights are not. ``scatter_eval(rows,
    wi) -> (f * cos or phase (m, 3), pdf (m,))`` evaluates the vertex for a subset of rows. Each
    group samples its own rows; the vertex evaluation and the shadow rays then run once for all.
    """
    n, generator, eps = points.shape[0], settings.generator, settings.eps
    result = torch.zeros(n, 3, dtype=_F64)
    groups = scene.light_groups()
    if not groups or n == 0:
        return result
    choice = torch.randint(len(groups), (n,), generator=generator)
    p_select = 1.0 / len(groups)
    u = torch.rand(n, 3, dtype=_F64, generator=generator)
    wi = torch.zeros(n, 3, dtype=_F64)
    value = torch.zeros(n, 3, dtype=_F64)
    pdf_light = torch.zeros(n, dtype=_F64)
    dist = torch.zeros(n, dtype=_F64)
    for j, light in enumerate(groups):
        rows = torch.nonzero(choice == j).squeeze(1) if len(groups) > 1 else torch.arange(n)
        if rows.numel() == 0:
            continue
        sample = light.sample(points[rows], u[rows])
        wi[rows], value[rows], pdf_light[rows] = sample.wi, sample.value, sample.pdf
        dist[rows] = sample.distance
    f, pdf_f = scatter_eval(torch.arange(n), wi)
    contribution = f * value / p_select
    mis = torch.where(pdf_light > 0, power_heuristic(p_select * pdf_light, pdf_f), 1.0)
    contribution = contribution * mis[:, None]
    live = torch.nonzero((contribution > 0).any(-1)).squeeze(1)
    if live.numel() == 0:
        return result
    origin = points[live]
    if offset_normal is not None:
        origin = origin + eps * offset_normal[live]
    wi, dist = wi[live], dist[live]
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
        visible = visible * transmittance(
            scene, origin, wi, dist, mode=settings.tracking, generator=generator
        )
    result[live] = contribution[live] * visible
    return result
