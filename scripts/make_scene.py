"""Render a procedural scene into a NeRF dataset: ``python scripts/make_scene.py SCENE OUT``.

The same as the ``nerf-make-scene`` console script (see nerf/cli.py).
"""

import sys

from nerf.cli import make_scene_main

if __name__ == "__main__":
    sys.exit(make_scene_main())
