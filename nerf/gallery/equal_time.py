"""Equal-time rendering: rounds of samples until a budget of tracing seconds is spent, pooled
into one estimate as if it had been rendered in one go.

The cost of a render is not proportional to its spp: a batch of paths takes as many loop
iterations as its longest path, so a small render pays a fixed latency ``a`` on top of ``b``
seconds per sample per pixel. Round 1 renders ``first_spp`` (best a large share of the budget:
one batch pays the latency once); every later round takes the spp that the line ``seconds =
a + b spp`` fitted to the rounds so far says the remaining budget holds. No round's samples are
thrown away and every round's latency counts against the budget, as it would for any renderer
asked to stop at a time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from nerf import reference as ref

__all__ = ["REFERENCE_FACTOR", "extend_reference", "pool_rounds", "render_for_seconds"]

MAX_ROUNDS = 6
"""Rounds per equal-time render at most (each pays the latency once)."""
REFERENCE_FACTOR = 4
"""A figure's reference holds at least this many times the spp that the equal-time budget buys
at the reference's own rate: at most half the noise of the fastest equal-time render."""


def extend_reference(
    render: Callable[[int], ref.RenderResult],
    reference: ref.RenderResult,
    spp: int,
    seconds: float,
) -> tuple[ref.RenderResult, int]:
    """The reference, pooled with a further independent round ``render(spp)`` where the budget
    of ``seconds`` buys its own renderer more than ``spp / REFERENCE_FACTOR`` samples (a faster
    renderer, e.g. the native walks, would otherwise outgrow a fixed-spp reference and its
    noise would dominate every score); returns ``(reference, its spp)``."""
    per_spp = float(reference.stats["trace_seconds"]) / spp
    wanted = REFERENCE_FACTOR * math.ceil(seconds / max(per_spp, 1e-12))
    if wanted <= spp:
        return reference, spp
    more = render(wanted - spp)
    return pool_rounds([reference, more], [spp, wanted - spp]), wanted


def pool_rounds(results: list[ref.RenderResult], spp: list[int]) -> ref.RenderResult:
    """One render from independent rounds of the same rays: the mean over all ``N = sum n_k``
    samples and its standard error, exactly as one render of ``N`` spp computes them.

    Round ``k`` holds the mean ``m_k`` and standard error ``s_k`` of ``n_k`` samples, so its
    sum of squares is ``Q_k = s_k^2 n_k (n_k - 1) + n_k m_k^2``; the pooled mean is
    ``M = sum n_k m_k / N`` and the pooled variance ``(sum Q_k / N - M^2) N / (N - 1)``.

    Args:
        results: the rounds' renders, rays of one shape ``(...)``.
        spp: samples per pixel of each round.

    Returns:
        The pooled :class:`~nerf.reference.RenderResult` (``alpha``, depth and normals, which
        are deterministic, from the first round; ``stats`` summed, plus ``rounds``).
    """
    if not results or len(results) != len(spp) or min(spp) < 1:
        raise ValueError(f"need one spp >= 1 per round, got {len(results)} rounds and {spp}")
    counts = [float(n) for n in spp]
    total = sum(counts)
    sums = sum(n * r.rgb for n, r in zip(counts, results, strict=True))
    squares = sum(
        r.rgb_error.square() * n * (n - 1.0) + n * r.rgb.square()
        for n, r in zip(counts, results, strict=True)
    )
    mean = sums / total
    variance = (squares / total - mean.square()).clamp_min(0.0) * total / max(total - 1.0, 1.0)
    seconds = sum(float(r.stats["trace_seconds"]) for r in results)
    paths = sum(int(r.stats["paths"]) for r in results)
    first = results[0]
    stats = {
        "seconds": sum(float(r.stats["seconds"]) for r in results),
        "trace_seconds": seconds,
        "paths": paths,
        "paths_per_second": paths / max(seconds, 1e-9),
        "rounds": len(results),
    }
    return ref.RenderResult(
        mean, first.alpha, first.depth_distance, first.normals, (variance / total).sqrt(), stats
    )


def _next_spp(rounds: list[tuple[int, float]], remaining: float) -> int:
    """The spp the remaining seconds hold by the fitted ``seconds = a + b spp``.

    After one round only ``b`` (with ``a = 0``) is known: a round of ``R t_1 / n_1`` spp then
    takes ``a + b R n_1 / t_1``, which is at most ``R`` exactly when ``R >= t_1``; with less
    time left than the first round took, no round is sure to fit.
    """
    spp = torch.tensor([float(n) for n, _ in rounds], dtype=torch.float64)
    seconds = torch.tensor([t for _, t in rounds], dtype=torch.float64)
    if len(rounds) == 1 and remaining < float(seconds[0]):
        return 0
    latency, per_spp = 0.0, float(seconds.sum() / spp.sum())
    if len(rounds) > 1 and float(spp.var()) > 0:
        slope = float(
            ((spp - spp.mean()) * (seconds - seconds.mean())).sum()
            / (spp - spp.mean()).square().sum()
        )
        intercept = float(seconds.mean()) - slope * float(spp.mean())
        if slope > 0 and intercept >= 0:
            latency, per_spp = intercept, slope
    return math.floor((remaining - latency) / max(per_spp, 1e-12))


def render_for_seconds(
    render: Callable[[int, int], ref.RenderResult],
    seconds: float,
    *,
    first_spp: int = 2,
    min_spp: int = 2,
) -> tuple[ref.RenderResult, list[dict[str, Any]]]:
    """Renders rounds until ``seconds`` of tracing time are spent, and pools them.

    Args:
        render: ``render(spp, round_index) -> RenderResult`` (each round its own seed).
        seconds: the budget of ``stats["trace_seconds"]``.
        first_spp: samples per pixel of the first round.
        min_spp: samples per pixel in all at least (2: a standard error needs two).

    Returns:
        The pooled render (:func:`pool_rounds`) and one ``{"spp", "seconds"}`` per round.
    """
    if not seconds > 0 or first_spp < 1:
        raise ValueError(f"need seconds > 0 and first_spp >= 1, got {seconds}, {first_spp}")
    results: list[ref.RenderResult] = []
    rounds: list[tuple[int, float]] = []
    spp = first_spp
    while True:
        result = render(spp, len(results))
        results.append(result)
        rounds.append((spp, float(result.stats["trace_seconds"])))
        done = sum(n for n, _ in rounds)
        spp = _next_spp(rounds, seconds - sum(t for _, t in rounds))
        if done < min_spp:
            spp = max(spp, min_spp - done)
        elif spp < 1 or len(rounds) == MAX_ROUNDS:
            break
    pooled = pool_rounds(results, [n for n, _ in rounds])
    return pooled, [{"spp": n, "seconds": round(t, 3)} for n, t in rounds]
