"""Render a procedural scene into a NeRF dataset: ``python scripts/make_scene.py SCENE OUT``.

The same as the ``nerf-make-scene`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import make_scene

if __name__ == "__main__":
    make_scene()
