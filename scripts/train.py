"""Train a NeRF: ``python scripts/train.py CONFIG.yaml [--out RUN_DIR] [--resume] [key=value ...]``.

The same as the ``nerf-train`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import train

if __name__ == "__main__":
    train()
