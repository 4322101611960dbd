"""Per-ray random draws that do not depend on how a batch is split across processes.

A data-parallel step renders a slice of the global batch on every rank. For the ranks together
to take exactly the step one process takes on the whole batch, each ray must get the random
numbers it would get there: the same pixel, the same stratified jitter, the same importance
samples, marching offset and random background. Every rank therefore holds the same training
generator (same seed, same draws) and a :class:`RayShard` naming its rows: a per-ray draw is
made for all ``total`` rays of the batch and the rank keeps its rows. The extra numbers cost
little (a few per ray and sample, against a network evaluation per sample), and the generator
advances identically on every rank, so draws that are not per ray (the occupancy grid's cell
subsets) stay identical too.

Every per-ray draw of the renderers goes through :func:`uniform` or :func:`randint`; with a
plain :class:`torch.Generator` they are exactly ``torch.rand`` / ``torch.randint``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["RandomSource", "RayShard", "base_generator", "randint", "uniform"]


@dataclass(frozen=True)
class RayShard:
    """Rows ``[start, stop)`` of a batch of ``total`` rays whose per-ray randomness
    ``generator`` draws for the whole batch.

    Attributes:
        generator: the training generator (the same state on every rank).
        start, stop: this rank's rows of the batch.
        total: rays in the whole (global) batch.
    """

    generator: torch.Generator
    start: int
    stop: int
    total: int

    def __post_init__(self) -> None:
        if not 0 <= self.start <= self.stop <= self.total:
            raise ValueError(f"rows [{self.start}, {self.stop}) are not inside 0..{self.total}")

    @property
    def n_rays(self) -> int:
        return self.stop - self.start

    @classmethod
    def of_rank(cls, generator: torch.Generator, total: int, rank: int, world_size: int):
        """Rank ``rank``'s contiguous share of ``total`` rays: the first ``total % world_size``
        ranks take one ray more than the others."""
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
        base, extra = divmod(total, world_size)
        start = rank * base + min(rank, extra)
        return cls(generator, start, start + base + (rank < extra), total)


RandomSource = torch.Generator | RayShard
"""A training generator, or a rank's rows of a batch drawn from one."""


def base_generator(source: RandomSource | None) -> torch.Generator | None:
    """The generator behind ``source`` (for draws that are not per ray)."""
    return source.generator if isinstance(source, RayShard) else source


def _rows(source: RayShard, n_rays: int) -> slice:
    if n_rays != source.n_rays:
        raise ValueError(
            f"a per-ray draw for {n_rays} rays from a shard of {source.n_rays} rays "
            f"(rows {source.start}..{source.stop} of {source.total})"
        )
    return slice(source.start, source.stop)


def uniform(
    source: RandomSource,
    n_rays: int,
    *shape: int,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``torch.rand(n_rays, *shape)`` from ``source``: a shard draws the whole batch's
    ``(total, *shape)`` and returns its rows."""
    if isinstance(source, RayShard):
        rows = _rows(source, n_rays)
        draw = torch.rand(source.total, *shape, generator=source.generator, dtype=dtype)
        return draw[rows].to(device) if device is not None else draw[rows]
    return torch.rand(n_rays, *shape, generator=source, dtype=dtype, device=device)


def randint(source: RandomSource, high: int, n_rays: int) -> torch.Tensor:
    """``torch.randint(high, (n_rays,))`` from ``source`` (a shard: its rows of the batch's)."""
    if isinstance(source, RayShard):
        rows = _rows(source, n_rays)
        return torch.randint(high, (source.total,), generator=source.generator)[rows]
    return torch.randint(high, (n_rays,), generator=source)
