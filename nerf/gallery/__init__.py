"""The lecture's gallery: the figures of its "Results" slides, rendered from the scene presets.

``nerf-gallery OUT`` (:func:`nerf.cli.gallery_main`, body :func:`run`) renders every figure of
:data:`FIGURES` -- a :data:`FigureFn` each (:mod:`.figure`): direct illumination against path
tracing (:mod:`.lighting`), path tracing of media and surfaces at 50 spp, and delta / spectral /
decomposition tracking at equal time scored by relMSE (:mod:`.tracking`) -- on the presets of
``configs/scenes`` (:mod:`.scenes`), and writes PNGs, ``index.html``, ``index.md`` and
``gallery.json`` (:mod:`.page`).
"""

from .figure import SIZES, Figure, FigureFn, GalleryContext, GallerySize, Panel
from .figures import FIGURES
from .main import gallery_parser, make_gallery, run

__all__ = [
    "FIGURES",
    "SIZES",
    "Figure",
    "FigureFn",
    "GalleryContext",
    "GallerySize",
    "Panel",
    "gallery_parser",
    "make_gallery",
    "run",
]
