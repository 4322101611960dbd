"""The guided random walk: what :func:`nerf.reference.path_trace` does differently with guiding.

:class:`GuidedWalk` holds a render's :class:`~nerf.reference.guiding.RadianceCache` and, for the
batch being traced, the records the cache learns from. It samples directions at medium vertices
from the guide/phase mixture, applies the weight window (guided Russian roulette and splitting)
and, when a batch ends, turns each vertex's share of the radiance its path gathered into cache
records.

Splitting gives every copy of a path its own radiance row (the original row keeps what was
gathered before the split), so a vertex's record holds the radiance of its own descendants only;
``finish`` folds the copies' rows back into their parents, newest first, before the batch's
radiance is added to the image.
"""

from __future__ import annotations

import torch

from .guiding import Guiding, RadianceCache
from .vectors import channel_mean, channel_sum

__all__ = ["GuidedWalk"]

_F64 = torch.float64
_MAX_ROWS_FACTOR = 4
"""A batch's path rows (with split copies) stay below this multiple of its paths."""


class GuidedWalk:
    """Per-render guiding state (see module docstring)."""

    def __init__(self, scene, options: Guiding) -> None:
        self.options = options
        self.scene = scene
        if options.distance and any(m.emits() for m in scene.media):
            raise ValueError(
                "guiding.distance needs media without emission (homogeneous or grid media; "
                "its estimator does not collect emission)"
            )
        self.cache = RadianceCache(scene.bbox[0], scene.bbox[1], options)
        self.training = True
        self.estimate: torch.Tensor | None = None
        self.splits = 0
        self.killed = 0
        self.distance_flights = 0
        self._begin_batch(0)

    # -- batch bookkeeping ----------------------------------------------------------------------

    def _begin_batch(self, rows: int) -> None:
        self.rows = rows
        self.root = torch.arange(rows)
        self._parents: list[tuple[int, torch.Tensor]] = []
        self._vertices: list[tuple[torch.Tensor, ...]] = []

    def begin_batch(self, rows: int, estimate: torch.Tensor | None) -> None:
        """Start a batch of ``rows`` paths; ``estimate (rows,)``: their pixels' mean radiance."""
        self._begin_batch(rows)
        self.estimate = estimate

    def finish(self, radiance: torch.Tensor) -> torch.Tensor:
        """Fold split copies into their parents, learn from the batch; its ``(rows, 3)`` radiance."""
        for start, parents in reversed(self._parents):
            radiance.index_add_(0, parents, radiance[start : start + parents.numel()].clone())
        if self.training and self._vertices:
            vertices = (torch.cat(v) for v in zip(*self._vertices, strict=True))
            rows, points, bins, beta, snapshot, direct = vertices
            gathered = (channel_sum(radiance[rows]) - snapshot).clamp_min(0.0)
            values = torch.where(beta > 0, gathered / beta.clamp_min(1e-300), 0.0)
            self.cache.record(points, bins, values)
            self.cache.record_scattered(points, direct + values)
        return radiance[: self.rows]

    def end_round(self, last_training_round: bool) -> None:
        """Refit the cache from what the round's paths recorded."""
        self.cache.refit()
        if last_training_round:
            self.training = False

    # -- directions -----------------------------------------------------------------------------

    def sample_direction(self, weights, wo, cells, generator):
        """Directions at medium vertices: ``(wi (N, 3), phase pdf (N,), weight (N,))``.

        In learned cells, resampled importance sampling: ``candidates`` directions are drawn
        from the phase function and one is chosen with probability proportional to the cache's
        incident radiance ``L(w_j)``. The throughput takes the RIS weight
        ``mean_j L(w_j) / L(w_chosen)``, which makes the estimator unbiased for the target
        ``phase * L`` (Talbot et al. 2005) without a closed-form pdf; where the cache knows
        nothing (``L`` constant) it is exactly 1 and the walk is plain phase sampling. The phase
        pdf is what MIS with next-event estimation uses on both sides (any consistent partition
        of unity keeps MIS unbiased).
        """
        n = wo.shape[0]
        wi, pdf = self.scene.phase_sample(
            weights, wo, torch.rand(n, 3, dtype=_F64, generator=generator)
        )
        weight = torch.ones(n, dtype=_F64)
        rows = torch.nonzero(self.cache.learned[cells]).squeeze(1)
        if not self.options.directional or rows.numel() == 0:
            return wi, pdf, weight
        m, k = rows.numel(), self.options.candidates
        rep = rows.repeat_interleave(k)
        u = torch.rand(m * k, 3, dtype=_F64, generator=generator)
        candidates, candidate_pdf = self.scene.phase_sample(weights[rep], wo[rep], u)
        radiance = self.cache.incident_radiance(cells[rep], candidates).reshape(m, k)
        cdf = torch.cumsum(radiance, -1)
        x = torch.rand(m, dtype=_F64, generator=generator) * cdf[:, -1]
        pick = torch.searchsorted(cdf, x[:, None], right=True).squeeze(1).clamp_max(k - 1)
        chosen = torch.arange(m) * k + pick
        wi[rows] = candidates[chosen]
        pdf[rows] = candidate_pdf[chosen]
        weight[rows] = radiance.mean(-1) / radiance.reshape(-1)[chosen]
        return wi, pdf, weight

    # -- records --------------------------------------------------------------------------------

    def note_vertex(self, rows, points, wi, beta, snapshot, direct) -> None:
        """A medium vertex: its row, position and sampled direction, the throughput after it
        (summed over channels), its row's radiance (summed) so far and its next-event estimate
        per unit throughput (summed; for the in-scattered radiance the distance guide learns)."""
        if self.training:
            bins = self.cache.bin_of(wi)
            self._vertices.append((rows, points, bins, beta, snapshot, direct))

    # -- Russian roulette and splitting ---------------------------------------------------------

    def window(self, rows, origins, directions, throughput, generator):
        """The weight window for continuing paths.

        Returns ``(handled (N,) bool, copies (N,) long, factor (N,))``: rows outside a learned
        cell or without a pixel estimate are not handled (the caller's roulette applies); handled
        rows continue as ``copies`` paths (0: ended by roulette) of throughput ``factor`` times
        their own.
        """
        n = rows.shape[0]
        copies = torch.ones(n, dtype=torch.long)
        factor = torch.ones(n, dtype=_F64)
        if not self.options.roulette or self.estimate is None or n == 0:
            return torch.zeros(n, dtype=torch.bool), copies, factor
        cells = self.cache.cell_of(origins)
        pixel = self.estimate[self.root[rows]]
        handled = self.cache.learned[cells] & (pixel > 0)
        expected = channel_mean(throughput) * self.cache.incident_radiance(cells, directions)
        ratio = expected / pixel.clamp_min(1e-300)
        low, high = self.options.window_bounds
        below = handled & (ratio < low)
        q = (ratio / low).clamp(self.options.min_survival, 1.0)
        survive = torch.rand(n, dtype=_F64, generator=generator) < q
        copies = torch.where(below & ~survive, 0, copies)
        factor = torch.where(below, 1.0 / q, factor)
        above = handled & (ratio > high)
        split = torch.ceil(ratio / high).clamp(1, self.options.max_split).long()
        split = self._bounded(torch.where(above, split, 1), n)
        copies = torch.where(above, split, copies)
        factor = torch.where(above, 1.0 / split.to(_F64), factor)
        self.killed += int((copies == 0).sum())
        self.splits += int((copies > 1).sum())
        return handled, copies, factor

    def _bounded(self, split: torch.Tensor, n: int) -> torch.Tensor:
        """Cap the copies so the batch's rows stay within ``_MAX_ROWS_FACTOR`` times its paths."""
        budget = _MAX_ROWS_FACTOR * max(self.rows, 1) - int(self.root.numel())
        cap = int(split.max()) if split.numel() else 1
        while cap > 1 and int(split.clamp_max(cap).sum()) - n > budget:
            cap //= 2
        return split.clamp_max(cap)

    def new_rows(self, parents: torch.Tensor, radiance: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Give the copies of split paths their own rows: ``(rows (M,), radiance)``."""
        start = radiance.shape[0]
        rows = torch.arange(start, start + parents.numel())
        self._parents.append((start, parents))
        self.root = torch.cat([self.root, self.root[parents]])
        grown = torch.cat([radiance, torch.zeros(parents.numel(), 3, dtype=radiance.dtype)])
        return rows, grown
