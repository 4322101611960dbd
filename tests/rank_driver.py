"""A rank of a torchrun job for the tests: a command line, with faults injected on one rank.

``torchrun ... tests/rank_driver.py COMMAND MODE arguments...``; COMMAND is ``train``
(``nerf-train``), ``make-scene``, ``eval`` or ``export``; MODE:

- ``plain``: the command as it is.
- ``bad-data``: rank 1 gets ``data.path`` of a folder that does not exist.
- ``other-config``: rank 1 gets a different ``optimiser.lr``.
- ``sigint-at-K``: rank 1 sends itself SIGINT (Ctrl-C) while it takes step K; rank 0 is not
  signalled, so the job stops after the same step only if the ranks agree on it.
"""

from __future__ import annotations

import os
import signal
import sys

from nerf import cli

command, mode, *args = sys.argv[1:]
rank = int(os.environ["RANK"])
if mode not in ("plain", "bad-data", "other-config") and not mode.startswith("sigint-at-"):
    sys.exit(f"unknown mode {mode}")
if mode == "bad-data" and rank == 1:
    args.append("data.path=/nonexistent/dataset")
elif mode == "other-config" and rank == 1:
    args.append("optimiser.lr=0.123")
elif mode.startswith("sigint-at-") and rank == 1:
    import nerf.train.ranks as ranks

    at = int(mode.removeprefix("sigint-at-"))
    step = ranks.loop_step

    def interrupted_step(state, images, cameras=None):
        if state.step + 1 == at:
            os.kill(os.getpid(), signal.SIGINT)
        return step(state, images, cameras)

    ranks.loop_step = interrupted_step
main = {
    "train": cli.train_main,
    "make-scene": cli.make_scene_main,
    "eval": cli.eval_main,
    "export": cli.export_main,
}
sys.exit(main[command](args))
