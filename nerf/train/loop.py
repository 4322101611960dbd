"""The training loop: ``nerf-train``'s driver around :func:`nerf.train.state.train_step`.

:func:`train` checks everything that can fail on bad input before it touches the run folder,
then steps until the step or time budget ends, logging, validating and checkpointing on the way
(:mod:`nerf.train.run` holds the run folder's files). A resumed run restores the step, the
optimiser and the generator, so it continues exactly where the checkpoint was taken.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from nerf import distributed
from nerf.config import Config, config_to_dict, resolve_config, save_config
from nerf.data import Dataset, ImageSet
from nerf.errors import ConfigError, RunAborted, RunFolderError, UserError
from nerf.io.images import write_image
from nerf.io.visualize import apply_colormap, finite_for_display, image_grid
from nerf.losses import LossTerms
from nerf.metrics import mse_to_psnr
from nerf.render.dense import background_color
from nerf.render.image import render_image
from nerf.runtime import environment_info
from nerf.train.budget import check_training_memory
from nerf.train.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from nerf.train.ranks import (
    STOP_GRACE_S,
    agree_clock,
    check_same_config,
    create_replica,
    follow,
    silent,
)
from nerf.train.run import (
    MetricsLog,
    RunLock,
    StopRequest,
    check_run_folder_path,
    clear_partial_run,
    config_differences,
    dataset_summary,
    format_eta,
    plot_curves,
    prepare_run_folder,
    remove_stale_temporaries,
    truncate_metrics,
    write_run_info,
)
from nerf.train.state import (
    TrainState,
    load_training_data,
    loop_step,
    parameters_finite,
    run_progress,
    trainer_settings,
)

__all__ = ["TrainResult", "train"]


@dataclass
class TrainResult:
    """How a call to :func:`train` ended.

    Attributes:
        run_dir: the run folder.
        status: ``finished``, ``interrupted`` (Ctrl-C; a checkpoint was saved) or ``diverged``
            (``train.max_bad_steps`` non-finite steps in a row, or non-finite parameters: no
            checkpoint was written, the last finite one is kept).
        step: steps done.
        elapsed: training seconds.
        train_psnr: PSNR (dB) of the fine pass over the last logging interval.
        val_psnr: mean PSNR of the last validation render (``None`` without validation).
        state: the final training state.
    """

    run_dir: Path
    status: str
    step: int
    elapsed: float
    train_psnr: float | None
    val_psnr: float | None
    state: TrainState


def _validate(
    state: TrainState, images: ImageSet, run_dir: Path, logger: MetricsLog
) -> float | None:
    """Renders the first validation views, saves a grid image, logs and returns the mean PSNR."""
    config = state.config
    n_views = min(config.logging.val_views, len(images))
    if n_views == 0:
        return None
    background = background_color(config.eval.background, 1)[0]
    rows, values = [], []
    for index in range(n_views):
        out = render_image(
            state.coarse,
            state.fine,
            images.rays(index),
            config.render,
            background=config.eval.background,
            chunk=config.eval.chunk,
            bf16=config.train.bf16,
            occupancy=state.occupancy,
            marching=config.occupancy,
        )
        truth = images.image(index, background)
        rgb, _ = finite_for_display(out["rgb"])  # a diverging model's render still gets drawn
        values.append(images.psnr(index, rgb, background))
        error = apply_colormap((rgb - truth).abs().mean(-1), "inferno", vmin=0.0, vmax=0.25)
        depth = apply_colormap(
            finite_for_display(out["depth"])[0],
            "turbo",
            vmin=config.render.near,
            vmax=config.render.far,
        )
        rows += [truth, rgb, error, depth]
    grid = image_grid(rows, ncols=4)
    (run_dir / "val").mkdir(exist_ok=True)
    write_image(run_dir / "val" / f"step_{state.step:07d}.png", grid)
    logger.image("val/grid", grid, state.step)
    mean = sum(values) / len(values)
    logger.log(
        {
            "kind": "val",
            "step": state.step,
            "time": round(state.elapsed, 3),
            "psnr": mean,
            "views": n_views,
        }
    )
    return mean


NOT_LEARNING_AT = 0.25
"""Share of the budget after which (and :data:`NOT_LEARNING_MIN_STEPS` steps) a run whose
training PSNR is not :data:`NOT_LEARNING_MARGIN_DB` above the floor of its own batches (the
better of their best constant colour and the empty scene) is warned about (once)."""
NOT_LEARNING_MIN_STEPS = 20
NOT_LEARNING_MARGIN_DB = 1.0


class LearningCheck:
    """Warns once when, after :data:`NOT_LEARNING_AT` of the budget, the fine pass's PSNR is
    not :data:`NOT_LEARNING_MARGIN_DB` above that of the best constant colour of the same
    batches or of the empty scene (:func:`nerf.train.state.floor_mse`): a model that learned
    nothing, or only a constant -- typically a learning rate far too high."""

    def __init__(self, config: Config, state: TrainState, echo: Callable[[str], None]) -> None:
        self.config = config
        self.echo = echo
        self.warnings: list[str] = []
        self.done = run_progress(config, state.step, state.elapsed) >= NOT_LEARNING_AT

    def observe(self, step: int, progress: float, mse: float, baseline_mse: float) -> None:
        if self.done or progress < NOT_LEARNING_AT or step < NOT_LEARNING_MIN_STEPS:
            return
        self.done = True
        psnr, floor = float(mse_to_psnr(mse)), float(mse_to_psnr(baseline_mse))
        if psnr < floor + NOT_LEARNING_MARGIN_DB:
            message = (
                f"not learning: after {NOT_LEARNING_AT:.0%} of the budget the training PSNR "
                f"({psnr:.2f} dB) is within {NOT_LEARNING_MARGIN_DB:g} dB of the best constant "
                f"colour or the empty scene on the same batches ({floor:.2f} dB); is optimiser.lr="
                f"{self.config.optimiser.lr:g} too high?"
            )
            self.warnings.append(message)
            self.echo(f"warning: {message}")


def train(
    config: Config,
    run_dir: str | os.PathLike,
    *,
    resume: bool = False,
    on_step: Callable[[TrainState, LossTerms], None] | None = None,
    echo: Callable[[str], None] | None = None,
) -> TrainResult:
    """Trains a run into ``run_dir`` (or resumes it).

    Everything that can fail on bad input -- the dataset, the run folder, the checkpoint to
    resume -- is checked before the folder is touched, so an error leaves an existing run as it
    was. Ctrl-C (SIGINT) finishes the current step, writes a checkpoint and returns with status
    ``interrupted``.

    Args:
        config: the run's config (dataset bounds are resolved into it, see
            :func:`resolve_config`).
        run_dir: the run folder (created if needed).
        resume: continue from ``run_dir/checkpoint.pt``.
        on_step: called after every step with the state and the step's detached losses.
        echo: prints one-line messages (default: to stderr).

    Raises:
        nerf.errors.UserError: bad input (config, dataset, images, run folder).
    """
    run_dir = Path(run_dir)
    group = distributed.current()
    echo = echo or (lambda message: print(message, file=sys.stderr))
    if not group.is_main:
        echo = silent  # rank 0 speaks for the job

    def setup() -> tuple[Dataset, Config]:
        if config.logging.tensorboard:
            if importlib.util.find_spec("tensorboard") is None:
                raise ConfigError(
                    "logging.tensorboard=true needs the tensorboard package (pip install "
                    "tensorboard)"
                )
        check_training_memory(config)
        if group.is_main:
            check_run_folder_path(run_dir)
        progress = config.logging.progress_bar and group.is_main
        dataset = load_training_data(config, progress=progress)
        return dataset, resolve_config(config, dataset)

    dataset, config = distributed.agree(setup, "loading the dataset")
    check_same_config(config)
    if not group.is_main:
        status, state = follow(config, dataset, run_dir, on_step)
        return TrainResult(run_dir, status, state.step, state.elapsed, None, None, state)
    created = not run_dir.exists()
    try:
        with contextlib.ExitStack() as folder:

            def open_folder() -> tuple[bool, dict | None]:
                try:
                    run_dir.mkdir(parents=True, exist_ok=True)
                except OSError as error:
                    raise RunFolderError(
                        f"{run_dir}: cannot create the run folder ({error.strerror})"
                    ) from None
                folder.enter_context(RunLock(run_dir))
                resuming = prepare_run_folder(run_dir, resume, echo)
                return resuming, load_checkpoint(run_dir / CHECKPOINT_NAME) if resuming else None

            resume, checkpoint = distributed.agree(open_folder, "opening the run folder")
            distributed.broadcast_object(checkpoint, "sending the checkpoint")
            with trainer_settings(config):
                if checkpoint is not None:
                    differences = config_differences(checkpoint["config"], config_to_dict(config))
                    if differences:
                        echo(f"resuming with a changed config: {', '.join(differences)}")
                    made_on = int(checkpoint.get("world_size", 1))
                    if made_on != group.world_size:
                        echo(
                            f"resuming a run trained on {made_on} process(es) on "
                            f"{group.world_size}: the global batch stays sampling.rays_per_batch, "
                            "so it continues as it would have (up to the order of floating-point "
                            "sums)"
                        )
                state = create_replica(config, dataset, checkpoint, run_dir)
                # From here on the folder is this run's: leftovers of killed writers go.
                remove_stale_temporaries(run_dir)
                if checkpoint is not None:
                    truncate_metrics(run_dir / "metrics.jsonl", state.step)
                else:
                    clear_partial_run(run_dir)
                try:
                    save_config(config, run_dir / "config.yaml")
                    return _loop(state, dataset, run_dir, on_step, echo)
                except OSError as error:
                    raise RunAborted(_io_failure(error, run_dir, state)) from None
    except UserError:
        if created and run_dir.is_dir() and not any(run_dir.iterdir()):
            run_dir.rmdir()  # a folder this call made for nothing
        raise


def _io_failure(error: OSError, run_dir: Path, state: TrainState) -> str:
    """The one line of an output that could not be written part-way through a run."""
    what = error.strerror or str(error) or type(error).__name__
    where = f"{error.filename}: " if error.filename else ""
    kept = (
        f"the last checkpoint is intact: fix that and continue with nerf-train {run_dir} --resume"
        if (run_dir / CHECKPOINT_NAME).exists()
        else "no checkpoint was written yet: fix that and start the run again"
    )
    return f"{where}{' '.join(what.split())} (at step {state.step}); {kept}"


def _loop(
    state: TrainState,
    dataset: Dataset,
    run_dir: Path,
    on_step: Callable[[TrainState, LossTerms], None] | None,
    echo: Callable[[str], None],
) -> TrainResult:
    config = state.config
    log_cfg = config.logging
    images = dataset.train
    cameras = images.camera_tensor()
    info = {
        "status": "running",
        "seed": config.seed,
        **distributed.current().describe(),
        "environment": environment_info(),
        "dataset": dataset_summary(dataset),
        "started_at_step": state.step,
    }
    write_run_info(run_dir, info)
    logger = MetricsLog(run_dir, log_cfg.tensorboard)

    bar = None
    if log_cfg.progress_bar:
        from tqdm import tqdm

        bar = tqdm(
            total=1000,
            desc="train",
            unit="‰",
            bar_format="{l_bar}{bar}| {postfix}",
            dynamic_ncols=True,
            file=sys.stderr,
        )
        bar.update(round(1000 * run_progress(config, state.step, state.elapsed)))

    loss_sum = torch.zeros(())
    mse_sum = torch.zeros(())
    baseline_sum = torch.zeros(())
    interval_steps = interval_good = 0
    learning = LearningCheck(config, state, echo if bar is None else bar.write)
    interval_start = time.perf_counter()
    last_checkpoint = time.perf_counter()
    train_psnr = val_psnr = None
    status = "finished"
    speed = {"steps_per_second": None, "rays_per_second": None}
    clock_origin = time.perf_counter() - state.elapsed
    n_rays = config.sampling.rays_per_batch

    try:
        grace = STOP_GRACE_S if state.sync is not None else 0.0
        stopping = False
        with StopRequest(echo if bar is None else bar.write, grace_seconds=grace) as stop:
            while True:
                progress = run_progress(config, state.step, state.elapsed)
                if progress >= 1.0:
                    break
                if stop.requested if state.sync is None else stopping:
                    status = "interrupted"
                    break
                terms, lr = loop_step(state, images, cameras)
                stopping = agree_clock(state, time.perf_counter() - clock_origin, stop.requested)
                interval_steps += 1
                if state.bad_streak:
                    if state.bad_streak == 1 or state.bad_streak == config.train.max_bad_steps:
                        (echo if bar is None else bar.write)(
                            f"step {state.step}: non-finite loss or gradient, step skipped "
                            f"({state.bad_streak} in a row, {state.skipped_steps} in all)"
                        )
                    if state.bad_streak >= config.train.max_bad_steps:
                        status = "diverged"
                        break
                else:
                    loss_sum += terms.total
                    mse_sum += terms.mse_fine
                    baseline_sum += terms.baseline_mse
                    interval_good += 1
                if on_step is not None:
                    on_step(state, terms)

                done = run_progress(config, state.step, state.elapsed) >= 1.0
                if state.step % log_cfg.every_steps == 0 or done:
                    now = time.perf_counter()
                    seconds = max(now - interval_start, 1e-9)
                    good = max(interval_good, 1)
                    loss = loss_sum.item() / good if interval_good else math.nan
                    if interval_good:
                        train_psnr = float(mse_to_psnr(mse_sum.item() / good))
                        learning.observe(
                            state.step,
                            run_progress(config, state.step, state.elapsed),
                            mse_sum.item() / good,
                            baseline_sum.item() / good,
                        )
                    steps_per_second = interval_steps / seconds
                    speed = {
                        "steps_per_second": steps_per_second,
                        "rays_per_second": steps_per_second * n_rays,
                    }
                    record = {
                        "kind": "train",
                        "step": state.step,
                        "time": round(state.elapsed, 3),
                        "loss": loss if interval_good else None,
                        "psnr": train_psnr if interval_good else None,
                        "lr": lr,
                        "skipped_steps": state.skipped_steps,
                        **speed,
                    }
                    logger.log(record)
                    if bar is not None:
                        remaining = math.inf
                        if config.train.max_steps is not None:
                            remaining = (config.train.max_steps - state.step) / steps_per_second
                        if config.train.max_seconds is not None:
                            remaining = min(remaining, config.train.max_seconds - state.elapsed)
                        p = run_progress(config, state.step, state.elapsed)
                        bar.update(max(0, round(1000 * p) - bar.n))
                        bar.set_postfix_str(
                            f"step {state.step} loss {loss:.4f} psnr {train_psnr:.2f} "
                            f"{speed['rays_per_second']:.0f} rays/s eta {format_eta(remaining)}",
                            refresh=True,
                        )
                    loss_sum.zero_()
                    mse_sum.zero_()
                    baseline_sum.zero_()
                    interval_steps = interval_good = 0
                    interval_start = time.perf_counter()

                if (
                    dataset.val is not None
                    and log_cfg.val_every_steps
                    and state.step % log_cfg.val_every_steps == 0
                    and not done
                ):
                    started = time.perf_counter()
                    val_psnr = _validate(state, dataset.val, run_dir, logger)
                    interval_start += time.perf_counter() - started  # not in rays/s
                periodic = (
                    log_cfg.checkpoint_every_steps
                    and state.step % log_cfg.checkpoint_every_steps == 0
                ) or time.perf_counter() - last_checkpoint > log_cfg.checkpoint_every_seconds
                if periodic and not done and parameters_finite(state):
                    started = time.perf_counter()
                    save_checkpoint(state, run_dir / CHECKPOINT_NAME)
                    last_checkpoint = time.perf_counter()
                    interval_start += last_checkpoint - started
    finally:
        if bar is not None:
            bar.close()

    if status != "diverged" and not parameters_finite(state):
        status = "diverged"  # an update overflowed: never write such a state
    if status != "diverged":
        save_checkpoint(state, run_dir / CHECKPOINT_NAME)
    if status == "finished" and dataset.val is not None:
        val_psnr = _validate(state, dataset.val, run_dir, logger)
    logger.close()
    plot_curves(run_dir)
    info.update(
        status=status,
        step=state.step,
        elapsed_seconds=round(state.elapsed, 3),
        train_psnr=train_psnr,
        val_psnr=val_psnr,
        skipped_steps=state.skipped_steps,
        gradient_bytes_per_step=None if state.sync is None else state.sync.bytes_per_step,
        warnings=learning.warnings,
        **speed,
    )
    write_run_info(run_dir, info)
    if status == "interrupted":
        echo(f"interrupted at step {state.step}; checkpoint saved to {run_dir / CHECKPOINT_NAME}")
    return TrainResult(run_dir, status, state.step, state.elapsed, train_psnr, val_psnr, state)
