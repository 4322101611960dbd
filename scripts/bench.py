"""Benchmark training and rendering on this machine: ``python scripts/bench.py DATASET... --out DIR``.

A thin wrapper of ``nerf.bench.main`` (the ``nerf-bench`` command); see ``--help``.
"""

import sys

from nerf.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
