"""Render a procedural scene into a NeRF dataset: ``python scripts/make_scene.py SCENE OUT``.

A thin wrapper of ``nerf.scene.cli_main`` (the ``nerf-make-scene`` command); see ``--help``.
"""

import sys

from nerf.scene import cli_main

if __name__ == "__main__":
    sys.exit(cli_main(sys.argv[1:]))
