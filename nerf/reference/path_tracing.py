"""The Monte Carlo volumetric path tracer: the full radiative transfer equation with surfaces.

:func:`path_trace` follows paths through participating media (delta, spectral or decomposition
tracking for free flights; Henyey-Greenstein scattering) and surfaces (diffuse and GGX glossy),
with next-event estimation weighted by multiple importance sampling and Russian roulette. The
loop is vectorised: a batch of paths with the state listed once (:class:`_Paths`) advances event
by event, rows dropping out as their paths end.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tqdm.auto import tqdm

from ..cameras import Rays
from .integrators import (
    RenderResult,
    ea_integrate,
    exact_primary,
    flatten_rays,
    has_exact_primary,
    media_interval,
    torch_threads,
)
from .scene import Scene
from .tracking import (
    ABSORPTION_MODES,
    PASSED,
    SCATTERED,
    TRACKING_MODES,
    sample_flight,
    transmittance,
)

__all__ = ["path_trace"]

_F64 = torch.float64


@dataclass
class _Paths:
    """The state of the live paths of a batch (one row per path); listed once."""

    index: torch.Tensor  # (n,) row in the batch's radiance buffer
    origin: torch.Tensor  # (n, 3)
    direction: torch.Tensor  # (n, 3) unit
    throughput: torch.Tensor  # (n, 3)
    prev_pdf: torch.Tensor  # (n,) solid-angle pdf of `direction`; 0 = camera ray (no MIS)
    hero: torch.Tensor | None  # (n,) channel driving delta/decomposition tracking, or None

    def select(self, keep: torch.Tensor) -> _Paths:
        return _Paths(
            self.index[keep],
            self.origin[keep],
            self.direction[keep],
            self.throughput[keep],
            self.prev_pdf[keep],
            None if self.hero is None else self.hero[keep],
        )

    @staticmethod
    def cat(parts: list[_Paths]) -> _Paths:
        hero = None if parts[0].hero is None else torch.cat([p.hero for p in parts])
        return _Paths(
            torch.cat([p.index for p in parts]),
            torch.cat([p.origin for p in parts]),
            torch.cat([p.direction for p in parts]),
            torch.cat([p.throughput for p in parts]),
            torch.cat([p.prev_pdf for p in parts]),
            hero,
        )


@dataclass(frozen=True)
class _Settings:
    """What every stage of a path needs besides the scene and the path state."""

    generator: torch.Generator
    tracking: str
    absorption: str
    max_depth: int
    rr_depth: int
    use_hero: bool
    eps: float


def _power_heuristic(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a2, b2 = a * a, b * b
    return torch.where(a2 + b2 > 0, a2 / (a2 + b2).clamp_min(1e-300), 1.0)


def _surface_albedo(scene: Scene, surface, points, n):
    """Reflectance ``(n, 3)`` of hits on several surfaces (textures evaluated once per vertex)."""
    albedo = torch.zeros_like(points)
    for k, s in enumerate(scene.surfaces):
        sel = surface == k
        if bool(sel.any()):
            albedo[sel] = s.material.albedo_at(points[sel], n[sel])
    return albedo


def _surface_eval(scene: Scene, surface, wo, wi, n, points, albedo):
    """BRDF ``f`` (n, 3) and pdf (n,) for hits on several surfaces (one call per material)."""
    f = torch.zeros_like(wo)
    pdf = torch.zeros(wo.shape[0], dtype=_F64)
    for k, s in enumerate(scene.surfaces):
        sel = surface == k
        if bool(sel.any()):
            f[sel], pdf[sel] = s.material.eval(wo[sel], wi[sel], n[sel], points[sel], albedo[sel])
    return f, pdf


def _surface_sample(scene: Scene, surface, wo, n, points, u, albedo):
    wi = torch.zeros_like(wo)
    weight = torch.zeros_like(wo)
    pdf = torch.zeros(wo.shape[0], dtype=_F64)
    for k, s in enumerate(scene.surfaces):
        sel = surface == k
        if bool(sel.any()):
            wi[sel], weight[sel], pdf[sel] = s.material.sample(
                wo[sel], n[sel], points[sel], u[sel], albedo[sel]
            )
    return wi, weight, pdf


def _direct_light(scene: Scene, points, offset_normal, scatter_eval, hero, settings: _Settings):
    """Next-event estimate ``(n, 3)`` (to be multiplied by the throughput) at ``points (n, 3)``.

    One light group is chosen uniformly; area lights and the environment are weighted against
    BSDF / phase sampling with the power heuristic, delta lights are not. ``scatter_eval(rows,
    wi) -> (f * cos or phase (m, 3), pdf (m,))`` evaluates the vertex for a subset of rows.
    """
    n, generator, eps = points.shape[0], settings.generator, settings.eps
    result = torch.zeros(n, 3, dtype=_F64)
    groups = scene.light_groups()
    if not groups or n == 0:
        return result
    choice = torch.randint(len(groups), (n,), generator=generator)
    p_select = 1.0 / len(groups)
    u = torch.rand(n, 3, dtype=_F64, generator=generator)
    for j, light in enumerate(groups):
        rows = torch.nonzero(choice == j).squeeze(1)
        if rows.numel() == 0:
            continue
        sample = light.sample(points[rows], u[rows])
        f, pdf_f = scatter_eval(rows, sample.wi)
        origin = points[rows]
        if offset_normal is not None:
            origin = origin + eps * offset_normal[rows]
        contribution = f * sample.value / p_select
        mis = torch.where(sample.pdf > 0, _power_heuristic(p_select * sample.pdf, pdf_f), 1.0)
        contribution = contribution * mis[:, None]
        live = torch.nonzero((contribution > 0).any(-1)).squeeze(1)
        if live.numel() == 0:
            continue
        o, wi, dist = origin[live], sample.wi[live], sample.distance[live]
        visible = torch.ones(live.numel(), 3, dtype=_F64)
        if scene.intersector is not None:
            t_max = torch.where(torch.isfinite(dist), dist * (1.0 - 1e-6) - 2.0 * eps, dist)
            visible = visible * (~scene.intersector.occluded(o, wi, t_max))[:, None]
        if scene.majorant is not None and scene.has_analytic_optical_depth:
            # Closed-form optical depth (homogeneous media, Gaussian mixtures): the exact
            # transmittance, no ratio-tracking noise.
            tau = scene.optical_depth(o, wi, torch.zeros_like(dist), dist[:, None])[:, 0]
            visible = visible * torch.exp(-tau)
        elif scene.majorant is not None:
            visible = visible * transmittance(
                scene, o, wi, dist, mode=settings.tracking, generator=generator
            )
        result[rows[live]] = contribution[live] * visible
    return result


def path_trace(
    scene: Scene,
    rays: Rays,
    *,
    spp: int = 16,
    max_depth: int = 8,
    seed: int = 0,
    tracking: str = "delta",
    russian_roulette_depth: int = 3,
    absorption: str = "weight",
    batch_size: int = 1 << 17,
    progress: bool = True,
    primary_tol: float = 1e-4,
    num_threads: int | None = None,
) -> RenderResult:
    """Unbiased Monte Carlo solution of the radiative transfer equation with surfaces.

    Each path alternates free flights (``tracking`` = delta / spectral / decomposition tracking
    against the scene's majorant grid, collecting medium emission) with scattering vertices: in
    media, Henyey–Greenstein; on surfaces, the material BSDF. At each vertex one light is sampled
    (next-event estimation; shadow rays use the exact transmittance where every medium has a
    closed-form optical depth, ratio tracking otherwise, and the intersector for occlusion); area lights and the environment are also found by the sampled continuation,
    and the two strategies are combined by the power heuristic. Russian roulette with survival
    probability ``min(1, max_c throughput)`` starts at vertex ``russian_roulette_depth``.

    Args:
        scene: the scene.
        rays: rays of any shape ``(...)``; every sample re-traces the same ray.
        spp: samples (paths) per ray.
        max_depth: maximum number of scattering vertices; 0 = emission seen along the primary ray
            only, 1 = direct illumination only (one vertex with next-event estimation and its
            MIS-weighted continuation), 2 = one indirect bounce, ...
        seed: seed of the ``torch.Generator`` driving all sampling.
        tracking: one of ``"delta"``, ``"spectral"``, ``"decomposition"``. In chromatic media
            delta and decomposition tracking give each path one uniformly chosen hero channel
            (weight 3) while spectral tracking carries all channels.
        russian_roulette_depth: first vertex index at which Russian roulette may end paths.
        absorption: ``"weight"`` (default): medium collisions always scatter and the throughput
            takes the single-scattering albedo, paths end by Russian roulette or ``max_depth``;
            ``"event"``: the analog estimator, a collision absorbs with probability
            ``sigma_a / sigma_t`` and ends the path (:mod:`nerf.reference.tracking`).
        batch_size: paths traced together.
        progress: show a tqdm bar (paths, with ETA).
        primary_tol: tolerance of the deterministic primary-ray transmittance (``alpha``).
        num_threads: torch intra-op threads during the render (``None``: the current setting).
            The loops run many small ops; on a busy machine 1 thread can be much faster.

    Returns:
        :class:`RenderResult`; ``rgb_error`` is the standard error of each ray's mean.
    """
    with torch_threads(num_threads):
        return _path_trace(
            scene, rays, spp, max_depth, seed, tracking, russian_roulette_depth, absorption,
            batch_size, progress, primary_tol,
        )  # fmt: skip


def _path_trace(
    scene, rays, spp, max_depth, seed, tracking, russian_roulette_depth, absorption, batch_size,
    progress, primary_tol,
) -> RenderResult:  # fmt: skip
    if tracking not in TRACKING_MODES:
        raise ValueError(f"tracking must be one of {TRACKING_MODES}, got {tracking!r}")
    if absorption not in ABSORPTION_MODES:
        raise ValueError(f"absorption must be one of {ABSORPTION_MODES}, got {absorption!r}")
    if spp < 1 or max_depth < 0 or batch_size < 1:
        raise ValueError(
            f"need spp >= 1, max_depth >= 0, batch_size >= 1; got {spp}, {max_depth}, {batch_size}"
        )
    start_time = time.perf_counter()
    o_all, d_all, shape = flatten_rays(rays)
    n_rays = o_all.shape[0]
    settings = _Settings(
        generator=torch.Generator().manual_seed(int(seed)),
        tracking=tracking,
        absorption=absorption,
        max_depth=max_depth,
        rr_depth=russian_roulette_depth,
        use_hero=not scene.is_gray and tracking != "spectral",
        eps=1e-5 * max(scene.scale, 1.0),
    )
    total = torch.zeros(n_rays, 3, dtype=_F64)
    total_sq = torch.zeros(n_rays, 3, dtype=_F64)
    n_paths = n_rays * spp
    bar = tqdm(total=n_paths, unit="path", unit_scale=True, disable=not progress, desc="path_trace")
    vertices = 0
    for begin in range(0, n_paths, batch_size):
        end = min(begin + batch_size, n_paths)
        ray_id = torch.arange(begin, end) % n_rays
        radiance = torch.zeros(end - begin, 3, dtype=_F64)
        vertices += _trace_batch(scene, o_all[ray_id], d_all[ray_id], radiance, settings)
        total.index_add_(0, ray_id, radiance)
        total_sq.index_add_(0, ray_id, radiance * radiance)
        bar.update(end - begin)
    bar.close()
    trace_seconds = time.perf_counter() - start_time
    mean = total / spp
    var = (total_sq / spp - mean * mean).clamp_min(0.0) * spp / max(spp - 1, 1)
    stderr = (var / spp).sqrt()
    alpha, depth, normals = _primary(scene, o_all, d_all, primary_tol)
    stats = {
        "seconds": time.perf_counter() - start_time,
        "trace_seconds": trace_seconds,
        "paths": n_paths,
        "paths_per_second": n_paths / max(trace_seconds, 1e-9),
        "vertices": vertices,
        "intersector": None if scene.intersector is None else scene.intersector.backend,
    }
    return RenderResult(
        mean.reshape(*shape, 3),
        alpha.reshape(shape),
        depth.reshape(shape),
        normals.reshape(*shape, 3),
        stderr.reshape(*shape, 3),
        stats,
    )


def _trace_batch(scene, origins, directions, radiance, settings: _Settings) -> int:
    """Trace one batch of paths, adding their radiance into ``radiance (B, 3)`` in place."""
    generator, max_depth = settings.generator, settings.max_depth
    b = origins.shape[0]
    throughput = torch.ones(b, 3, dtype=_F64)
    hero = None
    if settings.use_hero:
        hero = torch.randint(3, (b,), generator=generator)
        throughput = 3.0 * torch.nn.functional.one_hot(hero, 3).to(_F64)
    paths = _Paths(
        torch.arange(b), origins, directions, throughput, torch.zeros(b, dtype=_F64), hero
    )
    groups = scene.light_groups()
    p_select = 1.0 / len(groups) if groups else 0.0
    vertices = 0
    for depth in range(max_depth + 1):
        if paths.index.numel() == 0:
            break
        hit = scene.intersect(paths.origin, paths.direction)
        flight = sample_flight(
            scene, paths.origin, paths.direction, hit.t,
            throughput=paths.throughput, hero=paths.hero, mode=settings.tracking,
            generator=generator, absorption=settings.absorption,
        )  # fmt: skip
        radiance.index_add_(0, paths.index, paths.throughput * flight.emitted)
        paths.throughput = paths.throughput * flight.weight
        passed = flight.event == PASSED
        on_surface = passed & hit.hit
        escaped = passed & ~hit.hit
        mis_ok = paths.prev_pdf > 0
        # Light found by the sampled continuation: the environment and area lights, MIS-weighted.
        if scene.environment is not None and bool(escaped.any()):
            rows = torch.nonzero(escaped).squeeze(1)
            d = paths.direction[rows]
            p_light = p_select * scene.environment.pdf(d)
            w = torch.where(mis_ok[rows], _power_heuristic(paths.prev_pdf[rows], p_light), 1.0)
            le = scene.environment.radiance(d)
            radiance.index_add_(0, paths.index[rows], paths.throughput[rows] * le * w[:, None])
        if scene.area_lights is not None and bool(on_surface.any()):
            rows = torch.nonzero(on_surface).squeeze(1)
            le = scene.area_lights.face_emission[hit.face[rows]]
            cos_l = (hit.normal[rows] * paths.direction[rows]).sum(-1).abs()
            p_light = p_select * scene.area_lights.pdf_from(hit.t[rows], cos_l)
            w = torch.where(mis_ok[rows], _power_heuristic(paths.prev_pdf[rows], p_light), 1.0)
            radiance.index_add_(0, paths.index[rows], paths.throughput[rows] * le * w[:, None])
        if depth == max_depth:
            break
        medium_rows = torch.nonzero(flight.event == SCATTERED).squeeze(1)
        surface_rows = torch.nonzero(on_surface).squeeze(1)
        vertices += medium_rows.numel() + surface_rows.numel()
        parts = []
        if medium_rows.numel():
            parts.append(_scatter_in_medium(scene, paths, medium_rows, flight, radiance, settings))
        if surface_rows.numel():
            parts.append(_scatter_on_surface(scene, paths, surface_rows, hit, radiance, settings))
        if not parts:
            break
        paths = _Paths.cat(parts)
        if depth + 1 >= settings.rr_depth:
            q = paths.throughput.amax(-1).clamp(0.0, 1.0)
            survive = torch.rand(q.shape[0], dtype=_F64, generator=generator) < q
            paths.throughput = paths.throughput / q.clamp_min(1e-300)[:, None]
            paths = paths.select(survive)
        alive = (paths.throughput > 0).any(-1)
        if not bool(alive.all()):
            paths = paths.select(alive)
    return vertices


def _scatter_in_medium(scene, paths, rows, flight, radiance, settings: _Settings) -> _Paths:
    """NEE and phase sampling at medium collisions ``rows``; returns their continued paths."""
    sub = paths.select(rows)
    points = sub.origin + flight.t[rows, None] * sub.direction
    wo = -sub.direction
    weights = flight.phase_weights[rows]

    def phase_eval(r, wi):
        p = scene.phase_eval(weights[r], wo[r], wi)
        return p[:, None].expand(-1, 3), p

    hero = sub.hero
    direct = _direct_light(scene, points, None, phase_eval, hero, settings)
    radiance.index_add_(0, sub.index, sub.throughput * direct)
    u = torch.rand(rows.numel(), 3, dtype=_F64, generator=settings.generator)
    wi, pdf = scene.phase_sample(weights, wo, u)
    return _Paths(sub.index, points, wi, sub.throughput, pdf, hero)


def _scatter_on_surface(scene, paths, rows, hit, radiance, settings: _Settings) -> _Paths:
    """NEE and BSDF sampling at surface hits ``rows``; returns their continued paths."""
    sub = paths.select(rows)
    points = sub.origin + hit.t[rows, None] * sub.direction
    wo = -sub.direction
    normal = hit.normal[rows]
    normal = normal * torch.where((normal * wo).sum(-1) >= 0, 1.0, -1.0)[:, None]
    surface = hit.surface[rows]
    albedo = _surface_albedo(scene, surface, points, normal)

    def bsdf_eval(r, wi):
        f, pdf = _surface_eval(scene, surface[r], wo[r], wi, normal[r], points[r], albedo[r])
        cos = (wi * normal[r]).sum(-1).clamp_min(0.0)
        return f * cos[:, None], pdf

    direct = _direct_light(scene, points, normal, bsdf_eval, sub.hero, settings)
    radiance.index_add_(0, sub.index, sub.throughput * direct)
    u = torch.rand(rows.numel(), 3, dtype=_F64, generator=settings.generator)
    wi, weight, pdf = _surface_sample(scene, surface, wo, normal, points, u, albedo)
    return _Paths(
        sub.index, points + settings.eps * normal, wi, sub.throughput * weight, pdf, sub.hero
    )


def _primary(scene: Scene, o, d, tol: float):
    """Deterministic ``alpha``, ``depth_distance`` and ``normals`` of the primary rays."""
    n = o.shape[0]
    hit = scene.intersect(o, d)
    normals = hit.normal * torch.where((hit.normal * d).sum(-1) > 0, -1.0, 1.0)[:, None]
    t_surface = hit.t
    trans = torch.ones(n, 3, dtype=_F64)
    depth_num = torch.zeros(n, dtype=_F64)
    if scene.majorant is not None:
        t0, t1 = media_interval(scene, o, d, 0.0, t_surface)
        if has_exact_primary(scene):
            trans, depth_num = exact_primary(scene, o, d, t0, t1)
        else:
            _, trans, depth_num, _ = ea_integrate(scene, o, d, t0, t1, tol, 10, 1 << 21)
    t_mean = trans.mean(-1)
    alpha = torch.where(hit.hit, 1.0, 1.0 - t_mean)
    surface_term = torch.where(hit.hit, hit.t.clamp_max(1e300) * t_mean, 0.0)
    depth = torch.where(
        alpha > 1e-12, (depth_num + surface_term) / alpha.clamp_min(1e-300), float("inf")
    )
    return alpha, depth, normals
