"""instant-ngp's multiresolution hash encoding, on the CPU.

``L`` levels of vertex grids over the unit cube, their resolutions spaced geometrically from
``base`` to ``finest`` cells a side: ``N_l = floor(base b^l)`` with
``b = exp((ln finest - ln base) / (L - 1))``. Level ``l`` has ``N_l + 1`` vertices a side and a
table of ``rows_l = min((N_l + 1)^3, T)`` rows of ``F`` features (``T = 2^log2_hashmap_size``):

* a level that fits (``(N_l + 1)^3 <= T``) is *dense*: vertex ``(i, j, k)`` is row
  ``i + (N_l + 1) (j + (N_l + 1) k)``, one row per vertex;
* a finer level is *hashed*: vertex ``(i, j, k)`` is row
  ``(i * 1 xor j * 2654435761 xor k * 805459861) mod T`` in uint32 arithmetic (instant-ngp's
  primes), so distinct vertices may share a row -- the collisions the gradient averages out,
  weighted by how much each vertex matters.

A point's encoding is, per level, the trilinear interpolation of its cell's eight corner rows,
concatenated level-major: ``(N, L F)``. All levels live in one ``(sum_l rows_l, F)`` table.

The forward and backward passes run as native kernels where they compiled
(:func:`nerf.fields.kernels.native.hash_encode`): 128 gathers per point at 16 levels are
memory-latency bound, and PyTorch's ``embedding_bag`` / ``index_add_`` pay a per-element
overhead several times the gather itself (``nerf-bench`` / ``tests/test_hash_field.py`` compare
both). The kernels recompute the corners from the points in the backward pass instead of keeping
``(N, L, 8)`` index and weight tensors. The PyTorch path (:func:`hash_encode_reference` layout,
vectorised over points, a loop over levels) computes the same values and is used where the
kernels are not available. The table's gradient goes straight into its persistent ``.grad``
for row-sparse tables (:mod:`nerf.fields.sparse`), marking the rows read.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.kernels import native
from nerf.fields.sparse import is_row_sparse, mark_row_sparse

__all__ = [
    "HASH_PRIMES",
    "HashEncoding",
    "hash_corners",
    "level_layout",
    "level_resolutions",
]

HASH_PRIMES = (1, 2654435761, 805459861)
"""instant-ngp's spatial-hash multipliers of ``i``, ``j`` and ``k``."""

_CORNERS = torch.tensor(
    [[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], dtype=torch.bool
)  # (8, 3): corner c = 4 dx + 2 dy + dz
_UINT32 = 0xFFFFFFFF


def level_resolutions(n_levels: int, base: int, finest: int) -> list[int]:
    """Cells a side of each level, ``floor(base b^l)`` spaced geometrically to ``finest``."""
    if n_levels == 1:
        return [base]
    growth = (math.log(finest) - math.log(base)) / (n_levels - 1)
    # The small slack keeps floor(base * b^(L-1)) at finest despite rounding in exp.
    return [math.floor(base * math.exp(level * growth) + 1e-6) for level in range(n_levels)]


def level_layout(resolutions: list[int], log2_hashmap_size: int) -> list[tuple[int, int, int]]:
    """``(cells a side N_l, rows_l, first row)`` of each level in the one table; dense levels
    have ``rows_l = (N_l + 1)^3``, hashed ones ``2^log2_hashmap_size``."""
    layout, first = [], 0
    for res in resolutions:
        rows = min((res + 1) ** 3, 2**log2_hashmap_size)
        layout.append((res, rows, first))
        first += rows
    return layout


def hash_corners(
    unit: torch.Tensor, resolution: int, rows: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The table rows (of one level) of the corners of each point's cell and their trilinear
    weights.

    Args:
        unit: ``(N, 3)`` points in ``[0, 1]^3`` (clamped to it).
        resolution: cells a side ``N_l >= 1``.
        rows: rows of the level's table: ``(N_l + 1)^3`` (dense) or a power of two (hashed).

    Returns:
        ``(rows (N, 8) int64, weights (N, 8))``, corner ``c = 4 dx + 2 dy + dz``; the weights sum
        to one.
    """
    x = (unit * resolution).clamp(0.0, resolution)  # (N, 3) in cell units
    base = x.floor().clamp_max(resolution - 1)
    frac = x - base
    corners = _CORNERS.to(unit.device)
    vertex = base.long()[:, None, :] + corners.long()  # (N, 8, 3)
    i, j, k = vertex.unbind(-1)
    side = resolution + 1
    if rows == side**3:
        index = i + side * (j + side * k)
    else:
        py, pz = HASH_PRIMES[1], HASH_PRIMES[2]
        index = (i ^ ((j * py) & _UINT32) ^ ((k * pz) & _UINT32)) & (rows - 1)
    weights = torch.where(corners, frac[:, None, :], 1.0 - frac[:, None, :]).prod(dim=-1)
    return index, weights


def _encode_torch(unit: torch.Tensor, table: torch.Tensor, layout) -> torch.Tensor:
    parts = []
    for res, rows, first in layout:
        index, weights = hash_corners(unit, res, rows)
        parts.append(F.embedding_bag(index + first, table, per_sample_weights=weights, mode="sum"))
    return torch.cat(parts, dim=-1)  # (N, L F)


def _backward_torch(unit, grad_out, grad_table, touched, layout) -> None:
    n_features = grad_table.shape[1]
    for level, (res, rows, first) in enumerate(layout):
        index, weights = hash_corners(unit, res, rows)
        g = grad_out[:, level * n_features : (level + 1) * n_features]  # (N, F)
        src = (weights[..., None] * g[:, None, :]).reshape(-1, n_features)
        flat = (index + first).reshape(-1)
        grad_table.index_add_(0, flat, src)
        if touched is not None:
            touched[flat] = True


class _HashEncode(torch.autograd.Function):
    """The encoding with a table-only backward (no gradient for the points)."""

    @staticmethod
    def forward(ctx, table, unit, levels, layout, use_native):
        out = native.hash_encode(unit, table.detach(), levels) if use_native else None
        if out is None:
            out = _encode_torch(unit, table.detach(), layout)
        ctx.save_for_backward(unit)
        ctx.levels, ctx.layout, ctx.use_native = levels, layout, use_native
        ctx.table = table if is_row_sparse(table) else None
        ctx.table_shape = table.shape
        return out

    @staticmethod
    def backward(ctx, grad_out):
        if not ctx.needs_input_grad[0]:
            return None, None, None, None, None
        (unit,) = ctx.saved_tensors
        grad_out = grad_out.contiguous().to(unit.dtype)
        table = ctx.table
        if table is not None:  # straight into the persistent .grad (nerf.train.optim)
            if table.grad is None:
                table.grad = torch.zeros_like(table)
            grad, touched = table.grad, table.touched_rows
        else:
            grad, touched = grad_out.new_zeros(ctx.table_shape), None
        ran = ctx.use_native and native.hash_encode_backward(
            unit, grad_out, grad, touched, ctx.levels
        )
        if not ran:
            _backward_torch(unit, grad_out, grad, touched, ctx.layout)
        return (None if table is not None else grad), None, None, None, None


class HashEncoding(nn.Module):
    """The multiresolution hash encoding of points in the unit cube (see the module).

    Args:
        n_levels: ``L``.
        n_features: ``F`` per level.
        log2_hashmap_size: ``log2 T``, rows of a hashed level's table.
        base_resolution, finest_resolution: cells a side of the coarsest and finest level.
        sparse_updates: make the table row-sparse (:func:`nerf.fields.sparse.mark_row_sparse`).
        init_scale: the table starts uniform in ``[-init_scale, init_scale]`` (instant-ngp:
            ``1e-4``), from the global RNG.

    Attributes:
        table: ``(rows, F)`` parameter, all levels' tables one after the other.
        layout: ``(N_l, rows_l, first row)`` per level (:func:`level_layout`).
        use_native: run the native kernels where they compiled (else PyTorch ops).
    """

    def __init__(
        self,
        n_levels: int,
        n_features: int,
        log2_hashmap_size: int,
        base_resolution: int,
        finest_resolution: int,
        *,
        sparse_updates: bool = True,
        init_scale: float = 1e-4,
    ) -> None:
        super().__init__()
        resolutions = level_resolutions(n_levels, base_resolution, finest_resolution)
        self.layout = level_layout(resolutions, log2_hashmap_size)
        self.n_levels, self.n_features = n_levels, n_features
        self.use_native = True
        total = sum(rows for _, rows, _ in self.layout)
        self.register_buffer(
            "levels", torch.tensor(self.layout, dtype=torch.int64), persistent=False
        )
        table = nn.Parameter(torch.empty(total, n_features).uniform_(-init_scale, init_scale))
        self.table = mark_row_sparse(table) if sparse_updates else table

    @property
    def out_dim(self) -> int:
        """``L F``."""
        return self.n_levels * self.n_features

    def forward(self, unit: torch.Tensor, n_levels: int | None = None) -> torch.Tensor:
        """Args: ``unit`` ``(N, 3)`` points in ``[0, 1]^3`` (clamped to it); ``n_levels``: encode
        the coarsest this many levels only (default: all).

        Returns: ``(N, n_levels F)`` in the table's dtype, level-major; differentiable with
        respect to the table (not to the points).
        """
        if unit.dim() != 2 or unit.shape[-1] != 3:
            raise ValueError(f"HashEncoding takes (N, 3) points, got {tuple(unit.shape)}")
        count = self.n_levels if n_levels is None else n_levels
        if not 1 <= count <= self.n_levels:
            raise ValueError(f"n_levels must be in 1..{self.n_levels}, got {n_levels}")
        unit = unit.to(self.table.dtype).clamp(0.0, 1.0).contiguous()
        levels, layout = self.levels[:count], self.layout[:count]
        return _HashEncode.apply(self.table, unit, levels, layout, self.use_native)
