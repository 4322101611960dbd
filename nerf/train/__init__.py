"""Training: the state and its step, checkpoints, the run folder, the loop, the optimiser.

``state`` (fields, optimiser, generator, schedule, one step) sits below ``checkpoint`` and
``run``; ``loop`` (``nerf-train``'s driver) is on top, and nothing else in the library imports
it. The names below are loaded on first use, so importing ``nerf.train.checkpoint`` (as the
evaluator does) does not import the loop.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CHECKPOINT_NAME": "checkpoint",
    "load_checkpoint": "checkpoint",
    "load_trained": "checkpoint",
    "restore_state": "checkpoint",
    "save_checkpoint": "checkpoint",
    "TrainResult": "loop",
    "train": "loop",
    "TrainState": "state",
    "build_fields": "state",
    "create_state": "state",
    "learning_rate": "state",
    "next_batch": "state",
    "run_progress": "state",
    "train_step": "state",
    # Names the package exported before it was split into stages, at their new homes.
    "RunFolderError": "nerf.errors",
    "environment_info": "nerf.runtime",
    "render_image": "nerf.render.image",
    "resolve_config": "nerf.config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'nerf.train' has no attribute {name!r}")
    if "." not in module:
        module = f"nerf.train.{module}"
    return getattr(importlib.import_module(module), name)
