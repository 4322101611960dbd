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
        "skipped_steps": state.skipped_steps,
        "world_size": state.world_size,
        "coarse": state.coarse.state_dict(),
        "fine": None if state.fine is None else state.fine.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "occupancy": None if state.occupancy is None else state.occupancy.state_dict(),
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "config": config_to_dict(state.config),
        "environment": environment_info(),
    }
    atomic_write(path, lambda temp: _save(checkpoint, temp), fsync=True)


def _save(checkpoint: dict[str, Any], temp: Path) -> None:
    # Through a Python file object: a failed write (ENOSPC, EIO) raises the OSError that names
    # the errno; torch's own C++ file writer reports it as an opaque RuntimeError.
    # (torch then replaces it by a RuntimeError while closing its archive: the OSError is
    # the context of that one, and is what is raised here).
    with open(temp, "wb") as handle:
        try:
            torch.save(checkpoint, handle)
        except RuntimeError as error:
            cause = error.__context__
            while cause is not None and not isinstance(cause, OSError):
                cause = cause.__context__
            if cause is None:
                raise
            raise cause from None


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
        raise RunFolderError(
            f"{path}: unreadable or corrupt checkpoint ({_load_problem(error)}); resume from "
            "an intact copy or train again"
        ) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise RunFolderError(f"{path}: not a checkpoint of format {CHECKPOINT_FORMAT}")
    return checkpoint


def _load_problem(error: Exception) -> str:
    """What ``torch.load`` found wrong, without its advice: for a damaged file it suggests
    loading with ``weights_only=False`` (running arbitrary code from that file) or blames its
    own internals, neither of which helps here."""
    text = " ".join(str(error).split())
    if not text:
        return type(error).__name__
    if text.startswith("Weights only load failed"):
        return "it holds objects other than tensors and plain data"
    for cut in (". This is an internal", ". If you are seeing", " Re-running"):
        text = text.split(cut)[0]
    return text[:200]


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
    state.skipped_steps = int(checkpoint.get("skipped_steps", 0))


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
    for name, module in (("coarse", coarse), ("fine", fine)):
        if module is not None and not all(bool(p.isfinite().all()) for p in module.parameters()):
            raise RunFolderError(
                f"{path}: the {name} field's parameters are not finite (NaN or inf): the run "
                "diverged; train again, e.g. with a lower optimiser.lr"
            )
    coarse.eval()
    if fine is not None:
        fine.eval()
    return coarse, fine, occupancy, int(checkpoint["step"])
