"""Adam with row-sparse updates for voxel-grid tables.

A training step of a voxel-grid field touches the vertices around a few tens of thousands of
samples -- a few per cent of a ``96^3`` table. Dense Adam reads and writes every row of the
parameter and of both moments each step, and a dense gradient is allocated and zeroed each
step; on a CPU with two cores that can cost more than the samples themselves. Here the grid's
backward passes accumulate straight into a persistent ``.grad`` and mark the rows they touch (``param.touched_rows``, see
:func:`mark_row_sparse`), and the optimiser updates only those rows:

    m_r = b1 m_r + (1 - b1) g_r,   v_r = b2 v_r + (1 - b2) g_r^2,
    p_r -= lr / (1 - b1^t) * m_r / (sqrt(v_r / (1 - b2^t)) + eps)

for the touched rows ``r`` ("lazy" Adam, as TensorFlow's LazyAdam and DVGO's masked Adam: rows
without gradient keep their moments and do not drift with stale momentum). ``t`` counts the
optimiser's steps. Parameters without ``touched_rows`` (the colour MLP) get ordinary dense Adam.
Where the native kernels compiled, a float32 table's update is one pass over its rows in C
(:func:`nerf.fields.kernels.native.row_sparse_adam_`, the same update; a table whose rows are
nearly all touched -- a hash table's -- costs a gather and a scatter of every row otherwise).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import torch

from nerf.fields.kernels import native
from nerf.fields.protocol import RadianceField
from nerf.fields.sparse import is_row_sparse

if TYPE_CHECKING:
    from nerf.config import OptimiserConfig

__all__ = ["RowSparseAdam", "discard_gradients", "gradients_finite", "make_optimizer"]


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
                if is_row_sparse(p) and native.row_sparse_adam_(
                    p.detach(),
                    p.grad,
                    m,
                    v,
                    p.touched_rows,
                    step_size=lr / bias1,
                    betas=(b1, b2),
                    eps=eps,
                    bias2=bias2,
                    weight_decay=wd,
                ):
                    continue  # one native pass over the rows (nerf.fields.kernels.native)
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


def make_optimizer(
    opt: OptimiserConfig, coarse: RadianceField, fine: RadianceField | None
) -> torch.optim.Optimizer:
    """Adam over both fields' parameter groups (:meth:`RadianceField.param_groups`). Each group
    keeps ``lr_scale``, its rate relative to ``optimiser.lr``, so the schedule scales every group
    alike."""
    groups = []
    for module in (coarse, fine):
        if module is None:
            continue
        for group in module.param_groups(opt.lr):
            groups.append({**group, "lr_scale": group["lr"] / opt.lr})
    if any(is_row_sparse(p) for group in groups for p in group["params"]):
        # Voxel-grid tables: update only the rows a step touched (nerf.train.optim).
        return RowSparseAdam(
            groups, lr=opt.lr, betas=tuple(opt.betas), eps=opt.eps, weight_decay=opt.weight_decay
        )
    return torch.optim.Adam(
        groups,
        lr=opt.lr,
        betas=tuple(opt.betas),
        eps=opt.eps,
        weight_decay=opt.weight_decay,
        fused=opt.fused,
    )


def gradients_finite(loss: torch.Tensor, params: Iterable[torch.Tensor]) -> bool:
    """Whether ``loss`` and every gradient are finite (no NaN, no inf).

    One reduction per parameter and one host read: a sum is non-finite exactly when an element
    is (or, for absurd gradients near the float32 limit, when it overflows -- a step worth
    skipping too). The untouched rows of a row-sparse table's gradient are zero, so its whole
    buffer is summed: one streaming pass, cheaper than gathering the touched rows of a table
    most of whose rows a step touches (a hash table's).
    """
    sums = [loss.detach().float().reshape(())]
    for p in params:
        grad = p.grad
        if grad is None:
            continue
        sums.append(grad.sum(dtype=torch.float32))
    return bool(torch.stack(sums).isfinite().all())


def discard_gradients(optimizer: torch.optim.Optimizer) -> None:
    """Drops the gradients of a step without updating anything: dense gradients set to
    ``None``, the touched rows of row-sparse tables zeroed and unmarked."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            if p.grad is None:
                continue
            if is_row_sparse(p):
                rows = p.touched_rows.nonzero()[:, 0]
                p.grad.index_fill_(0, rows, 0.0)
                p.touched_rows.index_fill_(0, rows, False)
            else:
                p.grad = None
