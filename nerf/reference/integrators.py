"""Integrators: exact emission–absorption quadrature and a Monte Carlo volumetric path tracer.

:func:`render_emission_absorption` solves NeRF's image model (no in-scattering)

    C = int_{t0}^{t1} T(t) source(t) dt + T(t1) L_env(d),   T(t) = exp(-int_{t0}^t sigma_t ds),

with ``source = sigma_a L_e``. When every medium has a closed-form optical depth (Gaussian
mixtures via ``erf``, homogeneous boxes and ellipsoids) ``T`` is exact and the smooth colour
integral uses composite 8-point Gauss–Legendre rules; otherwise interval midpoints with the exact
piecewise-constant compositing of :mod:`nerf.render.dense`. Either way the number of panels is doubled
per ray until two successive estimates agree within ``tol`` (max over channels, absolute); the
returned ``rgb_error`` is that last difference, an estimate of (for the O(h^2) midpoint rule,
about three times) the error of the returned value.

The Monte Carlo path tracer (:mod:`nerf.reference.path_tracing`) takes its deterministic
primary-ray alpha, depth and normals from :func:`primary_pass`: :func:`exact_primary` where the
media are piecewise cubic along rays, this quadrature otherwise.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from ..cameras import Rays
from . import native
from .grid import sole_grid
from .intersect import Hit
from .majorant import ray_box
from .scene import Scene
from .vectors import channel_mean, dot

__all__ = [
    "RenderResult",
    "ea_integrate",
    "exact_primary",
    "flatten_rays",
    "has_exact_primary",
    "media_interval",
    "primary_pass",
    "render_emission_absorption",
    "torch_threads",
]

_F64 = torch.float64
_GL_X, _GL_W = (torch.as_tensor(a, dtype=_F64) for a in np.polynomial.legendre.leggauss(8))


@dataclass
class RenderResult:
    """What a reference render returns for rays of shape ``(...)``.

    Attributes:
        rgb: ``(..., 3)`` linear radiance.
        alpha: ``(...)`` ``1 - T`` along the primary ray, ``T`` the channel-mean transmittance
            through the media up to the first surface; 1 where a surface is hit. Deterministic.
        depth_distance: ``(...)`` the *expected termination distance* of the primary ray, where
            media terminate it with density ``T sigma_t`` (channel mean) and a surface takes the
            remaining probability: ``(int_0^{t_s} t T sigma_t dt + t_s T(t_s)) / alpha``. ``inf``
            where ``alpha == 0`` (nothing is hit). Distance along the unit ray, not z-depth.
        normals: ``(..., 3)`` unit geometric normal at the first surface hit, facing the ray
            origin (0 where none).
        rgb_error: ``(..., 3)`` path tracing: the standard error of the per-ray mean over
            samples; emission–absorption: the quadrature error estimate.
        stats: timings and counts (``seconds``, ``paths``, ``paths_per_second``, ...).
    """

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth_distance: torch.Tensor
    normals: torch.Tensor
    rgb_error: torch.Tensor
    stats: dict


@contextmanager
def torch_threads(num_threads: int | None):
    """Run with ``num_threads`` torch intra-op threads (``None``: leave the setting alone)."""
    if num_threads is None:
        yield
        return
    if num_threads < 1:
        raise ValueError(f"num_threads must be >= 1, got {num_threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def flatten_rays(rays: Rays) -> tuple[torch.Tensor, torch.Tensor, torch.Size]:
    shape = rays.shape
    o = rays.origins.reshape(-1, 3).to(_F64)
    d = rays.directions.reshape(-1, 3).to(_F64)
    d = d / d.norm(dim=-1, keepdim=True)
    return o, d, shape


def media_interval(scene: Scene, o, d, near: float, far):
    """Clip rays to the media's box: ``(t0, t1)`` with ``t1 <= t0`` for rays that miss it."""
    n = o.shape[0]
    if scene.majorant is None:
        z = torch.zeros(n, dtype=_F64)
        return z, z
    # The union of the media's own extents (exact chords for homogeneous shapes), so smooth
    # quadrature does not straddle a boundary it could avoid.
    t_in = torch.full((n,), float("inf"), dtype=_F64)
    t_out = torch.full((n,), -float("inf"), dtype=_F64)
    for m in scene.media:
        a, b = m.chord(o, d) if hasattr(m, "chord") else ray_box(o, d, m.bbox_min, m.bbox_max)
        valid = b > a
        t_in = torch.where(valid, torch.minimum(t_in, a), t_in)
        t_out = torch.where(valid, torch.maximum(t_out, b), t_out)
    far_t = far if torch.is_tensor(far) else torch.full((n,), float(far), dtype=_F64)
    t0 = t_in.clamp_min(near)
    t1 = torch.minimum(t_out, far_t)
    return t0, torch.maximum(t1, t0)


def _ea_gauss_legendre(scene: Scene, o, d, t0, t1, panels: int):
    """Exact-T, Gauss–Legendre colour.

    Returns ``(colour (n, 3), T_end (n, 3), depth_num (n,), opacity (n, 3))`` with ``depth_num =
    int t T sigma_t dt`` (channel mean) and ``opacity`` the quadrature of ``int T sigma_t dt``.
    """
    n, q = o.shape[0], _GL_X.shape[0]
    width = (t1 - t0) / panels  # (n,)
    starts = t0[:, None] + width[:, None] * torch.arange(panels, dtype=_F64)  # (n, P)
    nodes = starts[:, :, None] + 0.5 * width[:, None, None] * (_GL_X + 1.0)  # (n, P, q)
    nodes = nodes.reshape(n, panels * q)
    weights = (0.5 * width[:, None] * _GL_W.repeat(panels)[None]).reshape(n, panels * q)
    tau = scene.optical_depth(o, d, t0, nodes)  # (n, M, 3)
    trans = torch.exp(-tau)
    x = (o[:, None] + nodes[..., None] * d[:, None]).reshape(-1, 3)
    co = scene.medium_coefficients(x)
    source = co.source.reshape(n, -1, 3)
    sigma_t = co.sigma_t.reshape(n, -1, 3)
    colour = (weights[..., None] * trans * source).sum(1)
    depth_num = (weights * nodes * (trans * sigma_t).mean(-1)).sum(1)
    opacity = (weights[..., None] * trans * sigma_t).sum(1)
    t_end = torch.exp(-scene.optical_depth(o, d, t0, t1[:, None])[:, 0])
    return colour, t_end, depth_num, opacity


def _ea_midpoint(scene: Scene, o, d, t0, t1, intervals: int):
    """Midpoint compositing, exact for piecewise-constant media: same outputs."""
    n = o.shape[0]
    delta = ((t1 - t0) / intervals)[:, None]  # (n, 1)
    mids = t0[:, None] + delta * (torch.arange(intervals, dtype=_F64) + 0.5)  # (n, S)
    x = (o[:, None] + mids[..., None] * d[:, None]).reshape(-1, 3)
    co = scene.medium_coefficients(x)
    sigma_t = co.sigma_t.reshape(n, intervals, 3)
    source = co.source.reshape(n, intervals, 3)
    tau = sigma_t * delta[..., None]
    cumulative = torch.cumsum(tau, 1)
    trans = torch.exp(-(cumulative - tau))  # exclusive, (n, S, 3)
    alpha = -torch.expm1(-tau)
    # int_interval T source dt = T_i source_i (1 - e^{-sigma delta}) / sigma (-> source delta).
    factor = torch.where(tau > 1e-12, alpha / sigma_t.clamp_min(1e-300), delta[..., None])
    colour = (trans * source * factor).sum(1)
    depth_num = ((trans * alpha).mean(-1) * mids).sum(1)
    return colour, torch.exp(-cumulative[:, -1]), depth_num, alpha.sum(1)


_GL2_X = torch.tensor([-1.0, 1.0], dtype=_F64) / math.sqrt(3.0)
"""The two Gauss-Legendre nodes on ``[-1, 1]`` (weights 1): exact for cubics."""
_GL2_PARTIAL = torch.tensor(
    [[0.5, 0.5 - 1.0 / math.sqrt(3.0)], [0.5 + 1.0 / math.sqrt(3.0), 0.5]], dtype=_F64
)
"""``int_{-1}^{x_j}`` of the line through the values at the two nodes: ``sum_k P[j, k] p_k``."""


def exact_primary(scene: Scene, o, d, t0, t1, budget: int = 1 << 20, depth=None):
    """Transmittance ``(n, 3)`` at ``t1`` and ``int_{t0}^{t1} t T sigma_t dt`` (channel mean,
    ``(n,)``) for scenes whose media are piecewise cubic along rays (:func:`has_exact_primary`).
    ``depth``: ``(n,)`` bool, the rays whose depth integral is wanted (``None``: all); the
    others get NaN there, and where the scene is one grid medium only their transmittance is
    computed (about 40 % of the work).

    The ray is cut at every medium's ``breakpoints`` (node planes of grids, chord ends of
    homogeneous media) and into pieces of majorant optical depth at most 1; on each piece
    ``sigma_t`` is a cubic, which the two Gauss-Legendre nodes integrate exactly, so ``T(t1)``
    (the alpha) is exact. The depth integral is ``t0 - t1 T(t1) + int T dt`` (by parts, ``dT =
    -sigma_t T dt``), with ``int T`` by the same two nodes per piece and ``T`` at a node from
    the exact optical depth up to its piece plus the linear interpolant's within it: an error
    of the order of (piece length)^3 times the curvature of ``sigma_t``, far below the Monte
    Carlo noise of the image. One pass, no step doubling: it replaces :func:`ea_integrate` for
    the path tracer's primary rays (which took most of a volumetric scene's render time).
    """
    if depth is not None and not bool(depth.all()):
        grid = sole_grid(scene)
        if grid is None or not native.available():  # no cheaper form of the transmittance
            trans, depth_num = exact_primary(scene, o, d, t0, t1, budget)
            return trans, torch.where(depth, depth_num, math.nan)
        trans = torch.empty(o.shape[0], 3, dtype=_F64)
        depth_num = torch.full((o.shape[0],), math.nan, dtype=_F64)
        rows = torch.nonzero(depth).squeeze(1)
        if rows.numel():
            trans[rows], depth_num[rows] = exact_primary(
                scene, o[rows], d[rows], t0[rows], t1[rows], budget
            )
        rest = torch.nonzero(~depth).squeeze(1)
        walked = native.grid_primary(grid, o[rest], d[rest], t0[rest], t1[rest], False)
        trans[rest] = walked[0]  # the transmittance alone
        return trans, depth_num
    if all(getattr(m, "piecewise_constant", False) for m in scene.media):
        return _constant_primary(scene, o, d, t0, t1)
    if (grid := sole_grid(scene)) is not None:
        walked = native.grid_primary(grid, o, d, t0, t1)
        if walked is not None:
            return walked
    n = o.shape[0]
    trans = torch.ones(n, 3, dtype=_F64)
    depth_num = torch.zeros(n, dtype=_F64)
    active = torch.nonzero(t1 > t0).squeeze(1)
    if active.numel() == 0:
        return trans, depth_num
    mu_max = float(scene.majorant.majorant.max()) if scene.majorant is not None else 0.0
    length = float((t1[active] - t0[active]).max())
    uniform = min(4096, max(1, math.ceil(mu_max * length)))
    cuts_per_ray = 2 + uniform + sum(int(m.breakpoints(o[:1], d[:1]).shape[1]) for m in scene.media)
    chunk = max(1, budget // (2 * cuts_per_ray))
    fraction = torch.linspace(0.0, 1.0, uniform + 1, dtype=_F64)
    for rows in torch.split(active, chunk):
        oo, dd, a, b = o[rows], d[rows], t0[rows], t1[rows]
        cuts = [a[:, None] + (b - a)[:, None] * fraction]
        cuts += [m.breakpoints(oo, dd) for m in scene.media]
        cuts = torch.cat(cuts, 1)
        cuts = torch.sort(torch.minimum(torch.maximum(cuts, a[:, None]), b[:, None]), 1)[0]
        lo, hi = cuts[:, :-1], cuts[:, 1:]
        half = 0.5 * (hi - lo)  # (m, S)
        nodes = (0.5 * (hi + lo))[..., None] + half[..., None] * _GL2_X  # (m, S, 2)
        points = oo[:, None, None] + nodes[..., None] * dd[:, None, None]
        sigma_t = scene.extinction(points.reshape(-1, 3))
        sigma_t = sigma_t.reshape(*nodes.shape, 3)  # (m, S, 2, 3)
        piece_tau = half[..., None] * sigma_t.sum(2)
        before = torch.cumsum(piece_tau, 1) - piece_tau  # exclusive: up to each piece's start
        partial = half[..., None, None] * torch.einsum("jk,mskc->msjc", _GL2_PARTIAL, sigma_t)
        t_nodes = torch.exp(-(before[:, :, None] + partial))  # (m, S, 2, 3)
        integral = (half[..., None] * t_nodes.sum(2)).sum(1)
        t_end = torch.exp(-piece_tau.sum(1))
        trans[rows] = t_end
        depth_num[rows] = channel_mean(a[:, None] - b[:, None] * t_end + integral)
    return trans, depth_num


def _exponential_integral(tau, sigma_t, length):
    """``int_0^L exp(-sigma_t s) ds = (1 - exp(-tau)) / sigma_t`` for ``tau = sigma_t L`` (-> ``L``
    as ``sigma_t -> 0``): the transmittance integrated over a constant piece, per channel."""
    return torch.where(tau > 1e-12, -torch.expm1(-tau) / sigma_t.clamp_min(1e-300), length)


def _constant_primary(scene: Scene, o, d, t0, t1, budget: int = 1 << 20):
    """:func:`exact_primary` where every medium is constant between its breakpoints
    (homogeneous media): on each piece ``T`` is an exponential, so ``int T dt`` is closed form."""
    if len(scene.media) == 1:
        return _chord_primary(scene.media[0], o, d, t0, t1)
    n = o.shape[0]
    trans = torch.ones(n, 3, dtype=_F64)
    depth_num = torch.zeros(n, dtype=_F64)
    active = torch.nonzero(t1 > t0).squeeze(1)
    chunk = max(1, budget // (4 + 2 * len(scene.media)))
    for rows in torch.split(active, chunk):
        oo, dd, a, b = o[rows], d[rows], t0[rows], t1[rows]
        cuts = torch.cat([a[:, None], b[:, None], *(m.breakpoints(oo, dd) for m in scene.media)], 1)
        cuts = torch.sort(torch.minimum(torch.maximum(cuts, a[:, None]), b[:, None]), 1)[0]
        lo, hi = cuts[:, :-1], cuts[:, 1:]
        length = hi - lo  # (m, S)
        middle = oo[:, None] + (0.5 * (lo + hi))[..., None] * dd[:, None]
        sigma_t = scene.extinction(middle.reshape(-1, 3)).reshape(*length.shape, 3)
        tau = sigma_t * length[..., None]
        before = torch.exp(-(torch.cumsum(tau, 1) - tau))  # T at each piece's start
        inside = _exponential_integral(tau, sigma_t, length[..., None])
        t_end = torch.exp(-tau.sum(1))
        trans[rows] = t_end
        depth_num[rows] = channel_mean(a[:, None] - b[:, None] * t_end + (before * inside).sum(1))
    return trans, depth_num


def _chord_primary(medium, o, d, t0, t1):
    """:func:`_constant_primary` for one homogeneous medium: its chord ``[lo, hi]`` within
    ``[t0, t1]`` is the only piece with extinction, so no sorting and no lookups."""
    t_in, t_out = medium.chord(o, d)
    lo = torch.minimum(torch.maximum(t_in, t0), t1)
    length = (torch.minimum(torch.maximum(t_out, t0), t1) - lo).clamp_min(0.0)
    sigma_t = medium.sigma_t_constant()  # (3,)
    tau = sigma_t * length[:, None]
    t_end = torch.exp(-tau)
    inside = _exponential_integral(tau, sigma_t, length[:, None])
    # int T over [t0, t1]: 1 before the chord, the exponential on it, T(t1) after it.
    integral = (lo - t0)[:, None] + inside + (t1 - lo - length)[:, None] * t_end
    active = (t1 > t0)[:, None]
    trans = torch.where(active, t_end, 1.0)
    depth_num = torch.where(
        active[:, 0], channel_mean(t0[:, None] - t1[:, None] * t_end + integral), 0.0
    )
    return trans, depth_num


def has_exact_primary(scene: Scene) -> bool:
    """Whether every medium is piecewise cubic along rays between its ``breakpoints`` (grids,
    homogeneous media), so :func:`exact_primary` applies."""
    return bool(scene.media) and all(getattr(m, "piecewise_cubic", False) for m in scene.media)


def ea_integrate(scene: Scene, o, d, t0, t1, tol: float, max_doublings: int, budget: int):
    """Per-ray step doubling until successive colours and transmittances agree within ``tol``."""
    n = o.shape[0]
    colour = torch.zeros(n, 3, dtype=_F64)
    t_end = torch.ones(n, 3, dtype=_F64)
    depth_num = torch.zeros(n, dtype=_F64)
    error = torch.zeros(n, 3, dtype=_F64)
    analytic = scene.has_analytic_optical_depth
    rule = _ea_gauss_legendre if analytic else _ea_midpoint
    per_level = 8 if analytic else 32  # GL panels (x 8 nodes) or midpoints at the first level
    cost = 8 * max(1, sum(getattr(m, "centers", torch.zeros(1, 3)).shape[0] for m in scene.media))
    active = torch.nonzero(t1 > t0).squeeze(1)
    previous = None
    for level in range(max_doublings + 1):
        if active.numel() == 0:
            break
        count = per_level * 2**level
        chunk = max(1, budget // (count * (cost if analytic else 1)))
        parts = [rule(scene, o[i], d[i], t0[i], t1[i], count) for i in torch.split(active, chunk)]
        c = torch.cat([p[0] for p in parts])
        te = torch.cat([p[1] for p in parts])
        dn = torch.cat([p[2] for p in parts])
        op = torch.cat([p[3] for p in parts])
        colour[active], t_end[active], depth_num[active] = c, te, dn
        if previous is None:
            previous = (c, te, dn)
            error[active] = float("inf")
            continue
        diff = torch.maximum((c - previous[0]).abs(), (te - previous[1]).abs())
        span = (t1[active] - t0[active]).clamp_min(1e-12)
        diff = torch.maximum(diff, ((dn - previous[2]).abs() / span)[:, None])
        if analytic:
            # The quadrature of T sigma_t must reproduce the exact opacity 1 - T_end.
            diff = torch.maximum(diff, (op - (1.0 - te)).abs())
        error[active] = diff
        done = diff.amax(-1) <= tol
        keep = ~done
        active, previous = active[keep], (c[keep], te[keep], dn[keep])
    return colour, t_end, depth_num, error


def render_emission_absorption(
    scene: Scene,
    rays: Rays,
    *,
    tol: float = 1e-4,
    near: float = 0.0,
    far: float = float("inf"),
    max_doublings: int = 10,
    budget: int = 1 << 21,
    num_threads: int | None = None,
) -> RenderResult:
    """Emission–absorption rendering of a media-only scene (module docstring for the method).

    Args:
        scene: a scene without surfaces (raises ``ValueError`` otherwise); scattering
            coefficients only attenuate (out-scattering), nothing is scattered in.
        rays: rays of any shape ``(...)``.
        tol: absolute tolerance of the step-doubling test on colour and transmittance.
        near, far: the ray interval (further clipped to the media's box).
        max_doublings: at most ``2**max_doublings`` times the initial panel count.
        budget: sample points evaluated per call (memory bound).
        num_threads: torch intra-op threads during the render (``None``: the current setting).
    """
    if scene.surfaces:
        raise ValueError("render_emission_absorption takes media-only scenes (no surfaces)")
    if tol <= 0:
        raise ValueError(f"tol must be positive, got {tol}")
    start = time.perf_counter()
    o, d, shape = flatten_rays(rays)
    t0, t1 = media_interval(scene, o, d, near, far)
    with torch_threads(num_threads):
        colour, t_end, depth_num, error = ea_integrate(
            scene, o, d, t0, t1, tol, max_doublings, budget
        )
    rgb = colour + t_end * scene.environment_radiance(d)
    alpha = 1.0 - channel_mean(t_end)
    depth = torch.where(alpha > 1e-12, depth_num / alpha.clamp_min(1e-300), float("inf"))
    n = o.shape[0]
    stats = {"seconds": time.perf_counter() - start, "rays": n}
    stats["unconverged"] = int((error.amax(-1) > tol).sum())
    return RenderResult(
        rgb.reshape(*shape, 3),
        alpha.reshape(shape),
        depth.reshape(shape),
        torch.zeros(*shape, 3, dtype=_F64),
        error.reshape(*shape, 3),
        stats,
    )


# -- path tracing ---------------------------------------------------------------------------


def primary_pass(
    scene: Scene,
    o: torch.Tensor,
    d: torch.Tensor,
    tol: float = 1e-4,
    hit: Hit | None = None,
    depth: torch.Tensor | None = None,
):
    """Deterministic ``alpha``, ``depth_distance`` and ``normals`` of the primary rays
    ``o, d (N, 3)`` (float64, unit ``d``): ``alpha = 1 - T`` (1 on a surface), the mean
    distance of the first interaction (medium or surface), and the first surface's normal
    facing the ray (0 on a miss). What :func:`~nerf.reference.path_tracing.path_trace`
    returns beside its radiance; also the geometry of the Mitsuba backend's views
    (:mod:`nerf.scene.mitsuba`). ``hit``: the rays' surface hits (:meth:`Scene.intersect`) when
    the caller has them. ``depth``: ``(N,)`` bool, the rays whose depth is wanted (``None``:
    all); in a scene with media the others' depth is NaN unless nothing is in their way
    (``inf``), and only their transmittance is integrated."""
    hit = scene.intersect(o, d) if hit is None else hit
    normals = hit.normal * torch.where(dot(hit.normal, d) > 0, -1.0, 1.0)[:, None]
    t_surface = hit.t
    if scene.majorant is None:  # surfaces alone: T = 1, what the form below reduces to
        return hit.hit.to(_F64), torch.where(hit.hit, t_surface, math.inf), normals
    t0, t1 = media_interval(scene, o, d, 0.0, t_surface)
    if has_exact_primary(scene):
        trans, depth_num = exact_primary(scene, o, d, t0, t1, depth=depth)
    else:
        _, trans, depth_num, _ = ea_integrate(scene, o, d, t0, t1, tol, 10, 1 << 21)
        if depth is not None:  # as exact_primary: NaN where not wanted
            depth_num = torch.where(depth, depth_num, math.nan)
    t_mean = channel_mean(trans)
    alpha = torch.where(hit.hit, 1.0, 1.0 - t_mean)
    surface_term = torch.where(hit.hit, hit.t.clamp_max(1e300) * t_mean, 0.0)
    depth = torch.where(
        alpha > 1e-12, (depth_num + surface_term) / alpha.clamp_min(1e-300), float("inf")
    )
    return alpha, depth, normals
