"""Render the lecture's gallery: ``python scripts/gallery.py OUT [--quick]``.

The same as the ``nerf-gallery`` console script (see nerf/cli.py).
"""

import sys

from nerf.cli import gallery_main

if __name__ == "__main__":
    sys.exit(gallery_main())
