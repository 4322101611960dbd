"""Row-sparse gradients for table parameters (voxel grids).

A step of a voxel-grid field touches a few per cent of its table's rows. Its backward passes add
their gradient straight into a persistent ``.grad`` and mark the rows they touched
(``param.touched_rows``); the trainer's :class:`nerf.train.optim.RowSparseAdam` then updates and
re-zeroes only those rows.
"""

from __future__ import annotations

import torch

__all__ = ["accumulate_rows_", "is_row_sparse", "mark_row_sparse"]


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
