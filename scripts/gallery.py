"""Render the lecture's gallery: ``python scripts/gallery.py OUT [--quick]``.

The same as the ``nerf-gallery`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import gallery

if __name__ == "__main__":
    gallery()
