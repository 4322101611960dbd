"""Adam with row-sparse updates for voxel-grid tables.

A training step of a voxel-grid field touches the vertices around a few tens of thousands of
samples -- a few per cent of a ``96^3`` table. Dense Adam reads and writes every row of the
parameter and of both moments each step, and a dense gradient is allocated and zeroed each
step; on a CPU with two cores that costs more than the samples themselves (measured: ~45 ms of a
~230 ms step for a ``96^3 x 13`` table). Here the grid's backward passes accumulate straight
into a persistent ``.grad`` and mark the rows they touch (``param.touched_rows``, see
:func:`mark_row_sparse`), and the optimiser updates only those rows:

    m_r = b1 m_r + (1 - b1) g_r,   v_r = b2 v_r + (1 - b2) g_r^2,
    p_r -= lr / (1 - b1^t) * m_r / (sqrt(v_r / (1 - b2^t)) + eps)

for the touched rows ``r`` ("lazy" Adam, as TensorFlow's LazyAdam and DVGO's masked Adam: rows
without gradient keep their moments and do not drift with stale momentum). ``t`` counts the
optimiser's steps. Parameters without ``touched_rows`` (the colour MLP) get ordinary dense Adam.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["RowSparseAdam", "is_row_sparse", "mark_row_sparse"]


def mark_row_sparse(param: torch.Tensor) -> torch.Tensor:
    """Give a 2-D table parameter a ``touched_rows`` mask (``(rows,)`` bool, all False).

    Custom backward passes that know which rows they touch (:mod:`nerf.grid_fields`) then add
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


class RowSparseAdam(torch.optim.Optimizer):
    """Adam that updates only the touched rows of row-sparse parameters (see the module).

    Args:
        params: parameters or parameter groups (groups may carry extra keys, e.g. ``lr_scale``).
        lr, betas, eps, weight_decay: as in :class:`torch.optim.Adam` (L2 weight decay is added
            to the gradient of the rows being updated).
    """

    def __init__(
        self,
        params: Iterable,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
    ) -> None:
        if lr < 0 or eps < 0 or weight_decay < 0 or not all(0 <= b < 1 for b in betas):
            raise ValueError(f"invalid Adam settings lr={lr}, betas={betas}, eps={eps}")
        defaults = {"lr": lr, "betas": tuple(betas), "eps": eps, "weight_decay": weight_decay}
        super().__init__(params, defaults)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Zero (or drop) the gradients of the dense parameters; row-sparse gradients are zeroed
        row by row in :meth:`step` and their buffers kept."""
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None or is_row_sparse(p):
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            lr, eps, wd = group["lr"], group["eps"], group["weight_decay"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float64)
                    state["exp_avg"] = torch.zeros_like(p)
                    state["exp_avg_sq"] = torch.zeros_like(p)
                state["step"] += 1
                t = float(state["step"])
                bias1, bias2 = 1.0 - b1**t, 1.0 - b2**t
                m, v = state["exp_avg"], state["exp_avg_sq"]
                if is_row_sparse(p):
                    rows = p.touched_rows.nonzero()[:, 0]
                    if rows.numel() == 0:
                        continue
                    g = p.grad.index_select(0, rows)
                    p.grad.index_fill_(0, rows, 0.0)
                    p.touched_rows.index_fill_(0, rows, False)
                    value = p.index_select(0, rows)
                    if wd:
                        g = g.add(value, alpha=wd)
                    m_r = m.index_select(0, rows).lerp_(g, 1.0 - b1)
                    v_r = v.index_select(0, rows).mul_(b2).addcmul_(g, g, value=1.0 - b2)
                    denom = (v_r / bias2).sqrt_().add_(eps)
                    value.addcdiv_(m_r, denom, value=-lr / bias1)
                    m.index_copy_(0, rows, m_r)
                    v.index_copy_(0, rows, v_r)
                    p.index_copy_(0, rows, value)
                else:
                    g = p.grad if not wd else p.grad.add(p, alpha=wd)
                    m.lerp_(g, 1.0 - b1)
                    v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                    denom = (v / bias2).sqrt_().add_(eps)
                    p.addcdiv_(m, denom, value=-lr / bias1)
        return loss
