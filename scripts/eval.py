"""Evaluate a run: ``python scripts/eval.py RUN_DIR [--split test]``.

The same as the ``nerf-eval`` console script (see nerf/cli.py).
"""

import sys

from nerf.cli import eval_main

if __name__ == "__main__":
    sys.exit(eval_main())
