"""Checkpoints: a run's fields, optimiser, occupancy grid, step, clock and RNG states.

``RUN/checkpoint.pt`` is written atomically (the old one stays until the new one is complete) and
read with ``weights_only`` loading; :func:`load_trained` gives a run's fields for rendering
without any of the training loop.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from nerf.config import Config, config_to_dict
from nerf.errors import RunFolderError
from nerf.fields.protocol import RadianceField
from nerf.io.atomic import atomic_write
from nerf.render.occupancy import OccupancyGrid
from nerf.runtime import environment_info
from nerf.train.optim import make_optimizer
from nerf.train.state import TrainState, build_fields, scene_aabb

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_NAME",
    "load_checkpoint",
    "load_trained",
    "restore_state",
    "save_checkpoint",
]

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = 1


def save_checkpoint(state: TrainState, path: str | os.PathLike) -> None:
    """Writes fields, optimiser, step, elapsed time and RNG states atomically (temp + rename,
    flushed to the disk first)."""
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "step": state.step,
        "elapsed": state.elapsed,
        "coarse": state.coarse.state_dict(),
        "fine": None if state.fine is None else state.fine.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "occupancy": None if state.occupancy is None else state.occupancy.state_dict(),
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "config": config_to_dict(state.config),
        "environment": environment_info(),
    }
    atomic_write(path, lambda temp: torch.save(checkpoint, temp), fsync=True)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Reads a checkpoint (tensors and plain data only: ``weights_only`` loading).

    Raises:
        RunFolderError: missing, truncated, corrupt or of an unknown format.
    """
    path = Path(path)
    if not path.is_file():
        raise RunFolderError(f"{path}: no checkpoint (was the run trained?)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many kinds for a damaged file
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise RunFolderError(f"{path}: unreadable or corrupt checkpoint ({message})") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise RunFolderError(f"{path}: not a checkpoint of format {CHECKPOINT_FORMAT}")
    return checkpoint


def restore_state(state: TrainState, checkpoint: dict[str, Any], path: str = "") -> None:
    """Loads a checkpoint into a state built from the same config."""
    try:
        state.coarse.load_state_dict(checkpoint["coarse"])
        if state.fine is not None:
            state.fine.load_state_dict(checkpoint["fine"])
        if state.occupancy is not None:
            state.occupancy.load_state_dict(checkpoint["occupancy"])
        # A grid field may have been upsampled: the optimiser must see the loaded shapes.
        state.optimizer = make_optimizer(state.config.optimiser, state.coarse, state.fine)
        state.optimizer.load_state_dict(checkpoint["optimizer"])
        state.generator.set_state(checkpoint["generator"])
        torch.set_rng_state(checkpoint["torch_rng"])
    except (KeyError, RuntimeError, TypeError, ValueError) as error:
        message = str(error).splitlines()[0]
        raise RunFolderError(
            f"{path}: checkpoint does not match the config's fields ({message})"
        ) from None
    state.step = int(checkpoint["step"])
    state.elapsed = float(checkpoint["elapsed"])


def load_trained(
    run_dir: str | os.PathLike, config: Config
) -> tuple[RadianceField, RadianceField | None, OccupancyGrid | None, int]:
    """The trained fields, the occupancy grid (``None`` without one) and the step of a run."""
    path = Path(run_dir) / CHECKPOINT_NAME
    checkpoint = load_checkpoint(path)
    coarse, fine = build_fields(config)
    occupancy = None
    try:
        coarse.load_state_dict(checkpoint["coarse"])
        if fine is not None:
            fine.load_state_dict(checkpoint["fine"])
        if config.occupancy.enabled:
            occupancy = OccupancyGrid(scene_aabb(config), config.occupancy.grid)
            occupancy.load_state_dict(checkpoint["occupancy"])
    except (KeyError, RuntimeError, TypeError) as error:
        message = str(error).splitlines()[0]
        raise RunFolderError(f"{path}: checkpoint does not match config.yaml ({message})") from None
    coarse.eval()
    if fine is not None:
        fine.eval()
    return coarse, fine, occupancy, int(checkpoint["step"])
