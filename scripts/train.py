"""Train a NeRF: ``python scripts/train.py CONFIG.yaml [--out RUN_DIR] [--resume] [key=value ...]``.

The same as the ``nerf-train`` console script (see nerf/cli.py).
"""

import sys

from nerf.cli import train_main

if __name__ == "__main__":
    sys.exit(train_main())
