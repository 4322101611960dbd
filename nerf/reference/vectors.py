"""Three-component reductions written out: ``x[..., 0] + x[..., 1] + x[..., 2]``.

PyTorch reduces a last axis of length 3 (``(a * b).sum(-1)``, ``rgb.mean(-1)``) with its general
reduction kernel, which on a ``(128k, 3)`` float64 batch takes about eight times as long as the
three strided reads and two adds spelled out (3.4 ms against 0.4 ms on one thread of the
project's AMD EPYC); the renderer does thousands of them per view. Same values up to the order of
the two additions (an ulp).
"""

from __future__ import annotations

import torch

__all__ = ["channel_mean", "channel_sum", "dot"]


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum_k a[..., k] b[..., k]`` over a last axis of 3 (broadcasting)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def channel_sum(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` for a last axis of 3."""
    return x[..., 0] + x[..., 1] + x[..., 2]


def channel_mean(x: torch.Tensor) -> torch.Tensor:
    """``x.mean(-1)`` for a last axis of 3."""
    return channel_sum(x) / 3.0
