"""Free-flight sampling and transmittance estimation against a majorant grid.

All estimators here are *null-collision* methods: the medium is padded with fictitious
(null) particles up to the piecewise-constant majorant ``mu >= sigma_t`` of the scene's
:class:`~nerf.reference.majorant.MajorantGrid`, so tentative collisions are exact exponential
flights through the grid (:meth:`MajorantGrid.march`). At a tentative collision at ``x``:

    L(x) = (sigma_a/mu) L_e + (sigma_s/mu) L_s + (sigma_n/mu) L_continue,  sigma_n = mu - sigma_t.

The emission term is added in expectation at every tentative collision (``source / mu``, with
``source = sigma_a L_e``), and one of absorb / scatter / null is chosen with probabilities
``P_a, P_s, P_n`` and weighted by ``sigma_* / (mu P_*)`` (per RGB channel):

* ``tracking="delta"`` (Woodcock): ``P_* = sigma_*[h] / mu`` for a hero channel ``h``; weights
  stay 1. Chromatic media need one channel per path (the caller picks ``h`` uniformly and scales
  that channel by 3); gray media carry all channels with ``h = 0``.
* ``tracking="spectral"`` (Kutz et al. 2017, Sec. 5): one flight for all channels, the
  *history-aware max* probabilities ``P_* = max_c |sigma_*[c] w[c]| / sum`` with ``w`` the path
  throughput, and per-channel weights.
* ``tracking="decomposition"`` (Kutz et al. 2017, Sec. 6): ``sigma_t = sigma_c + sigma_r`` with
  the constant control ``sigma_c`` of each cell (the grid's minorant, the minimum of ``sigma_t``
  over the cell and channels). The control component's collision distance is sampled
  analytically (a march through the minorant grid, no lookups); the residual is delta-tracked
  against ``mu - sigma_c`` up to that distance; the nearer of the two is the real collision.

Absorption, ``absorption="event"`` (the analog estimator above): a real collision is an
absorption with probability ``sigma_a / sigma_t`` and ends the path. ``absorption="weight"``: every
real collision scatters and the weight takes the single-scattering albedo ``sigma_s / sigma_t``
(of the hero channel; per channel for spectral tracking, whose real-collision probability is then
``P_a + P_s``), so no path ends in an absorption and termination is left to Russian roulette.
Both are unbiased; in bright, high-albedo media (clouds) weighting removes the variance of the
binary absorb / scatter choice. Where ``sigma_s = 0`` a real collision is still an absorption.

Transmittance (shadow rays): ratio tracking ``T = prod_i (1 - sigma_t(x_i) / mu(x_i))`` over the
tentative collisions; with decomposition, ``T = exp(-int sigma_c) * prod_i (1 - sigma_r / (mu -
sigma_c))``. Both are unbiased, per channel.

Each loop iteration processes every unfinished ray at once (an ``active`` index set).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import native
from .scene import Scene

__all__ = ["ABSORPTION_MODES", "TRACKING_MODES", "Flight", "sample_flight", "transmittance"]

TRACKING_MODES = ("delta", "spectral", "decomposition")
ABSORPTION_MODES = ("weight", "event")

_F64 = torch.float64
PASSED, SCATTERED, ABSORBED = 0, 1, 2


@dataclass
class Flight:
    """The outcome of one free flight of ``N`` rays over ``[0, t_max]``.

    Attributes:
        t: ``(N,)`` distance of the real collision (``inf`` when the ray passed ``t_max``).
        event: ``(N,)`` ``PASSED`` (0), ``SCATTERED`` (1) or ``ABSORBED`` (2).
        weight: ``(N, 3)`` factor for the path throughput (1 for delta/decomposition tracking).
        emitted: ``(N, 3)`` emission collected along the flight, to be multiplied by the
            throughput the path had *before* the flight.
        phase_weights: ``(N, K)`` the scene's phase mixture weights at scattering points.
    """

    t: torch.Tensor
    event: torch.Tensor
    weight: torch.Tensor
    emitted: torch.Tensor
    phase_weights: torch.Tensor


def _exp1(n: int, generator: torch.Generator | None) -> torch.Tensor:
    u = torch.rand(n, dtype=_F64, generator=generator)
    return -torch.log1p(-u)


def _channel(values: torch.Tensor, hero: torch.Tensor | None) -> torch.Tensor:
    if hero is None:
        return values[:, 0]
    return values.gather(1, hero[:, None]).squeeze(1)


def sample_flight(
    scene: Scene,
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_max: torch.Tensor,
    *,
    throughput: torch.Tensor | None = None,
    hero: torch.Tensor | None = None,
    mode: str = "delta",
    generator: torch.Generator | None = None,
    absorption: str = "event",
) -> Flight:
    """Sample the first real collision along rays ``(N, 3)`` before ``t_max (N,)``.

    Args:
        scene: supplies ``majorant`` and ``medium_coefficients``.
        throughput: ``(N, 3)`` path throughput before the flight (spectral tracking's history).
        hero: ``(N,)`` channel whose coefficients drive delta/decomposition tracking (``None``:
            channel 0, for gray media).
        mode: one of :data:`TRACKING_MODES`.
        generator: the random stream.
        absorption: ``event`` (real collisions absorb with probability ``sigma_a / sigma_t``) or
            ``weight`` (they scatter, weighted by the albedo); see the module docstring.
    """
    if mode not in TRACKING_MODES:
        raise ValueError(f"tracking must be one of {TRACKING_MODES}, got {mode!r}")
    if absorption not in ABSORPTION_MODES:
        raise ValueError(f"absorption must be one of {ABSORPTION_MODES}, got {absorption!r}")
    weighted = absorption == "weight"
    n = origins.shape[0]
    k = max(1, len(scene.media))
    flight = Flight(
        torch.full((n,), float("inf"), dtype=_F64),
        torch.zeros(n, dtype=torch.long),
        torch.ones(n, 3, dtype=_F64),
        torch.zeros(n, 3, dtype=_F64),
        torch.zeros(n, k, dtype=_F64),
    )
    grid = scene.majorant
    if grid is None or n == 0:
        return flight
    flown = native.flights(
        scene, origins, directions, t_max, hero, throughput, mode, weighted, generator
    )
    if flown is not None:
        return Flight(*flown)
    if throughput is None:
        throughput = torch.ones(n, 3, dtype=_F64)
    majorant = grid.majorant.reshape(-1)
    control = grid.minorant.reshape(-1)
    t = torch.zeros(n, dtype=_F64)
    t_limit = t_max.clone()
    t_control = torch.full((n,), float("inf"), dtype=_F64)
    cell_control = torch.zeros(n, dtype=torch.long)
    which = "majorant"
    if mode == "decomposition":
        which = "residual"
        mc = grid.march(origins, directions, t, t_max, _exp1(n, generator), "minorant")
        t_control = torch.where(mc.hit, mc.t, float("inf"))
        cell_control = mc.cell
        t_limit = torch.minimum(t_max, t_control)

    def collide(idx, x, t_x, mu, real_prob_fn):
        """Emission, then the absorb / scatter / null choice at tentative collisions ``idx``."""
        co = scene.medium_coefficients(x)
        w = flight.weight[idx]
        flight.emitted[idx] += w * co.source / mu[:, None]
        xi = torch.rand(idx.shape[0], dtype=_F64, generator=generator)
        sigma_t = co.sigma_t
        if mode == "spectral":
            sigma_n = (mu[:, None] - sigma_t).clamp_min(0.0)
            history = (throughput[idx] * w).abs()
            ca = (co.sigma_a * history).amax(-1)
            cs = (co.sigma_s * history).amax(-1)
            cn = (sigma_n * history).amax(-1)
            total = (ca + cs + cn).clamp_min(1e-300)
            pa, ps, pn = ca / total, cs / total, cn / total
            if weighted:
                # One real event of probability P_a + P_s; it scatters unless sigma_s = 0.
                real = xi < pa + ps
                absorb = real & (cs <= 0)
                scatter = real & ~absorb
                ps = pa + ps
            else:
                absorb = xi < pa
                scatter = ~absorb & (xi < pa + ps)
            null = ~(absorb | scatter)
            ratio_s = co.sigma_s / (mu * ps).clamp_min(1e-300)[:, None]
            ratio_n = sigma_n / (mu * pn).clamp_min(1e-300)[:, None]
            w = torch.where(
                scatter[:, None], w * ratio_s, torch.where(null[:, None], w * ratio_n, w)
            )
        else:
            # P(real) from the caller (delta: sigma_t/mu; decomposition: residual acceptance).
            real = real_prob_fn(sigma_t)
            s_t = _channel(sigma_t, None if hero is None else hero[idx]).clamp_min(1e-300)
            s_a = _channel(co.sigma_a, None if hero is None else hero[idx])
            if weighted:
                # Every real collision scatters, weighted by the albedo sigma_s / sigma_t.
                s_s = _channel(co.sigma_s, None if hero is None else hero[idx])
                scatter = (xi < real) & (s_s > 0)
                absorb = (xi < real) & ~scatter
                albedo = (s_s / s_t).clamp(0.0, 1.0)
                w = torch.where(scatter[:, None], w * albedo[:, None], w)
            else:
                # xi < P(real): a real collision; reuse the same variate for absorb vs scatter.
                absorb = xi < real * (s_a / s_t)
                scatter = ~absorb & (xi < real)
            null = ~(absorb | scatter)
        flight.weight[idx] = w
        done = absorb | scatter
        sel = idx[done]
        flight.t[sel] = t_x[done]
        flight.event[sel] = torch.where(scatter[done], SCATTERED, ABSORBED)
        flight.phase_weights[sel] = co.phase_weights[done]
        return null

    idx = torch.arange(n)
    while idx.numel() > 0:
        o, d = origins[idx], directions[idx]
        march = grid.march(o, d, t[idx], t_limit[idx], _exp1(idx.numel(), generator), which)
        hit = march.hit
        keep = torch.zeros(idx.numel(), dtype=torch.bool)
        if mode == "decomposition":
            # The residual process found nothing before the control collision: that is real.
            ctrl = ~hit & torch.isfinite(t_control[idx]) & (t_control[idx] < t_max[idx])
            if bool(ctrl.any()):
                ci = idx[ctrl]
                x = origins[ci] + t_control[ci, None] * directions[ci]
                mu = majorant[cell_control[ci]]
                collide(ci, x, t_control[ci], mu, lambda s_t: torch.ones_like(s_t[:, 0]))
        if bool(hit.any()):
            hi = idx[hit]
            t_hit = march.t[hit]
            x = origins[hi] + t_hit[:, None] * directions[hi]
            cell = march.cell[hit]
            mu = majorant[cell]
            if mode == "decomposition":
                sigma_c, mu_r = control[cell], (majorant - control)[cell]
                hero_h = None if hero is None else hero[hi]

                def accept(s_t, sigma_c=sigma_c, mu_r=mu_r, hero_h=hero_h):
                    return ((_channel(s_t, hero_h) - sigma_c) / mu_r).clamp(0.0, 1.0)

                null = collide(hi, x, t_hit, mu, accept)
            else:
                hero_h = None if hero is None else hero[hi]

                def accept(s_t, mu=mu, hero_h=hero_h):
                    return (_channel(s_t, hero_h) / mu).clamp(0.0, 1.0)

                null = collide(hi, x, t_hit, mu, accept)
            t[hi] = t_hit
            keep[hit] = null
        idx = idx[keep]
    return flight


def transmittance(
    scene: Scene,
    origins: torch.Tensor,
    directions: torch.Tensor,
    t_max: torch.Tensor,
    *,
    mode: str = "delta",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Unbiased RGB transmittance ``(N, 3)`` over ``[0, t_max]`` by ratio tracking.

    ``mode="decomposition"`` takes the control extinction out analytically (``exp(-int sigma_c)``)
    and ratio-tracks only the residual; the other modes ratio-track against the full majorant.
    """
    if mode not in TRACKING_MODES:
        raise ValueError(f"tracking must be one of {TRACKING_MODES}, got {mode!r}")
    n = origins.shape[0]
    result = torch.ones(n, 3, dtype=_F64)
    grid = scene.majorant
    if grid is None or n == 0:
        return result
    which = "majorant"
    t = torch.zeros(n, dtype=_F64)
    if mode == "decomposition":
        which = "residual"
        tau_c = grid.optical_depth(origins, directions, t, t_max, "minorant")
        result = result * torch.exp(-tau_c)[:, None]
    tracked = native.ratio_tracking(
        scene, origins, directions, t_max, generator, result, residual=mode == "decomposition"
    )
    if tracked is not None:
        return tracked
    control = grid.minorant.reshape(-1) if mode == "decomposition" else None
    rate = getattr(grid, which).reshape(-1)
    idx = torch.nonzero(result[:, 0] > 0).squeeze(1)
    while idx.numel() > 0:
        march = grid.march(
            origins[idx], directions[idx], t[idx], t_max[idx], _exp1(idx.numel(), generator), which
        )
        hit = march.hit
        hi = idx[hit]
        if hi.numel():
            x = origins[hi] + march.t[hit, None] * directions[hi]
            sigma_t = scene.medium_coefficients(x).sigma_t
            cell = march.cell[hit]
            if control is not None:
                sigma_t = sigma_t - control[cell][:, None]
            ratio = (1.0 - sigma_t / rate[cell][:, None]).clamp(0.0, 1.0)
            result[hi] *= ratio
            t[hi] = march.t[hit]
        alive = hit.clone()
        alive[hit] = (result[hi] > 0).any(-1)
        idx = idx[alive]
    return result
