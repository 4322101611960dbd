"""Evaluate a run: ``python scripts/eval.py RUN_DIR [--split test]``.

The same as the ``nerf-eval`` console script (see nerf/console.py and nerf/cli.py).
"""

from nerf.console import evaluate

if __name__ == "__main__":
    evaluate()
