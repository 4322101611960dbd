"""Data-parallel training steps: every rank renders its slice of the global batch and the
gradients are summed across ranks, so ``W`` ranks take the step one process takes.

The global batch is ``sampling.rays_per_batch`` rays; rank ``r`` renders rows
``[start_r, stop_r)`` (:class:`nerf.render.shards.RayShard`) with the per-ray random numbers
one process would give them. The loss is a mean over rays, so the global loss is
``sum_r (n_r / B) L_r``: each rank back-propagates ``(n_r / B) L_r`` (plus ``1 / W`` of the
regularisers, which every rank computes on the same parameters) and :class:`GradientSync`
sums the gradients. Every rank then holds the gradient of the global loss and takes the same
Adam step, so the replicas stay equal without broadcasting parameters.

Why not ``DistributedDataParallel``: a training step is not one call of one module. The coarse
and fine fields, the density-only queries of the occupancy grid and the fused native passes
all produce gradients, and the voxel and hash tables have row-sparse gradients written straight
into persistent buffers (:mod:`nerf.fields.sparse`), which DDP's reducer does not see. One
flattened all-reduce after the backward pass is what DDP does with its buckets, without the
overlap of communication and computation, which on a CPU (the backward pass and gloo's
thread share the same cores) buys little.

Row-sparse tables (``sparse_sync``): ``"rows"`` first sums the ranks' touched-row masks, then
sums only the gradient rows touched on some rank (the union); ``"dense"`` sums the whole
gradient buffer. The first moves one byte a row plus the touched rows, the second the whole
table every step; ``scripts/distributed_study.py`` measures both (``NERF_SPARSE_SYNC``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from nerf import distributed
from nerf.errors import ConfigError
from nerf.fields.sparse import is_row_sparse
from nerf.losses import LossTerms

__all__ = ["SPARSE_SYNC", "GradientSync"]

SPARSE_SYNC = ("rows", "dense")


class GradientSync:
    """Sums the gradients (and the step's losses) of all ranks, in place.

    Args:
        sparse_sync: ``"rows"`` or ``"dense"`` for row-sparse tables (see the module docstring;
            default: the ``NERF_SPARSE_SYNC`` environment variable, else ``"rows"``).
    """

    def __init__(self, sparse_sync: str | None = None) -> None:
        sparse_sync = sparse_sync or os.environ.get("NERF_SPARSE_SYNC", "rows")
        if sparse_sync not in SPARSE_SYNC:
            raise ConfigError(f"NERF_SPARSE_SYNC must be one of {SPARSE_SYNC}, got {sparse_sync!r}")
        self.sparse_sync = sparse_sync
        self.bytes_per_step = 0
        """Bytes this rank contributed to the last step's all-reduces."""

    def reduce(self, params: Sequence[torch.Tensor], terms: LossTerms) -> LossTerms:
        """Sums every rank's gradients into each ``param.grad`` and returns the summed losses.

        A dense parameter that got no gradient on any rank keeps ``grad = None`` (Adam then
        skips it, as one process would); one that got a gradient on some rank only receives
        the sum (zeros elsewhere). Row-sparse tables end with the union of the touched rows.
        """
        sparse = [p for p in params if is_row_sparse(p)]
        dense = [p for p in params if not is_row_sparse(p)]
        sent = 0
        union: list[torch.Tensor] = []
        if sparse:
            # One byte a row counts up to 255 ranks.
            count = torch.uint8 if distributed.current().world_size < 256 else torch.int32
            masks = torch.cat([p.touched_rows.to(count) for p in sparse])
            distributed.all_reduce_(masks, "summing the touched rows")
            sent += masks.numel() * masks.element_size()
            offset = 0
            for p in sparse:
                rows = p.shape[0]
                union.append(masks[offset : offset + rows] > 0)
                offset += rows
        # Losses (already weighted by the rank's share of the batch) and dense gradients, with
        # one flag per dense parameter: did this rank produce a gradient for it?
        values = [terms.total, terms.fine, terms.coarse, terms.mse_fine, terms.baseline_mse]
        parts = [torch.stack([t.detach().float().reshape(()) for t in values])]
        parts.append(torch.tensor([float(p.grad is not None) for p in dense]))
        for p in dense:
            grad = p.grad
            parts.append(torch.zeros(p.numel()) if grad is None else grad.reshape(-1).float())
        for p, mask in zip(sparse, union, strict=True):
            if p.grad is None:  # this rank's slice never reached the table yet
                p.grad = torch.zeros_like(p)
            if self.sparse_sync == "dense":
                parts.append(p.grad.reshape(-1).float())
            else:
                parts.append(p.grad[mask].reshape(-1).float())
        flat = torch.cat(parts)
        distributed.all_reduce_(flat, "summing gradients")
        self.bytes_per_step = sent + flat.numel() * flat.element_size()
        n_terms = len(values)
        summed = LossTerms(*flat[:n_terms].unbind())
        present = flat[n_terms : n_terms + len(dense)] > 0
        offset = n_terms + len(dense)
        for p, has in zip(dense, present.tolist(), strict=True):
            n = p.numel()
            if has:
                p.grad = flat[offset : offset + n].view_as(p).to(p.dtype).clone()
            offset += n
        for p, mask in zip(sparse, union, strict=True):
            if self.sparse_sync == "dense":
                n = p.numel()
                p.grad.copy_(flat[offset : offset + n].view_as(p))
            else:
                n = int(mask.sum()) * p.shape[1]
                p.grad[mask] = flat[offset : offset + n].view(-1, p.shape[1]).to(p.grad.dtype)
            p.touched_rows.copy_(mask)
            offset += n
        return summed
