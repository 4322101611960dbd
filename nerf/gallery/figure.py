"""What a gallery figure is: a function of a :class:`GalleryContext` returning a :class:`Figure`.

A figure function renders what it needs through :meth:`GalleryContext.render` (seeded by the
gallery seed and the render's name, one thread, a progress bar) and returns its panels as
display-ready images with their numbers; :mod:`nerf.gallery.page` writes them. The list of
figures is :data:`nerf.gallery.figures.FIGURES`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from nerf import reference as ref
from nerf.cameras import Rays
from nerf.scene.procedural import derive_seed

from .scenes import GalleryScene, load_preset

__all__ = ["SIZES", "Figure", "FigureFn", "GalleryContext", "GallerySize", "Panel"]


@dataclass(frozen=True, kw_only=True)
class GallerySize:
    """How large the gallery's renders are; the lecture's sample counts (16 and 50 spp) are the
    figures' own and do not change with the size."""

    surface_resolution: int
    """Pixels a side of the surface figure (direct illumination against path tracing)."""
    media_resolution: int
    """Pixels a side of the figure of media and surfaces (50 spp)."""
    tracking_resolution: int
    """Pixels a side of the tracking comparison (it renders a high-spp reference too)."""
    volume_nodes: int | None
    """Nodes per axis of baked volumes (``None``: the preset's; small galleries bake small)."""
    tracker_seconds: float
    """The equal time: path-tracing seconds each tracker gets."""
    reference_spp: int
    """Samples per pixel of the tracking comparison's reference."""
    guiding_resolution: int
    """Pixels a side of the guided-against-unguided figure."""
    guiding_seconds: float
    """The equal time of the guiding figure: tracing seconds of each render, training included."""
    guiding_reference_spp: int
    """Samples per pixel of the guiding figure's (unguided) reference."""


SIZES = {
    "default": GallerySize(
        surface_resolution=160,
        media_resolution=128,
        tracking_resolution=80,
        volume_nodes=None,
        tracker_seconds=20.0,
        reference_spp=160,
        guiding_resolution=48,
        guiding_seconds=30.0,
        guiding_reference_spp=1024,
    ),
    "quick": GallerySize(
        surface_resolution=16,
        media_resolution=16,
        tracking_resolution=8,
        volume_nodes=16,
        tracker_seconds=0.5,
        reference_spp=64,
        guiding_resolution=8,
        guiding_seconds=3.0,
        guiding_reference_spp=64,
    ),
}
"""``default``: the README's gallery (minutes on two cores); ``quick``: a tiny version of every
figure (seconds; the tests)."""


@dataclass
class Panel:
    """One image of a figure.

    Attributes:
        name: file stem within the figure (``<figure>-<name>.png``).
        label: the caption under the image.
        image: ``(H, W, 3)`` display-referred RGB in ``[0, 1]`` (sRGB-encoded or a colour map).
        numbers: what the caption quotes (spp, seconds, relMSE, ...), JSON-serialisable.
    """

    name: str
    label: str
    image: torch.Tensor
    numbers: dict[str, Any] = field(default_factory=dict)


@dataclass
class Figure:
    """A figure of the gallery.

    Attributes:
        name: its ``--figures`` name and file prefix.
        title: the heading on the page.
        caption: what it shows and how it was measured.
        panels: its images, left to right.
        table: one row of numbers per render (the page's table; ``gallery.json``).
        settings: the resolved settings it rendered with (scene, view, spp, depth, ...).
        renders: the linear renders by name (in memory only: for tests and callers).
        seconds: wall time of the whole figure (set by the gallery runner).
    """

    name: str
    title: str
    caption: str
    panels: list[Panel]
    table: list[dict[str, Any]] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    renders: dict[str, ref.RenderResult] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class GalleryContext:
    """What a figure function gets: the size, the seed and how to render.

    Attributes:
        size: the gallery size.
        seed: the gallery seed; render ``key`` draws from ``derive_seed(seed, *key)``.
        threads: torch threads of every render (1 is fastest for the path loop on a busy
            machine).
        progress: show path tracing's progress bars.
    """

    size: GallerySize
    seed: int = 0
    threads: int = 1
    progress: bool = True
    _presets: dict[str, GalleryScene] = field(default_factory=dict, repr=False)

    def preset(self, name: str) -> GalleryScene:
        """The built scene preset ``name`` (built once per gallery)."""
        if name not in self._presets:
            self._presets[name] = load_preset(name, volume_nodes=self.size.volume_nodes)
        return self._presets[name]

    def render(
        self,
        scene: GalleryScene,
        rays: Rays,
        key: tuple[str, ...],
        *,
        spp: int,
        max_depth: int,
        tracking: str = "delta",
        **options: Any,
    ) -> ref.RenderResult:
        """:func:`nerf.reference.path_trace` of ``rays`` with the seed of ``key``; ``options``
        go to it as they are (e.g. ``russian_roulette_depth``).

        Returns:
            The result; ``rgb`` and ``rgb_error`` are ``(*rays.shape, 3)``,
            ``stats["trace_seconds"]`` the time spent tracing.
        """
        return ref.path_trace(
            scene.scene,
            rays,
            spp=spp,
            max_depth=max_depth,
            seed=derive_seed(self.seed, *key),
            tracking=tracking,
            num_threads=self.threads,
            progress=self.progress,
            **options,
        )


FigureFn = Callable[[GalleryContext], Figure]
"""A figure of the gallery: renders through the context, returns the :class:`Figure`."""
