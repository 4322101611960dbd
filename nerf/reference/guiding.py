"""Volume path guiding: a spatio-directional radiance cache learned from the renderer's own paths.

After Herholz et al. 2019 (*Volume Path Guiding Based on Zero-Variance Random Walk Theory*) and
Müller et al. 2017 (*Practical Path Guiding*). The renderer traces an image in rounds of
doubling path counts; after each round the cache is refit from what those paths saw, and the
next round samples with it:

* **directions** at medium scattering vertices by resampled importance sampling (Talbot et al.
  2005) of the product ``phase * L_cache``: ``candidates`` directions drawn from the phase
  function, one kept with probability proportional to the cache's incident radiance, the
  throughput weighted by ``mean_j L(w_j) / L(w_kept)``. Unbiased for any cache; exact in the
  phase function's narrow forward peak (the candidates come from it), which a product with a
  piecewise-constant histogram would blur; and a cache that knows nothing (``L`` constant)
  gives weight 1, plain phase sampling;
* **Russian roulette and splitting** from a weight window around the pixel's estimate (Vorba &
  Křivánek 2016, in Herholz et al.'s zero-variance form): a path whose expected contribution
  ``beta * L_cache(x, w)`` is below the window survives with probability ``q`` and weight
  ``1/q``; one above it is split into ``n`` copies of weight ``1/n``. Both keep the expected
  weight exactly; the window keeps the weights of the guided walk from drifting apart.

**The cache** (:class:`RadianceCache`): a pyramid of cells over the scene box (``1, 2, 4, ...
cells`` per axis), each with an equal-area directional histogram: ``cos_bins`` bands of
``cos(theta)`` (world z) times ``phi_bins`` azimuth sectors, every bin ``4 pi / B`` sr. A point
reads the finest cell that has recorded ``min_vertices`` vertices, so the spatial resolution
follows the data (Müller's SD-tree refines its spatial binary tree for the same reason).
Histograms were chosen over von Mises–Fisher mixtures because their fit is a sum (no EM, no
fitting failures, the same result whatever order the paths arrive in) and over directional
quad-trees because a fixed table of bins vectorises over a batch.

**What is learned.** A medium vertex records the radiance its continuation gathered, divided by
the throughput it carried, in the bin of the direction it took: what a continuation in that
direction can collect, MIS-weighted light hits and later next-event estimates included, the
direct light that next-event estimation at the vertex itself gathered not (a delta light such
as the sun is never hit by a continuation, so guiding it there would be wasted). A bin's
radiance is the mean of its records shrunk towards the cell's mean (:meth:`RadianceCache.refit`).

**Rounds** (:func:`round_ranges`): ``training_fraction`` of the paths are spent in ``rounds``
rounds of doubling size, then the rest with the final cache. ``combine="pool"`` (default) keeps
every path in the image: each round's estimator is unbiased for its fixed cache, so the equally
weighted mean of all paths is unbiased; ``"discard"`` keeps only the final round's paths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Guiding", "RadianceCache", "round_ranges"]

_F64 = torch.float64
_COMBINE = ("pool", "discard")


@dataclass(frozen=True, kw_only=True)
class Guiding:
    """Options of volume path guiding (:func:`nerf.reference.path_trace` ``guiding=``)."""

    directional: bool = True
    """Guided direction sampling at medium scattering vertices (resampled phase samples)."""
    roulette: bool = True
    """Guided Russian roulette and splitting (weight window around the pixel estimate)."""
    distance: bool = False
    """Guided distance sampling: free-flight distances drawn from the product of an approximate
    transmittance and the cache's in-scattered radiance along the ray
    (:mod:`nerf.reference.guided_distance`; media without emission). Off by default: measured
    not to pay on the study's scenes (README, "Volume path guiding")."""
    segments: int = 16
    """Piecewise-constant segments of the guided distance proposal along a ray's media interval."""
    distance_mix: float = 0.5
    """Share of the guided distance proposal that follows the approximate transmittance alone
    (the free-flight density of delta tracking), for robustness where the cache is wrong."""
    cells: int = 16
    """Cells per axis of the finest level of the spatial pyramid over the scene box."""
    cos_bins: int = 4
    """Equal-area bands of ``cos(theta)`` of each cell's directional histogram."""
    phi_bins: int = 8
    """Azimuth sectors of each cell's directional histogram."""
    candidates: int = 8
    """Phase-function candidates per guided direction (resampled importance sampling)."""
    prior_vertices: float = 32.0
    """Pseudo-records of the cell's mean radiance in every bin (sparse bins lean on it)."""
    min_vertices: int = 256
    """Vertices a cell must have recorded before it guides (fewer: phase sampling only)."""
    training_fraction: float = 0.25
    """Fraction of the paths spent in the training rounds (rendered, and learned from)."""
    rounds: int = 4
    """Training rounds, each twice the paths of the one before."""
    window: float = 5.0
    """Ratio of the weight window's bounds (Vorba & Křivánek's ``s``): a path continues
    unchanged while its expected contribution is within ``[2/(1+s), 2s/(1+s)]`` of the pixel's."""
    max_split: int = 8
    """Most copies one path splits into."""
    min_survival: float = 0.05
    """Lowest survival probability of guided Russian roulette (keeps weights bounded)."""
    combine: str = "pool"
    """``pool``: the image averages the paths of every round; ``discard``: only the last's."""

    def __post_init__(self) -> None:
        checks = [
            ("cells", self.cells >= 1, ">= 1"),
            ("cos_bins", self.cos_bins >= 1, ">= 1"),
            ("phi_bins", self.phi_bins >= 1, ">= 1"),
            ("candidates", self.candidates >= 1, ">= 1"),
            ("segments", self.segments >= 1, ">= 1"),
            ("distance_mix", 0.0 <= self.distance_mix <= 1.0, "in [0, 1]"),
            ("prior_vertices", self.prior_vertices > 0.0, "> 0"),
            ("min_vertices", self.min_vertices >= 1, ">= 1"),
            ("training_fraction", 0.0 < self.training_fraction < 1.0, "in (0, 1)"),
            ("rounds", self.rounds >= 1, ">= 1"),
            ("window", self.window > 1.0, "> 1"),
            ("max_split", self.max_split >= 1, ">= 1"),
            ("min_survival", 0.0 < self.min_survival <= 1.0, "in (0, 1]"),
        ]
        for key, ok, wanted in checks:
            if not ok:
                raise ValueError(f"guiding.{key} must be {wanted}, got {getattr(self, key)!r}")
        if self.combine not in _COMBINE:
            raise ValueError(f"guiding.combine must be one of {_COMBINE}, got {self.combine!r}")

    @property
    def window_bounds(self) -> tuple[float, float]:
        """The weight window ``(low, high)`` as ratios of the pixel estimate."""
        s = self.window
        return 2.0 / (1.0 + s), 2.0 * s / (1.0 + s)


def round_ranges(n_paths: int, options: Guiding) -> list[tuple[int, int]]:
    """Half-open path ranges of the training rounds (doubling sizes) and the final round."""
    n_train = int(options.training_fraction * n_paths)
    rounds = options.rounds
    while rounds > 1 and n_train // (2**rounds - 1) < 1:
        rounds -= 1
    first = n_train // (2**rounds - 1)
    if first < 1:
        return [(0, n_paths)]
    ranges, begin = [], 0
    for r in range(rounds):
        size = first * 2**r
        ranges.append((begin, begin + size))
        begin += size
    ranges.append((begin, n_paths))
    return ranges


class RadianceCache:
    """Incident radiance per spatial cell x equal-area direction bin (see module docstring).

    The cells form a pyramid over the scene box (``1, 2, 4, ... cells`` per axis); every record
    goes to its cell on every level, and a point reads the finest cell that has recorded
    ``min_vertices`` vertices, so the spatial resolution follows the data (where paths are
    dense the cache is fine, elsewhere a coarser cell speaks for it).

    ``record`` adds estimates of ``∫_bin L_i dw``; ``refit`` turns the sums into the normalised
    histograms (``probability``) and the radiance table that :meth:`incident_radiance` reads.
    Before the first ``refit`` no cell is learned.
    """

    def __init__(self, bbox_min: torch.Tensor, bbox_max: torch.Tensor, options: Guiding) -> None:
        self.options = options
        self.lo = torch.as_tensor(bbox_min, dtype=_F64)
        extent = torch.as_tensor(bbox_max, dtype=_F64) - self.lo
        self.size = extent.clamp_min(1e-9)
        levels, r = [], options.cells
        while r > 1:
            levels.append(r)
            r = (r + 1) // 2
        self.levels = [1, *reversed(levels)]
        counts = [r**3 for r in self.levels]
        self.offsets = [sum(counts[:k]) for k in range(len(counts))]
        self.n_cells = sum(counts)
        self.n_bins = options.cos_bins * options.phi_bins
        self.bin_solid_angle = 4.0 * math.pi / self.n_bins
        self.sums = torch.zeros(self.n_cells * self.n_bins, dtype=_F64)
        self.counts = torch.zeros(self.n_cells * self.n_bins, dtype=_F64)
        self.vertices = torch.zeros(self.n_cells, dtype=_F64)
        self.learned = torch.zeros(self.n_cells, dtype=torch.bool)
        self.probability = torch.full((self.n_cells, self.n_bins), 1.0 / self.n_bins, dtype=_F64)
        self.radiance = torch.zeros(self.n_cells, self.n_bins, dtype=_F64)
        # In-scattered radiance per cell (direct light included): the distance proposal's guide.
        self.scatter_sums = torch.zeros(self.n_cells, dtype=_F64)
        self.scatter_counts = torch.zeros(self.n_cells, dtype=_F64)
        self.scattered = torch.zeros(self.n_cells, dtype=_F64)
        every = torch.arange(self.n_bins)
        self.centres = self.direction_in_bin(every, torch.full((self.n_bins, 2), 0.5, dtype=_F64))

    # -- indexing -------------------------------------------------------------------------------

    def _cells_on(self, level: int, points: torch.Tensor) -> torch.Tensor:
        res = self.levels[level]
        ijk = ((points - self.lo) / self.size * res).floor().long().clamp(0, res - 1)
        return self.offsets[level] + ijk[:, 0] + res * (ijk[:, 1] + res * ijk[:, 2])

    def cell_of(self, points: torch.Tensor) -> torch.Tensor:
        """The finest learned cell ``(N,)`` holding each of ``points (N, 3)`` (the root cell
        where none has learned; points outside the box: the nearest cell)."""
        cells = self._cells_on(0, points)
        for level in range(1, len(self.levels)):
            finer = self._cells_on(level, points)
            cells = torch.where(self.learned[finer], finer, cells)
        return cells

    def bin_of(self, directions: torch.Tensor) -> torch.Tensor:
        """Direction bin ``(N,)`` of unit ``directions (N, 3)``."""
        o = self.options
        z = directions[:, 2].clamp(-1.0, 1.0)
        iz = ((z + 1.0) * 0.5 * o.cos_bins).floor().long().clamp(0, o.cos_bins - 1)
        phi = torch.atan2(directions[:, 1], directions[:, 0]) % (2.0 * math.pi)
        iphi = (phi / (2.0 * math.pi) * o.phi_bins).floor().long().clamp(0, o.phi_bins - 1)
        return iz * o.phi_bins + iphi

    def direction_in_bin(self, bins: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """A uniform direction (N, 3) inside each bin from ``u (N, 2)``."""
        o = self.options
        iz, iphi = bins // o.phi_bins, bins % o.phi_bins
        z = -1.0 + 2.0 * (iz.to(_F64) + u[:, 0]) / o.cos_bins
        phi = 2.0 * math.pi * (iphi.to(_F64) + u[:, 1]) / o.phi_bins
        r = (1.0 - z * z).clamp_min(0.0).sqrt()
        return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)

    # -- learning -------------------------------------------------------------------------------

    def record(self, points: torch.Tensor, bins: torch.Tensor, values: torch.Tensor) -> None:
        """Add vertices at ``points (N, 3)`` that saw radiance ``values (N,)`` from ``bins``."""
        ok = torch.isfinite(values) & (values >= 0)
        if not bool(ok.all()):
            points, bins, values = points[ok], bins[ok], values[ok]
        ones = torch.ones_like(values)
        for level in range(len(self.levels)):
            cells = self._cells_on(level, points)
            self.sums.index_add_(0, cells * self.n_bins + bins, values)
            self.counts.index_add_(0, cells * self.n_bins + bins, ones)
            self.vertices.index_add_(0, cells, ones)

    def record_scattered(self, points: torch.Tensor, values: torch.Tensor) -> None:
        """Add estimates ``values (N,)`` of the radiance scattered towards the path at medium
        vertices ``points (N, 3)`` (next-event estimate plus continuation, per unit
        throughput)."""
        ok = torch.isfinite(values) & (values >= 0)
        points, values = points[ok], values[ok]
        for level in range(len(self.levels)):
            cells = self._cells_on(level, points)
            self.scatter_sums.index_add_(0, cells, values)
            self.scatter_counts.index_add_(0, cells, torch.ones_like(values))

    def refit(self) -> None:
        """Build the radiance table and the normalised histograms from everything recorded.

        A bin's radiance is the mean of the radiance its records saw, shrunk towards the cell's
        mean by ``prior_vertices`` pseudo-records: ``(sum + k mean) / (count + k)``. Not the
        importance-weighted ``sum L / p`` (unbiased for the bin's integral, but with forward
        scattering the rarely sampled bins get rare, huge ``1/p`` and the histogram is noise); a
        biased cache costs variance only, never the image's expectation.
        """
        o = self.options
        sums = self.sums.reshape(self.n_cells, self.n_bins)
        counts = self.counts.reshape(self.n_cells, self.n_bins)
        mean = sums.sum(-1) / counts.sum(-1).clamp_min(1.0)
        self.learned = (self.vertices >= o.min_vertices) & (mean > 0)
        k = o.prior_vertices
        radiance = (sums + k * mean[:, None]) / (counts + k)
        self.radiance = torch.where(self.learned[:, None], radiance, 0.0)
        shape = radiance / radiance.sum(-1, keepdim=True).clamp_min(1e-300)
        uniform = torch.full_like(shape, 1.0 / self.n_bins)
        self.probability = torch.where(self.learned[:, None], shape, uniform)
        scattered = self.scatter_sums / self.scatter_counts.clamp_min(1.0)
        self.scattered = torch.where(self.learned, scattered, 0.0)

    def incident_radiance(self, cells: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """The learned mean incident radiance ``(N,)`` of the bins of ``directions``."""
        return self.radiance[cells, self.bin_of(directions)]
