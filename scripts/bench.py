"""Benchmark training and rendering on this machine: ``python scripts/bench.py DATASET... --out DIR``.

The same as the ``nerf-bench`` console script (see nerf/cli.py).
"""

import sys

from nerf.cli import bench_main

if __name__ == "__main__":
    sys.exit(bench_main())
