"""The gallery's figures, in page order: ``--figures`` names -> figure functions.

A new figure is a :data:`~nerf.gallery.figure.FigureFn` (``(GalleryContext) -> Figure``) in its
own module and one line here; the page, ``gallery.json`` and ``--figures`` pick it up.
"""

from __future__ import annotations

from .figure import FigureFn
from .guiding import guided_vs_unguided
from .lighting import direct_vs_path, media_and_surfaces
from .tracking import tracking_at_equal_time

__all__ = ["FIGURES"]

FIGURES: dict[str, FigureFn] = {
    "direct-vs-path": direct_vs_path,
    "media-and-surfaces": media_and_surfaces,
    "tracking": tracking_at_equal_time,
    "guiding": guided_vs_unguided,
}
"""Every figure the gallery renders, by name, in the order of the page."""
