"""Intervals along rays: stratified sampling and hierarchical (inverse-CDF) resampling.

Samples are *intervals*. A sampler returns bin edges ``t_edges`` of shape
``(n_rays, n_samples + 1)``, sorted along the last axis; interval ``i`` is
``[t_edges[:, i], t_edges[:, i + 1]]``, its length is the ``delta`` of the quadrature and the field
is evaluated at its midpoint. Edges always start at ``near`` and end at ``far``, so the intervals
tile ``[near, far]`` exactly and a constant density is integrated without error.
"""

from __future__ import annotations

import torch

from nerf.render.shards import uniform

__all__ = [
    "hierarchical_samples",
    "interval_midpoints",
    "sample_pdf",
    "stratified_samples",
    "uniform_edges",
]

_SPACINGS = ("linear", "disparity")


def _spacing_fns(spacing: str):
    """Maps ``t -> s`` and back, in which samples are evenly spaced."""
    if spacing == "linear":
        return (lambda t: t), (lambda s: s)
    if spacing == "disparity":
        return (lambda t: 1.0 / t), (lambda s: 1.0 / s)
    raise ValueError(f"unknown spacing {spacing!r}; expected one of {_SPACINGS}")


def _near_far(near, far, n_rays: int | None, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    near = torch.as_tensor(near, dtype=dtype, device=device)
    far = torch.as_tensor(far, dtype=dtype, device=device)
    if n_rays is not None:
        near = near.expand(n_rays) if near.ndim == 0 else near
        far = far.expand(n_rays) if far.ndim == 0 else far
    if near.shape != far.shape or near.ndim != 1:
        raise ValueError(
            f"near and far must be scalars or (n_rays,), got {tuple(near.shape)} and {tuple(far.shape)}"
        )
    if bool((far < near).any()):
        raise ValueError("far must not be smaller than near")
    return near, far


def uniform_edges(
    near: torch.Tensor | float,
    far: torch.Tensor | float,
    n_samples: int,
    *,
    n_rays: int | None = None,
    spacing: str = "linear",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Evenly spaced bin edges from ``near`` to ``far``.

    Args:
        near, far: ``(n_rays,)`` tensors or scalars (then ``n_rays`` is required).
        n_samples: number of intervals.
        spacing: ``"linear"`` (even in ``t``) or ``"disparity"`` (even in ``1/t``; needs
            ``near > 0``).

    Returns:
        ``(n_rays, n_samples + 1)`` edges, ``edges[:, 0] = near``, ``edges[:, -1] = far``.
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be at least 1, got {n_samples}")
    near, far = _near_far(near, far, n_rays, dtype, device)
    forward, inverse = _spacing_fns(spacing)
    if spacing == "disparity" and bool((near <= 0).any()):
        raise ValueError("disparity spacing needs near > 0")
    u = torch.linspace(0.0, 1.0, n_samples + 1, dtype=dtype, device=near.device)
    s_near, s_far = forward(near)[:, None], forward(far)[:, None]
    edges = inverse(s_near + (s_far - s_near) * u)  # (n_rays, n_samples + 1)
    edges[:, 0], edges[:, -1] = near, far
    return edges


def stratified_samples(
    near: torch.Tensor | float,
    far: torch.Tensor | float,
    n_samples: int,
    *,
    n_rays: int | None = None,
    spacing: str = "linear",
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Stratified intervals: evenly spaced edges, each interior edge jittered within its stratum.

    With ``h`` the even spacing (in ``t`` or ``1/t``), interior edge ``k`` is drawn uniformly from
    ``[e_k - h/2, e_k + h/2]``; the first and last edges stay at ``near`` and ``far``. The strata do
    not overlap, so edges stay sorted and the intervals tile ``[near, far]``. Evaluating at
    interval midpoints then covers the whole ray continuously over training, as NeRF's jitter does.

    Args:
        near, far: ``(n_rays,)`` tensors or scalars (then ``n_rays`` is required).
        n_samples: number of intervals.
        spacing: ``"linear"`` or ``"disparity"``.
        generator: source of the jitter; ``None`` gives the deterministic even edges (midpoints).

    Returns:
        ``(n_rays, n_samples + 1)`` sorted edges.
    """
    edges = uniform_edges(
        near, far, n_samples, n_rays=n_rays, spacing=spacing, dtype=dtype, device=device
    )
    if generator is None or n_samples == 1:
        return edges
    forward, inverse = _spacing_fns(spacing)
    s = forward(edges)
    half = 0.5 * (s[:, 1:2] - s[:, 0:1])  # (n_rays, 1), signed for disparity
    u = uniform(generator, s.shape[0], n_samples - 1, dtype=dtype, device=s.device)
    s_inner = s[:, 1:-1] + (2.0 * u - 1.0) * half
    inner = inverse(s_inner)
    return torch.cat([edges[:, :1], inner, edges[:, -1:]], dim=-1)


def interval_midpoints(t_edges: torch.Tensor) -> torch.Tensor:
    """Midpoints ``(n_rays, n_samples)`` of the intervals given by edges ``(n_rays, n_samples + 1)``."""
    return 0.5 * (t_edges[..., 1:] + t_edges[..., :-1])


def sample_pdf(
    t_edges: torch.Tensor,
    weights: torch.Tensor,
    n_samples: int,
    *,
    generator: torch.Generator | None = None,
    padding: float = 0.01,
) -> torch.Tensor:
    """Draw distances from the piecewise-constant pdf given by ``weights`` on intervals.

    The pdf on interval ``i`` is proportional to ``weights[:, i] + padding / n_intervals``, so
    zero weights (empty rays) still give a valid, nearly uniform pdf. Samples are
    ``t = CDF^{-1}(u)``; with a generator ``u`` is stratified, ``u_k = (k + U_k) / n``, otherwise
    ``u_k = (k + 0.5) / n``. Inside an interval the inverse CDF is linear (uniform density).

    Args:
        t_edges: ``(n_rays, n_intervals + 1)`` sorted edges.
        weights: ``(n_rays, n_intervals)`` non-negative weights (e.g. coarse rendering weights).
        n_samples: samples per ray.
        generator: randomness; ``None`` gives deterministic quantiles.
        padding: total weight mixed in uniformly (relative to the ray's total weight).

    Returns:
        ``(n_rays, n_samples)`` sorted distances, detached from autograd.
    """
    if weights.shape[:-1] != t_edges.shape[:-1] or weights.shape[-1] + 1 != t_edges.shape[-1]:
        raise ValueError(
            f"weights {tuple(weights.shape)} must be (n_rays, n_intervals) for edges "
            f"{tuple(t_edges.shape)}"
        )
    t_edges, weights = t_edges.detach(), weights.detach().clamp_min(0.0)
    n_rays, n_intervals = weights.shape
    total = weights.sum(dim=-1, keepdim=True)
    # Padding relative to the ray's weight, plus an absolute floor so empty rays stay uniform.
    pdf = weights + (padding * total + 1e-8) / n_intervals
    pdf = pdf / pdf.sum(dim=-1, keepdim=True)
    cdf = torch.cumsum(pdf, dim=-1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], dim=-1)  # (n_rays, n_intervals + 1)
    cdf[:, -1] = 1.0

    offsets = torch.arange(n_samples, dtype=weights.dtype, device=weights.device)
    if generator is None:
        u = (offsets + 0.5) / n_samples
        u = u.expand(n_rays, n_samples).contiguous()
    else:
        jitter = uniform(generator, n_rays, n_samples, dtype=weights.dtype, device=weights.device)
        u = (offsets + jitter) / n_samples
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, n_intervals)  # (n_rays, n_samples)
    cdf_lo, cdf_hi = cdf.gather(1, idx - 1), cdf.gather(1, idx)
    t_lo, t_hi = t_edges.gather(1, idx - 1), t_edges.gather(1, idx)
    frac = ((u - cdf_lo) / (cdf_hi - cdf_lo).clamp_min(1e-12)).clamp(0.0, 1.0)
    return t_lo + frac * (t_hi - t_lo)


def hierarchical_samples(
    t_edges: torch.Tensor,
    weights: torch.Tensor,
    n_importance: int,
    *,
    generator: torch.Generator | None = None,
    padding: float = 0.01,
) -> torch.Tensor:
    """NeRF's fine sampling: importance samples from the coarse weights, merged with the coarse edges.

    Args:
        t_edges: ``(n_rays, n_coarse + 1)`` coarse edges.
        weights: ``(n_rays, n_coarse)`` coarse rendering weights (detached here).
        n_importance: new edges per ray.
        generator, padding: as in :func:`sample_pdf`.

    Returns:
        ``(n_rays, n_coarse + n_importance + 1)`` sorted edges, detached; still from ``near`` to
        ``far``, so the fine intervals tile the same segment.
    """
    new_edges = sample_pdf(t_edges, weights, n_importance, generator=generator, padding=padding)
    merged, _ = torch.sort(torch.cat([t_edges.detach(), new_edges], dim=-1), dim=-1)
    return merged
