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
from . import native_surfaces, surface_walk
from .guided import GuidedWalk
from .guided_distance import guided_flight
from .guiding import Guiding, round_ranges
from .integrators import (
    RenderResult,
    flatten_rays,
    primary_pass,
    torch_threads,
)
from .scene import Scene
from .tracking import (
    ABSORPTION_MODES,
    PASSED,
    SCATTERED,
    TRACKING_MODES,
    sample_flight,
)
from .vectors import channel_mean, channel_sum, dot
from .vertices import direct_light, power_heuristic, shadow_rays, surface_vertex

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
    walk: GuidedWalk | None = None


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
    guiding: Guiding | None = None,
    depth: torch.Tensor | None = None,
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
        guiding: volume path guiding (:class:`~nerf.reference.guiding.Guiding`): the paths are
            traced in rounds that train a radiance cache, which then guides directions at
            medium vertices and Russian roulette / splitting. ``None`` (default): unguided.
        depth: ``(...)`` bool, the rays whose ``depth_distance`` is wanted (``None``: all). In a
            scene with media the others get NaN wherever they cross a medium (and only their
            transmittance is integrated); alpha, normals and radiance are unaffected.

    Returns:
        :class:`RenderResult`; ``rgb_error`` is the standard error of each ray's mean.
    """
    with torch_threads(num_threads):
        return _path_trace(
            scene, rays, spp, max_depth, seed, tracking, russian_roulette_depth, absorption,
            batch_size, progress, primary_tol, guiding, depth,
        )  # fmt: skip


def _path_trace(
    scene, rays, spp, max_depth, seed, tracking, russian_roulette_depth, absorption, batch_size,
    progress, primary_tol, guiding, depth,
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
        walk=None if guiding is None else GuidedWalk(scene, guiding),
    )
    walk = settings.walk
    # One path per ray (the dataset writer's calls: a path per point of the pixel): its
    # radiance is the mean, and one path has no spread.
    single = spp == 1 and guiding is None
    total = torch.zeros(n_rays, 3, dtype=_F64)
    total_sq = None if single else torch.zeros(n_rays, 3, dtype=_F64)
    count = torch.zeros(0 if single else n_rays, dtype=_F64)
    seen = torch.zeros(n_rays, 2, dtype=_F64)  # training rounds: summed radiance, paths
    n_paths = n_rays * spp
    rounds = [(0, n_paths)] if guiding is None else round_ranges(n_paths, guiding)
    bar = tqdm(total=n_paths, unit="path", unit_scale=True, disable=not progress, desc="path_trace")
    vertices, train_seconds = 0, 0.0
    # Every sample of a ray starts with the same surface hit; so does the primary pass.
    primary_hit = None if scene.intersector is None else scene.intersect(o_all, d_all)
    compiled_walk = surface_walk.applies(scene, settings)
    for r, (first, last) in enumerate(rounds):
        final = r == len(rounds) - 1
        keep = final or guiding.combine == "pool"
        estimate = None if r == 0 else seen[:, 0] / seen[:, 1].clamp_min(1.0)
        if walk is not None:
            bar.set_description("path_trace" if final else f"path_trace (guiding round {r + 1})")
        for begin in range(first, last, batch_size):
            end = min(begin + batch_size, last)
            ray_id = torch.arange(begin, end) % n_rays
            start = begin % n_rays
            if walk is None and start + (end - begin) <= n_rays:
                ray_id = slice(start, start + (end - begin))  # consecutive rays: views
            if walk is not None:
                walk.begin_batch(end - begin, None if estimate is None else estimate[ray_id])
            if compiled_walk:
                radiance, n_vertices = surface_walk.trace_batch(
                    scene, o_all[ray_id], d_all[ray_id], settings, primary_hit.face[ray_id]
                )
            else:
                first_hit = None if primary_hit is None else primary_hit.take(ray_id)
                radiance, n_vertices = _trace_batch(
                    scene, o_all[ray_id], d_all[ray_id], settings, first_hit
                )
            vertices += n_vertices
            if not final:
                ones = torch.ones(end - begin, dtype=_F64)
                seen.index_add_(0, ray_id, torch.stack([channel_mean(radiance), ones], -1))
            if single:
                total[ray_id] = radiance
            elif keep and isinstance(ray_id, slice):
                total[ray_id] += radiance
                total_sq[ray_id] += radiance * radiance
                count[ray_id] += 1.0
            elif keep:
                total.index_add_(0, ray_id, radiance)
                total_sq.index_add_(0, ray_id, radiance * radiance)
                count.index_add_(0, ray_id, torch.ones(end - begin, dtype=_F64))
            bar.update(end - begin)
        if not final:
            walk.end_round(last_training_round=r == len(rounds) - 2)
            train_seconds = time.perf_counter() - start_time
    bar.close()
    trace_seconds = time.perf_counter() - start_time
    if bool((count == 0).any()):
        raise ValueError(
            "guiding.combine='discard' left rays without a path of the final round: "
            "raise spp or lower guiding.training_fraction"
        )
    if single:
        mean, stderr = total, torch.zeros_like(total)
    else:
        mean = total / count[:, None]
        var = (total_sq / count[:, None] - mean * mean).clamp_min(0.0)
        var = var * (count / (count - 1.0).clamp_min(1.0))[:, None]
        stderr = (var / count[:, None]).sqrt()
    wanted = None if depth is None else torch.as_tensor(depth, dtype=torch.bool).reshape(-1)
    alpha, depth, normals = primary_pass(scene, o_all, d_all, primary_tol, primary_hit, wanted)
    stats = {
        "seconds": time.perf_counter() - start_time,
        "trace_seconds": trace_seconds,
        "paths": n_paths,
        "paths_per_second": n_paths / max(trace_seconds, 1e-9),
        "vertices": vertices,
        "intersector": None if scene.intersector is None else scene.intersector.backend,
        "wavefront": "native surfaces" if compiled_walk else "pytorch",
    }
    if walk is not None:
        stats["guiding"] = {
            "rounds": len(rounds) - 1,
            "training_paths": rounds[-1][0],
            "training_seconds": train_seconds,
            "learned_cells": int(walk.cache.learned.sum()),
            "splits": walk.splits,
            "roulette_kills": walk.killed,
            "distance_flights": walk.distance_flights,
        }
        stats["guiding_cache"] = walk.cache
    return RenderResult(
        mean.reshape(*shape, 3),
        alpha.reshape(shape),
        depth.reshape(shape),
        normals.reshape(*shape, 3),
        stderr.reshape(*shape, 3),
        stats,
    )


def _trace_batch(
    scene, origins, directions, settings: _Settings, first_hit=None
) -> tuple[torch.Tensor, int]:
    """Trace one batch of paths: their radiance ``(B, 3)`` and the number of vertices
    (``first_hit``: the surface hits of the rays as given, when known)."""
    generator, max_depth = settings.generator, settings.max_depth
    b = origins.shape[0]
    radiance = torch.zeros(b, 3, dtype=_F64)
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
        if depth == 0 and first_hit is not None:
            hit = first_hit
        else:
            hit = scene.intersect(paths.origin, paths.direction)
        if scene.majorant is None:  # no media: every ray flies to its surface or escapes
            passed = torch.ones(paths.index.numel(), dtype=torch.bool)
            medium_rows = None
        else:
            flight, passed = _fly(scene, paths, hit, radiance, settings)
            medium_rows = torch.nonzero(flight.event == SCATTERED).squeeze(1)
        on_surface = passed & hit.hit
        escaped = passed & ~hit.hit
        mis_ok = paths.prev_pdf > 0
        # Light found by the sampled continuation: the environment and area lights, MIS-weighted.
        if scene.environment is not None and bool(escaped.any()):
            rows = torch.nonzero(escaped).squeeze(1)
            d = paths.direction[rows]
            p_light = p_select * scene.environment.pdf(d)
            w = torch.where(mis_ok[rows], power_heuristic(paths.prev_pdf[rows], p_light), 1.0)
            le = scene.environment.radiance(d)
            radiance.index_add_(0, paths.index[rows], paths.throughput[rows] * le * w[:, None])
        if scene.area_lights is not None and bool(on_surface.any()):
            rows = torch.nonzero(on_surface).squeeze(1)
            le = scene.area_lights.face_emission[hit.face[rows]]
            cos_l = dot(hit.normal[rows], paths.direction[rows]).abs()
            p_light = p_select * scene.area_lights.pdf_from(hit.t[rows], cos_l)
            w = torch.where(mis_ok[rows], power_heuristic(paths.prev_pdf[rows], p_light), 1.0)
            radiance.index_add_(0, paths.index[rows], paths.throughput[rows] * le * w[:, None])
        if depth == max_depth:
            break
        surface_rows = torch.nonzero(on_surface).squeeze(1)
        vertices += surface_rows.numel() + (0 if medium_rows is None else medium_rows.numel())
        parts = []
        if medium_rows is not None and medium_rows.numel():
            parts.append(_scatter_in_medium(scene, paths, medium_rows, flight, radiance, settings))
        if surface_rows.numel():
            parts.append(_scatter_on_surface(scene, paths, surface_rows, hit, radiance, settings))
        if not parts:
            break
        paths = parts[0] if len(parts) == 1 else _Paths.cat(parts)
        paths, radiance = _roulette(paths, radiance, depth, settings)
        alive = (paths.throughput > 0).any(-1)
        if not bool(alive.all()):
            paths = paths.select(alive)
    if settings.walk is not None:
        radiance = settings.walk.finish(radiance)
    return radiance, vertices


def _fly(scene, paths: _Paths, hit, radiance, settings: _Settings):
    """The free flights of ``paths`` up to their surface hits (guided where the walk guides
    distances): the emission collected on the way is added to ``radiance`` and the flights'
    weights to the throughput; returns ``(flight, passed)``."""
    generator = settings.generator

    def free_flight(rows=None, p=paths, t_hit=hit.t):
        pick = (lambda x: x) if rows is None else (lambda x: None if x is None else x[rows])
        return sample_flight(
            scene, pick(p.origin), pick(p.direction), pick(t_hit),
            throughput=pick(p.throughput), hero=pick(p.hero), mode=settings.tracking,
            generator=generator, absorption=settings.absorption,
        )  # fmt: skip

    walk = settings.walk
    if walk is not None and walk.options.distance:
        flight = guided_flight(walk, paths.origin, paths.direction, hit.t, free_flight, generator)
    else:
        flight = free_flight()
    radiance.index_add_(0, paths.index, paths.throughput * flight.emitted)
    paths.throughput = paths.throughput * flight.weight
    return flight, flight.event == PASSED


def _roulette(paths: _Paths, radiance, depth: int, settings: _Settings):
    """Russian roulette (throughput-driven from ``rr_depth`` on) and, with guiding, the weight
    window's roulette and splitting; returns the continuing paths and the radiance rows."""
    walk, n = settings.walk, paths.index.numel()
    handled = torch.zeros(n, dtype=torch.bool)
    copies = torch.ones(n, dtype=torch.long)
    if walk is not None:
        handled, copies, factor = walk.window(
            paths.index, paths.origin, paths.direction, paths.throughput, settings.generator
        )
        paths.throughput = paths.throughput * factor[:, None]
    if depth + 1 >= settings.rr_depth:
        q = paths.throughput.amax(-1).clamp(0.0, 1.0)
        survive = torch.rand(n, dtype=_F64, generator=settings.generator) < q
        scaled = paths.throughput / q.clamp_min(1e-300)[:, None]
        paths.throughput = torch.where(handled[:, None], paths.throughput, scaled)
        copies = torch.where(~handled & ~survive, 0, copies)
    if walk is None or not bool((copies > 1).any()):
        return paths.select(copies > 0), radiance
    continued = paths.select(torch.repeat_interleave(torch.arange(n), copies))
    split = torch.repeat_interleave(copies > 1, copies)
    rows, radiance = walk.new_rows(continued.index[split], radiance)
    continued.index[split] = rows
    return continued, radiance


def _scatter_in_medium(scene, paths, rows, flight, radiance, settings: _Settings) -> _Paths:
    """NEE and phase (or guided) sampling at medium collisions ``rows``; their continued paths."""
    sub = paths.select(rows)
    points = sub.origin + flight.t[rows, None] * sub.direction
    wo = -sub.direction
    weights = flight.phase_weights[rows]
    walk = settings.walk
    cells = None if walk is None else walk.cache.cell_of(points)

    def phase_eval(wi):
        p = scene.phase_eval(weights, wo, wi)
        return p[:, None].expand(-1, 3), p

    hero = sub.hero
    if walk is None:
        compiled = _compiled_medium_vertex(scene, points, wo, weights, radiance, sub, settings)
        if compiled is not None:
            return compiled
    direct = direct_light(scene, points, phase_eval, settings)
    radiance.index_add_(0, sub.index, sub.throughput * direct)
    if walk is None:
        u = torch.rand(rows.numel(), 3, dtype=_F64, generator=settings.generator)
        wi, pdf = scene.phase_sample(weights, wo, u)
        return _Paths(sub.index, points, wi, sub.throughput, pdf, hero)
    wi, pdf, weight = walk.sample_direction(weights, wo, cells, settings.generator)
    throughput = sub.throughput * weight[:, None]
    if walk.training:
        snapshot = channel_sum(radiance[sub.index])
        walk.note_vertex(
            sub.index, points, wi, channel_sum(throughput), snapshot, channel_sum(direct)
        )
    return _Paths(sub.index, points, wi, throughput, pdf, hero)


def _compiled_medium_vertex(scene, points, wo, weights, radiance, sub, settings) -> _Paths | None:
    """:func:`_scatter_in_medium` unguided, the light samples and the phase sampling in
    compiled code from the same uniform numbers, drawn in the same order (the light's, any the
    shadow rays' ratio tracking draws, the phase function's); ``None`` where the kernels do not
    apply (:func:`native_surfaces.medium_vertex_applies`)."""
    if not native_surfaces.medium_vertex_applies(scene):
        return None
    n, generator = points.shape[0], settings.generator
    if scene.light_groups() and n:
        u_light = torch.rand(n, 4, dtype=_F64, generator=generator)
        light_wi, distance, contribution, _, _ = native_surfaces.medium_vertex(
            scene, points, wo, weights, u_light, None
        )
        direct = shadow_rays(scene, points, light_wi, distance, contribution, settings)
        radiance.index_add_(0, sub.index, sub.throughput * direct)
    u_phase = torch.rand(n, 3, dtype=_F64, generator=generator)
    *_, wi, pdf = native_surfaces.medium_vertex(scene, points, wo, weights, None, u_phase)
    return _Paths(sub.index, points, wi, sub.throughput, pdf, sub.hero)


def _scatter_on_surface(scene, paths, rows, hit, radiance, settings: _Settings) -> _Paths:
    """NEE and BSDF sampling at surface hits ``rows``; returns their continued paths."""
    sub = paths.select(rows)
    u = torch.rand(rows.numel(), 7, dtype=_F64, generator=settings.generator)
    vertex = surface_vertex(
        scene, sub.origin, sub.direction, hit.t[rows], hit.normal[rows], hit.surface[rows], u,
        settings.eps,
    )  # fmt: skip
    if scene.light_groups():
        direct = shadow_rays(
            scene, vertex.shadow_origin, vertex.shadow_direction, vertex.shadow_distance,
            vertex.contribution, settings,
        )  # fmt: skip
        radiance.index_add_(0, sub.index, sub.throughput * direct)
    return _Paths(
        sub.index, vertex.next_origin, vertex.next_direction, sub.throughput * vertex.next_weight,
        vertex.next_pdf, sub.hero,
    )  # fmt: skip
