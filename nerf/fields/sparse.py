"""Row-sparse gradients for table parameters (voxel grids, factor planes), and the weighted
gather of table rows that produces them.

A step of a voxel-grid field touches a few per cent of its table's rows. Its backward passes add
their gradient straight into a persistent ``.grad`` and mark the rows they touched
(``param.touched_rows``); the trainer's :class:`nerf.train.optim.RowSparseAdam` then updates and
re-zeroes only those rows.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["accumulate_rows_", "is_row_sparse", "mark_row_sparse", "weighted_rows"]


def mark_row_sparse(param: torch.Tensor) -> torch.Tensor:
    """Give a 2-D table parameter a ``touched_rows`` mask (``(rows,)`` bool, all False).

    Custom backward passes that know which rows they touch (:mod:`nerf.fields.grid`) then add
    their gradient into ``param.grad`` in place and set those rows; :class:`RowSparseAdam`
    updates and re-zeroes only them. Returns ``param``.
    """
    if param.ndim != 2:
        raise ValueError(f"row-sparse parameters are (rows, channels) tables, got {param.shape}")
    param.touched_rows = torch.zeros(param.shape[0], dtype=torch.bool, device=param.device)
    return param


def is_row_sparse(param: torch.Tensor) -> bool:
    """Whether ``param`` was marked by :func:`mark_row_sparse`."""
    return getattr(param, "touched_rows", None) is not None


def accumulate_rows_(param: torch.Tensor, rows: torch.Tensor, values: torch.Tensor) -> None:
    """``param.grad[rows] += values`` (duplicates summed) and mark ``rows`` touched.

    The gradient buffer is allocated once and kept (zeroed row-wise by the optimiser), so no
    full-size tensor is allocated per step.
    """
    if param.grad is None:
        param.grad = torch.zeros_like(param)
    param.grad.index_add_(0, rows, values.to(param.grad.dtype))
    param.touched_rows[rows] = True


class _WeightedRows(torch.autograd.Function):
    """``sum_k w_k table[i_k]`` with a scatter-add backward (the table's gradient only)."""

    @staticmethod
    def forward(ctx, table, indices, weights):
        ctx.save_for_backward(indices, weights)
        ctx.table_shape = table.shape
        ctx.table = table if is_row_sparse(table) else None
        return F.embedding_bag(indices, table, per_sample_weights=weights, mode="sum")

    @staticmethod
    def backward(ctx, grad_out):
        indices, weights = ctx.saved_tensors
        grad_table = None
        if ctx.needs_input_grad[0]:
            channels = ctx.table_shape[1]
            src = (weights[..., None] * grad_out[:, None, :]).reshape(-1, channels)
            if ctx.table is not None:  # straight into the persistent .grad (nerf.train.optim)
                accumulate_rows_(ctx.table, indices.reshape(-1), src)
                return None, None, None
            grad_table = grad_out.new_zeros(ctx.table_shape)
            grad_table.index_add_(0, indices.reshape(-1), src)
        return grad_table, None, None


def weighted_rows(
    table: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Weighted sums of table rows, ``out[n] = sum_k weights[n, k] table[indices[n, k]]``: the
    interpolation of a channels-last vertex table (trilinear: 8 corners, bilinear: 4, linear: 2).

    One ``F.embedding_bag`` with the weights as per-sample weights; the backward is one
    ``index_add_`` (into the persistent gradient of a row-sparse table, marking its rows).

    Args:
        table: ``(rows, C)`` vertex values.
        indices: ``(N, K)`` rows.
        weights: ``(N, K)`` weights.

    Returns:
        ``(N, C)``; differentiable with respect to ``table`` (not to the weights).
    """
    if indices.ndim != 2 or indices.shape != weights.shape:
        raise ValueError(
            f"indices {tuple(indices.shape)} and weights {tuple(weights.shape)} must be (N, K)"
        )
    return _WeightedRows.apply(table, indices, weights.to(table.dtype))
