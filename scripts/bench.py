"""Benchmark training and rendering on this machine: ``python scripts/bench.py DATASET... --out DIR``.

The same as the ``nerf-bench`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import bench

if __name__ == "__main__":
    bench()
