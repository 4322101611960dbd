"""The ranks of a data-parallel training job: what they agree on, and the loop of ranks > 0.

Every rank builds the same state (same seed, the same checkpoint broadcast by rank 0) and takes
the same steps (:mod:`nerf.train.parallel`). What could still make them differ is agreed here:
the config (compared with rank 0's before anything starts), the clock that drives the schedule
and ``train.max_seconds`` (rank 0's, shared after every step) and a stop request (any rank's
Ctrl-C stops all of them after the same step). Ranks other than 0 run :func:`follow`: the same
steps and collectives as the main loop, without logs, validation or checkpoints.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import torch

from nerf import distributed
from nerf.config import Config, config_to_dict
from nerf.data import Dataset
from nerf.losses import LossTerms
from nerf.train.checkpoint import CHECKPOINT_NAME, restore_state
from nerf.train.run import StopRequest, config_differences
from nerf.train.state import (
    TrainState,
    create_state,
    loop_step,
    parameters_finite,
    run_progress,
    trainer_settings,
)

__all__ = ["STOP_GRACE_S", "agree_clock", "check_same_config", "create_replica", "follow", "silent"]

STOP_GRACE_S = 2.0
"""In a ``torchrun`` job a Ctrl-C reaches every rank twice (the terminal's and the one torchrun
forwards): a second SIGINT this soon after the first is the same request, not an abort."""


def silent(message: str) -> None:
    pass


def create_replica(
    config: Config, dataset: Dataset, checkpoint: dict | None, run_dir: Path
) -> TrainState:
    """The run's state on every rank: fresh from the seed, then the checkpoint's if resuming
    (every rank restores the same checkpoint, so the replicas start equal)."""

    def build() -> TrainState:
        state = create_state(config, dataset.train)
        if checkpoint is not None:
            restore_state(state, checkpoint, str(run_dir / CHECKPOINT_NAME))
        return state

    return distributed.agree(build, "building the fields")


def check_same_config(config: Config) -> None:
    """Every rank of a job must train the same config on the same data (else their replicas
    would silently diverge): compared against rank 0's, the differing keys named."""
    group = distributed.current()
    if not group.distributed:
        return
    mine = {"config": config_to_dict(config)}
    configs = distributed.all_gather_object(mine, "comparing the ranks' configs")
    for rank, other in enumerate(configs):
        differences = config_differences(configs[0]["config"], other["config"])
        if differences:
            raise distributed.RankFailed(
                f"rank {rank}'s config differs from rank 0's ({', '.join(differences)}); every "
                "rank must get the same config and overrides",
                rank,
                "user",
                quiet=not group.is_main,
            )


def agree_clock(state: TrainState, elapsed: float, stop_requested: bool) -> bool:
    """Sets ``state.elapsed`` to rank 0's clock and returns whether any rank was asked to stop
    (one all-reduce of two numbers), so every rank computes the same schedule and stops after
    the same step. Alone: the own clock and request."""
    if state.sync is None:
        state.elapsed = elapsed
        return stop_requested
    shared = torch.tensor(
        [elapsed if state.rank == 0 else 0.0, float(stop_requested)], dtype=torch.float64
    )
    distributed.all_reduce_(shared, "agreeing on the clock")
    state.elapsed = float(shared[0])
    return bool(shared[1] > 0)


def follow(
    config: Config,
    dataset: Dataset,
    run_dir: Path,
    on_step: Callable[[TrainState, LossTerms], None] | None,
) -> tuple[str, TrainState]:
    """The training loop of a rank other than 0: the same steps, stops and collectives as
    :func:`_loop`, and no outputs."""
    distributed.agree(lambda: None, "opening the run folder")
    checkpoint = distributed.broadcast_object(None, "receiving the checkpoint")
    with trainer_settings(config):
        state = create_replica(config, dataset, checkpoint, run_dir)
        images = dataset.train
        cameras = images.camera_tensor()
        clock_origin = time.perf_counter() - state.elapsed
        status, stopping = "finished", False
        with StopRequest(silent, grace_seconds=STOP_GRACE_S) as stop:
            while run_progress(config, state.step, state.elapsed) < 1.0:
                if stopping:
                    status = "interrupted"
                    break
                terms, _ = loop_step(state, images, cameras)
                stopping = agree_clock(state, time.perf_counter() - clock_origin, stop.requested)
                if state.bad_streak >= config.train.max_bad_steps:
                    status = "diverged"
                    break
                if on_step is not None:
                    on_step(state, terms)
    if status != "diverged" and not parameters_finite(state):
        status = "diverged"
    return status, state
