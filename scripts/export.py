"""Export a run's mesh, point cloud or density grid: ``python scripts/export.py RUN --mesh m.ply``.

The same as the ``nerf-export`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import export

if __name__ == "__main__":
    export()
