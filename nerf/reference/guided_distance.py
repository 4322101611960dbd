"""Guided distance sampling: where along a ray the guided walk scatters (Herholz et al. 2019).

Along a ray's media interval ``[t0, t1]`` (nothing scatters outside it) the radiance reaching the
ray's origin is

    L = int_t0^t1 T(t) sigma_s(t) L_s(t) dt + T(t1) L_beyond,

with ``L_s`` the in-scattered radiance. Delta tracking samples ``t`` with density
``T(t) sigma_t(t)``, blind to ``L_s``; the zero-variance density is proportional to the integrand.
Here it is approximated by a piecewise-constant proposal over ``segments`` equal pieces of the
interval, from the coefficients at each piece's midpoint and the cache's in-scattered radiance
(:attr:`RadianceCache.scattered`, the mean of what medium vertices in the cell gathered, next
event estimation included):

    q_k ~ (1 - mix) T~_k sigma_s,k S_k  +  mix T~_k mu_k,

each term normalised over the pieces, ``T~`` the transmittance of the midpoint rule, ``mu_k``
the piece's mean majorant and ``mix`` :attr:`Guiding.distance_mix`. The majorant term keeps
``q > 0`` wherever the medium could be, and ``q`` within a factor of ``sigma_s / mu`` of the
integrand's density there, which bounds the weights: with the midpoint's ``sigma_t`` in its place
a piece whose midpoint misses a dense spot of a heterogeneous cloud drew its samples there with a
tiny ``q`` (weights of ~1000: the study measured relMSE 358 on ``backlit_cloud``).
The one-sample estimator then passes the interval with probability ``P = clamp(T~(t1), 0.05,
0.95)`` (weight ``T(t1) / P``) or scatters at ``t ~ q`` (weight ``T(t) sigma_s(t) / ((1 - P)
q(t))``, per RGB channel), with ``T`` exact where the media have closed forms, else residual
ratio tracking's unbiased estimate (decomposition: the minorant's part analytically; plain ratio
tracking against a tight majorant is nearly binary and gave 7x the variance in ``room``), and
``sigma_s`` exact at ``t``: unbiased for any cache, however wrong. Emission is not estimated, so
the scene's media must not emit (checked by :class:`~nerf.reference.guided.GuidedWalk`).

Rays whose interval crosses no learned cell take the renderer's own free flight.
"""

from __future__ import annotations

import torch

from .integrators import media_interval
from .tracking import PASSED, SCATTERED, Flight, transmittance
from .vectors import channel_mean

__all__ = ["guided_flight"]

_F64 = torch.float64
_PASS = (0.05, 0.95)  # bounds of the probability of passing the interval


def _proposal(scene, cache, options, rays, t0, length, points, cells):
    """``(q (m, K) piece probabilities, T~(t1) (m,))`` of the rows' distance proposals from
    their pieces' midpoints ``points (m, K, 3)`` and cache cells ``(m, K)``."""
    m, k = cells.shape
    coefficients = scene.medium_coefficients(points.reshape(-1, 3))
    sigma_t = channel_mean(coefficients.sigma_t).reshape(m, k)
    sigma_s = channel_mean(coefficients.sigma_s).reshape(m, k)
    dt = length / k
    depth = sigma_t * dt[:, None]
    trans = torch.exp(-(torch.cumsum(depth, -1) - 0.5 * depth))
    # The majorant's mean over each piece: it bounds sigma_t everywhere in the piece (up to the
    # majorant's own variation there), where the midpoint's sigma_t can miss a dense spot.
    start = (t0[:, None] + dt[:, None] * torch.arange(k, dtype=_F64)[None]).reshape(-1)
    origins, directions = (x.repeat_interleave(k, 0) for x in rays)
    end = start + dt.repeat_interleave(k)
    mu_depth = scene.majorant.optical_depth(origins, directions, start, end).reshape(m, k)

    def normalised(w):
        total = w.sum(-1, keepdim=True)
        return torch.where(total > 0, w / total.clamp_min(1e-300), 1.0 / k)

    plain = normalised(trans * mu_depth)
    guided = trans * sigma_s * cache.scattered[cells]
    has_guide = (guided.sum(-1) > 0)[:, None]
    mix = options.distance_mix
    q = torch.where(has_guide, (1.0 - mix) * normalised(guided) + mix * plain, plain)
    return q, torch.exp(-depth.sum(-1))


def guided_flight(walk, origins, directions, t_surface, free_flight, generator) -> Flight:
    """The flights of rays ``(N, 3)`` towards ``t_surface (N,)``: guided where the interval
    crosses a learned cell, ``free_flight(rows) -> Flight`` (the renderer's own) elsewhere."""
    scene, cache, options = walk.scene, walk.cache, walk.options
    n = origins.shape[0]
    k_media = max(1, len(scene.media))
    t0, t1 = media_interval(scene, origins, directions, 0.0, t_surface)
    length = t1 - t0
    frac = (torch.arange(options.segments, dtype=_F64) + 0.5) / options.segments
    mid_t = t0[:, None] + frac[None] * length[:, None]
    points = origins[:, None] + mid_t[..., None] * directions[:, None]  # (N, K, 3) midpoints
    cells = cache.cell_of(points.reshape(-1, 3)).reshape(n, -1)
    guided = cache.learned[cells].any(-1) & (length > 0)
    rows = torch.nonzero(guided).squeeze(1)
    rest = torch.nonzero(~guided).squeeze(1)
    t = torch.full((n,), float("inf"), dtype=_F64)
    event = torch.full((n,), PASSED, dtype=torch.long)
    weight = torch.ones(n, 3, dtype=_F64)
    emitted = torch.zeros(n, 3, dtype=_F64)
    phase_weights = torch.zeros(n, k_media, dtype=_F64)
    if rest.numel():
        own = free_flight(rest)
        t[rest], event[rest], weight[rest] = own.t, own.event, own.weight
        emitted[rest], phase_weights[rest] = own.emitted, own.phase_weights
    if rows.numel() == 0:
        return Flight(t, event, weight, emitted, phase_weights)
    walk.distance_flights += rows.numel()
    o, d, a, span = origins[rows], directions[rows], t0[rows], length[rows]
    q, trans_end = _proposal(scene, cache, options, (o, d), a, span, points[rows], cells[rows])
    m, k = q.shape
    p_pass = trans_end.clamp(*_PASS)
    u = torch.rand(m, 3, dtype=_F64, generator=generator)
    scatter = u[:, 0] >= p_pass
    piece = torch.searchsorted(torch.cumsum(q, -1), u[:, 1:2].contiguous(), right=True).squeeze(1)
    piece = piece.clamp_max(k - 1)
    dt = span / k
    t_scatter = a + (piece.to(_F64) + u[:, 2]) * dt
    pdf = q.gather(1, piece[:, None]).squeeze(1) / dt
    t_end = torch.where(scatter, t_scatter, t1[rows])
    if scene.has_analytic_optical_depth:  # closed forms: the exact transmittance
        tau = scene.optical_depth(o, d, torch.zeros_like(t_end), t_end[:, None])[:, 0]
        trans = torch.exp(-tau)
    else:
        trans = transmittance(scene, o, d, t_end, mode="decomposition", generator=generator)
    w = trans / p_pass[:, None]
    sel = torch.nonzero(scatter).squeeze(1)
    if sel.numel():
        coefficients = scene.medium_coefficients(o[sel] + t_scatter[sel, None] * d[sel])
        share = ((1.0 - p_pass[sel]) * pdf[sel]).clamp_min(1e-300)
        w[sel] = trans[sel] * coefficients.sigma_s / share[:, None]
        phase_weights[rows[sel]] = coefficients.phase_weights
    t[rows] = torch.where(scatter, t_scatter, float("inf"))
    event[rows] = torch.where(scatter, SCATTERED, PASSED)
    weight[rows] = w
    return Flight(t, event, weight, emitted, phase_weights)
