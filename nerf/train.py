"""The training loop: coarse + fine fields, Adam with an exponential decay, checkpoints, logs.

A run folder holds everything a run produced::

    RUN/config.yaml      the resolved config (``nerf-train RUN/config.yaml`` re-runs it)
    RUN/run.json         seed, versions, threads, dataset summary, status, speed, final metrics
    RUN/metrics.jsonl    one JSON object per log line: {"kind": "train" | "val", "step", ...}
    RUN/checkpoint.pt    fields, optimiser, step, elapsed time and RNG states (atomic)
    RUN/val/step_*.png   validation renders: ground truth | prediction | error | depth
    RUN/curves.png       loss, PSNR and learning rate against steps
    RUN/tensorboard/     event files, with ``logging.tensorboard: true``

Reproducibility: the seed fixes the initialisation (the global torch RNG, seeded right before the
fields are built) and every training draw (one ``torch.Generator``: pixels, stratified jitter,
importance samples, random backgrounds). The schedule is a function of the step -- or of elapsed
time with ``train.max_seconds``, which is then the one thing not reproducible bit for bit.
Validation renders are deterministic and draw nothing. A resumed run restores the step, the
optimiser and the generator, so it continues exactly where the checkpoint was taken.

The step itself, :func:`train_step`, is a plain function of a :class:`TrainState` and a
:class:`~nerf.data.RayBatch`, so that benchmarks can call it alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import math
import os
import platform
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .cameras import Rays
from .config import Config, ConfigError, config_to_dict, save_config
from .data import Dataset, ImageSet, RayBatch, load_dataset, sample_ray_batch
from .io import atomic_write_text
from .losses import LossTerms, nerf_loss
from .metrics import mse_to_psnr, psnr
from .models import build_fields
from .occupancy import OccupancyGrid, render_rays_occupancy
from .optim import RowSparseAdam, is_row_sparse
from .render import RenderOptions, background_color, render_rays, render_rays_chunked
from .runtime import set_memory_retention

__all__ = [
    "CHECKPOINT_NAME",
    "RunFolderError",
    "TrainResult",
    "TrainState",
    "create_state",
    "environment_info",
    "learning_rate",
    "load_checkpoint",
    "load_trained",
    "render_image",
    "resolve_config",
    "restore_state",
    "run_progress",
    "save_checkpoint",
    "train",
    "train_step",
]

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = 1


class RunFolderError(ValueError):
    """A run folder cannot be used as asked (occupied, nothing to resume, bad checkpoint)."""


# --------------------------------------------------------------------------------------------
# State, schedule and the step
# --------------------------------------------------------------------------------------------


@dataclass
class TrainState:
    """Everything that changes during training.

    Attributes:
        config: the resolved config.
        coarse: the coarse field (the only one when ``fine`` is ``None``).
        fine: the fine field, or ``None`` when both passes use ``coarse``.
        optimizer: Adam over the parameters of both.
        generator: the source of every training draw.
        occupancy: the occupancy grid when ``occupancy.enabled`` (empty-space skipping).
        step: optimisation steps done.
        elapsed: seconds of training so far (across resumes).
        samples: field samples evaluated with gradients so far in this process (a throughput
            statistic; not saved in checkpoints).
        regularized_vertices: with an occupancy grid and a grid field, the field's vertices in
            occupied cells, where its total variation is computed (derived; recomputed after
            every occupancy update and upsampling, not saved).
        ray_pixels: flat indices of the training pixels whose rays can meet a cell the alpha
            masks did not carve; batches are drawn from these (the others render the background
            exactly and carry no gradient). ``None``: all pixels. Derived from the dataset.
    """

    config: Config
    coarse: nn.Module
    fine: nn.Module | None
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    occupancy: OccupancyGrid | None = None
    step: int = 0
    elapsed: float = 0.0
    samples: int = 0
    regularized_vertices: torch.Tensor | None = None
    ray_pixels: torch.Tensor | None = None

    def fields(self) -> tuple[nn.Module, nn.Module | None]:
        return self.coarse, self.fine

    def parameters(self) -> list[nn.Parameter]:
        params = list(self.coarse.parameters())
        if self.fine is not None:
            params += list(self.fine.parameters())
        return params


def _make_optimizer(
    config: Config, coarse: nn.Module, fine: nn.Module | None
) -> torch.optim.Optimizer:
    """Adam over both fields. A field with ``param_groups()`` (the grid field) brings its own
    learning rates; each group keeps ``lr_scale``, its rate relative to ``optimiser.lr``, so
    the schedule scales every group alike."""
    opt = config.optimiser
    groups = []
    for module in (coarse, fine):
        if module is None:
            continue
        if hasattr(module, "param_groups"):
            for group in module.param_groups():
                groups.append({**group, "lr_scale": group["lr"] / opt.lr})
        else:
            groups.append({"params": list(module.parameters()), "lr": opt.lr, "lr_scale": 1.0})
    if any(is_row_sparse(p) for group in groups for p in group["params"]):
        # Voxel-grid tables: update only the rows a step touched (nerf.optim).
        return RowSparseAdam(
            groups, lr=opt.lr, betas=tuple(opt.betas), eps=opt.eps, weight_decay=opt.weight_decay
        )
    return torch.optim.Adam(
        groups,
        lr=opt.lr,
        betas=tuple(opt.betas),
        eps=opt.eps,
        weight_decay=opt.weight_decay,
        fused=opt.fused,
    )


def _scene_aabb(config: Config) -> list[float]:
    box = config.render.scene_aabb
    return list(box) if box is not None else list(config.field.grid.aabb)


def create_state(config: Config, images: ImageSet | None = None) -> TrainState:
    """Fresh fields, optimiser, generator (from ``config.seed``) and occupancy grid.

    With ``images`` (the training split) and ``occupancy.grid.mask_carving``, the occupancy grid
    is carved from the images' alpha masks (:meth:`nerf.occupancy.OccupancyGrid.carve`); the
    seconds it takes are counted as training time (``state.elapsed``), as they are spent for it.
    """
    torch.manual_seed(config.seed)
    coarse, fine = build_fields(config)
    optimizer = _make_optimizer(config, coarse, fine)
    # A separate stream for training draws, so that changing the architecture (which consumes the
    # global RNG at initialisation) does not change which pixels are drawn.
    generator = torch.Generator().manual_seed(config.seed + 0x5EED)
    occupancy = None
    if config.occupancy.enabled:
        occupancy = OccupancyGrid(_scene_aabb(config), config.occupancy.grid)
    state = TrainState(config, coarse, fine, optimizer, generator, occupancy)
    if occupancy is not None and config.occupancy.grid.mask_carving and images is not None:
        if images.has_alpha:
            started = time.perf_counter()
            occupancy.carve(images.alpha, images.c2w, images.intrinsics)
            informative = occupancy.informative_pixels(
                images.height, images.width, images.c2w, images.intrinsics
            ).reshape(-1)
            if 0 < int(informative.sum()) < informative.numel():
                state.ray_pixels = informative.nonzero()[:, 0]
            state.elapsed += time.perf_counter() - started
    return state


def run_progress(config: Config, step: int, elapsed: float) -> float:
    """Progress ``p`` in ``[0, 1]``: the larger of ``step / max_steps`` and
    ``elapsed / max_seconds`` (each only when that limit is set). Training stops at ``p = 1``."""
    train = config.train
    p = 0.0
    if train.max_steps is not None:
        p = max(p, 1.0 if train.max_steps == 0 else step / train.max_steps)
    if train.max_seconds is not None:
        p = max(p, elapsed / train.max_seconds)
    return min(p, 1.0)


def learning_rate(config: Config, step: int, progress: float) -> float:
    """``lr (lr_final / lr)^p`` (or ``lr``), times ``step / warmup_steps`` during warm-up."""
    lr = config.optimiser.lr
    schedule = config.schedule
    if schedule.kind == "exponential":
        lr = lr * (schedule.lr_final / lr) ** progress
    if schedule.warmup_steps and step < schedule.warmup_steps:
        lr *= (step + 1) / schedule.warmup_steps
    return lr


def _autocast(enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=torch.bfloat16)


def _density_fn(field: nn.Module, bf16: bool) -> Callable[[torch.Tensor], torch.Tensor]:
    def density(positions: torch.Tensor) -> torch.Tensor:
        with _autocast(bf16):
            return field.density(positions).float()

    return density


def _render_occupancy(
    field: nn.Module,
    rays: Rays,
    grid: OccupancyGrid,
    config: Config,
    *,
    background,
    generator: torch.Generator | None,
):
    """Packed rendering through the occupied cells (``occupancy.enabled``)."""
    options = config.occupancy
    deferred = options.deferred_color and hasattr(field, "color")
    bf16 = config.train.bf16
    return render_rays_occupancy(
        field,
        rays,
        grid,
        config.render.near,
        config.render.far,
        density_fn=_density_fn(field, bf16),
        color_fn=field.color if deferred else None,
        weight_threshold=options.weight_threshold,
        background=background,
        generator=generator,
        autocast=(lambda: _autocast(True)) if bf16 else None,
    )


def train_step(state: TrainState, batch: RayBatch, lr: float) -> LossTerms:
    """One optimisation step on a batch; advances ``state.step``.

    Renders the batch with stratified coarse and hierarchical fine sampling (randomness from
    ``state.generator``), composites the ground truth over the background the renderer drew
    (``RenderOutput.background``), and takes an Adam step on ``L_fine + w_c L_coarse``.

    Args:
        state: the training state (modified).
        batch: the rays and their ground truth.
        lr: learning rate of this step.

    Returns:
        The detached :class:`~nerf.losses.LossTerms` (no host synchronisation happens here).
    """
    config = state.config
    if state.occupancy is not None and state.occupancy.should_update(state.step):
        state.occupancy.update(
            _density_fn(state.coarse, config.train.bf16), state.step, generator=state.generator
        )
        state.regularized_vertices = None
    progress = run_progress(config, state.step, state.elapsed)
    if hasattr(state.coarse, "maybe_upsample") and state.coarse.maybe_upsample(
        state.step, progress=progress
    ):
        # The grids changed shape: a new optimiser (moments restart, as in DVGO).
        state.optimizer = _make_optimizer(config, state.coarse, state.fine)
        state.regularized_vertices = None
    if (
        state.occupancy is not None
        and getattr(state.coarse, "regularized", False)
        and state.regularized_vertices is None
    ):
        state.regularized_vertices = state.coarse.vertices_where(state.occupancy.is_occupied)
    for group in state.optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    if state.occupancy is not None:
        output = _render_occupancy(
            state.coarse,
            batch.rays,
            state.occupancy,
            config,
            background=config.render.background,
            generator=state.generator,
        )
        state.samples += len(output.samples)
    else:
        state.samples += len(batch.rays) * (config.render.n_coarse + config.render.n_fine)
        with _autocast(config.train.bf16):
            output = render_rays(
                state.coarse,
                batch.rays,
                config.render,
                fine_field_fn=state.fine,
                generator=state.generator,
            )
    target = batch.target(output.background)
    terms = nerf_loss(
        output, target, kind=config.train.loss, coarse_weight=config.train.coarse_loss_weight
    )
    total = terms.total
    if getattr(state.coarse, "regularized", False):
        total = total + state.coarse.regularization(state.regularized_vertices)
    total.backward()
    if config.optimiser.grad_clip is not None:
        nn.utils.clip_grad_norm_(state.parameters(), config.optimiser.grad_clip)
    state.optimizer.step()
    state.optimizer.zero_grad(set_to_none=True)
    state.step += 1
    return LossTerms(
        terms.total.detach(), terms.fine.detach(), terms.coarse.detach(), terms.mse_fine
    )


# --------------------------------------------------------------------------------------------
# Rendering whole images (validation; evaluation reuses it)
# --------------------------------------------------------------------------------------------


@torch.inference_mode()
def render_image(
    coarse: nn.Module,
    fine: nn.Module | None,
    rays: Rays,
    options: RenderOptions,
    *,
    background: str | list[float] = "white",
    chunk: int = 8192,
    bf16: bool = False,
    occupancy: OccupancyGrid | None = None,
    config: Config | None = None,
) -> dict[str, torch.Tensor]:
    """Deterministic render (interval midpoints, no jitter) of rays of any shape ``(...)``.

    With an ``occupancy`` grid (and the run's ``config``) rays are marched through it with the
    packed renderer, as in training.

    Returns:
        ``{"rgb": (..., 3) in [0, 1], "depth": (...), "opacity": (...)}``.
    """
    options = dataclasses.replace(options, perturb=False)
    bg = background_color(background, 1)[0]

    def render(batch: Rays):
        if occupancy is not None:
            if config is None:
                raise ValueError("render_image with an occupancy grid needs the run's config")
            return _render_occupancy(
                coarse, batch, occupancy, config, background=bg, generator=None
            )
        with _autocast(bf16):
            return render_rays(coarse, batch, options, fine_field_fn=fine, background=bg)

    out = render_rays_chunked(render, rays, chunk)
    out["rgb"] = out["rgb"].clamp(0.0, 1.0)
    return out


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def environment_info() -> dict[str, Any]:
    """Versions and machine facts recorded with every run."""
    from . import __version__

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "nerf": __version__,
        "torch": str(torch.__version__),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
    }


def _atomic_save(obj: Any, path: Path) -> None:
    temp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(temp, "wb") as handle:
            torch.save(obj, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)


def save_checkpoint(state: TrainState, path: str | os.PathLike) -> None:
    """Writes fields, optimiser, step, elapsed time and RNG states atomically (temp + rename)."""
    _atomic_save(
        {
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
        },
        Path(path),
    )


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
        state.optimizer = _make_optimizer(state.config, state.coarse, state.fine)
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


def load_fields(
    run_dir: str | os.PathLike, config: Config
) -> tuple[nn.Module, nn.Module | None, int]:
    """The trained fields of a run folder and the step they were saved at."""
    coarse, fine, _, step = load_trained(run_dir, config)
    return coarse, fine, step


def load_trained(
    run_dir: str | os.PathLike, config: Config
) -> tuple[nn.Module, nn.Module | None, OccupancyGrid | None, int]:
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
            occupancy = OccupancyGrid(_scene_aabb(config), config.occupancy.grid)
            occupancy.load_state_dict(checkpoint["occupancy"])
    except (KeyError, RuntimeError, TypeError) as error:
        message = str(error).splitlines()[0]
        raise RunFolderError(f"{path}: checkpoint does not match config.yaml ({message})") from None
    coarse.eval()
    if fine is not None:
        fine.eval()
    return coarse, fine, occupancy, int(checkpoint["step"])


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def resolve_config(config: Config, dataset: Dataset) -> Config:
    """``config`` with near/far/aabb taken from the dataset json where it has them."""
    if not config.data.bounds_from_dataset:
        return config
    train = dataset.train
    changes: dict[str, Any] = {}
    if train.near is not None:
        changes["near"] = train.near
    if train.far is not None:
        changes["far"] = train.far
    if train.aabb is not None:
        changes["scene_aabb"] = list(train.aabb)
    if not changes:
        return config
    try:
        render = dataclasses.replace(config.render, **changes)
    except ValueError as error:
        raise ConfigError(f"{dataset.root}: bounds from the dataset are invalid: {error}") from None
    field_config = config.field
    if "scene_aabb" in changes:  # the grid field covers the scene box
        grid = dataclasses.replace(field_config.grid, aabb=list(changes["scene_aabb"]))
        field_config = dataclasses.replace(field_config, grid=grid)
    return dataclasses.replace(config, render=render, field=field_config)


@dataclass
class TrainResult:
    """How a call to :func:`train` ended.

    Attributes:
        run_dir: the run folder.
        status: ``finished`` or ``interrupted`` (Ctrl-C; a checkpoint was saved).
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


class _StopRequest:
    """SIGINT sets a flag that the loop checks between steps; a second Ctrl-C aborts at once."""

    def __init__(self, announce: Callable[[str], None]) -> None:
        self.requested = False
        self._announce = announce
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self._announce("Ctrl-C: saving a checkpoint after this step (press again to abort)")

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _prepare_run_folder(run_dir: Path, resume: bool) -> None:
    """Checks, before anything is written, that the folder can take this run."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: exists and is not a folder")
    checkpoint = run_dir / CHECKPOINT_NAME
    if resume:
        if not checkpoint.is_file():
            raise RunFolderError(f"{run_dir}: nothing to resume (no {CHECKPOINT_NAME})")
    elif run_dir.is_dir() and (checkpoint.exists() or (run_dir / "config.yaml").exists()):
        raise RunFolderError(
            f"{run_dir}: already holds a run; pass --resume to continue it, or choose another --out"
        )


def _config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            keys += _config_differences(va, vb, f"{prefix}{key}.")
        elif va != vb:
            keys.append(f"{prefix}{key}")
    return keys


def _truncate_metrics(path: Path, step: int) -> None:
    """Drops log lines written after the checkpoint a run resumes from."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                kept.append(line)
        except json.JSONDecodeError:
            continue  # a line cut short by a crash
    atomic_write_text(path, "".join(line + "\n" for line in kept))


class _Logger:
    """``metrics.jsonl`` lines, optional TensorBoard scalars and images."""

    def __init__(self, run_dir: Path, tensorboard: bool) -> None:
        self.path = run_dir / "metrics.jsonl"
        self._handle = open(self.path, "a", encoding="utf-8")
        self._writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, record: dict[str, Any]) -> None:
        self._handle.write(json.dumps(record) + "\n")
        self._handle.flush()
        if self._writer is not None:
            kind, step = record["kind"], record["step"]
            for key, value in record.items():
                if key not in ("kind", "step") and isinstance(value, int | float):
                    self._writer.add_scalar(f"{kind}/{key}", value, step)

    def image(self, tag: str, image: torch.Tensor, step: int) -> None:
        if self._writer is not None:
            self._writer.add_image(tag, image.clamp(0, 1), step, dataformats="HWC")

    def close(self) -> None:
        self._handle.close()
        if self._writer is not None:
            self._writer.close()


def _validate(state: TrainState, images: ImageSet, run_dir: Path, logger: _Logger) -> float | None:
    """Renders the first validation views, saves a grid image, logs and returns the mean PSNR."""
    from .io import apply_colormap, image_grid, write_image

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
            config=config,
        )
        truth = images.image(index, background)
        values.append(float(psnr(out["rgb"], truth)))
        error = apply_colormap((out["rgb"] - truth).abs().mean(-1), "inferno", vmin=0.0, vmax=0.25)
        depth = apply_colormap(
            out["depth"], "turbo", vmin=config.render.near, vmax=config.render.far
        )
        rows += [truth, out["rgb"], error, depth]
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


def plot_curves(run_dir: str | os.PathLike) -> Path | None:
    """Draws ``metrics.jsonl`` as ``curves.png`` (loss, PSNR, learning rate against steps)."""
    run_dir = Path(run_dir)
    records = []
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return None
    for line in path.read_text(encoding="utf-8").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            records.append(json.loads(line))
    train_rows = [r for r in records if r.get("kind") == "train"]
    val_rows = [r for r in records if r.get("kind") == "val"]
    if not train_rows:
        return None
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in train_rows]
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    axes[0].semilogy(steps, [r["loss"] for r in train_rows])
    axes[0].set(title="loss (fine + coarse)", xlabel="step")
    axes[1].plot(steps, [r["psnr"] for r in train_rows], label="train (fine)")
    if val_rows:
        axes[1].plot(
            [r["step"] for r in val_rows], [r["psnr"] for r in val_rows], "o-", label="validation"
        )
    axes[1].set(title="PSNR (dB)", xlabel="step")
    axes[1].legend()
    axes[2].plot(steps, [r["lr"] for r in train_rows])
    axes[2].set(title="learning rate", xlabel="step", yscale="log")
    for axis in axes:
        axis.grid(alpha=0.3)
    out = run_dir / "curves.png"
    temp = run_dir / f".curves.{uuid.uuid4().hex[:8]}.tmp.png"
    try:
        figure.savefig(temp, dpi=100)
        os.replace(temp, out)
    finally:
        plt.close(figure)
        temp.unlink(missing_ok=True)
    return out


def _format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def _dataset_summary(dataset: Dataset) -> dict[str, Any]:
    train = dataset.train
    return {
        "path": str(dataset.root),
        "train_images": len(train),
        "val_split": None if dataset.val is None else dataset.val.name,
        "val_images": 0 if dataset.val is None else len(dataset.val),
        "width": train.width,
        "height": train.height,
        "has_alpha": train.has_alpha,
    }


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
        ConfigError, nerf.data.DatasetError, nerf.io.ImageReadError, RunFolderError: bad input.
    """
    run_dir = Path(run_dir)
    echo = echo or (lambda message: print(message, file=sys.stderr))
    if config.logging.tensorboard:
        if importlib.util.find_spec("tensorboard") is None:
            raise ConfigError(
                "logging.tensorboard=true needs the tensorboard package (pip install tensorboard)"
            )
    _prepare_run_folder(run_dir, resume)
    data = config.data
    dataset = load_dataset(
        data.path,
        train_split=data.train_split,
        val_split=data.val_split,
        fallback_val_split=data.test_split,
        downscale=data.downscale,
        max_memory_gb=data.max_memory_gb,
    )
    config = resolve_config(config, dataset)
    checkpoint = load_checkpoint(run_dir / CHECKPOINT_NAME) if resume else None

    previous_threads = torch.get_num_threads()
    previous_deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        if config.train.threads is not None:
            torch.set_num_threads(config.train.threads)
        set_memory_retention(config.train.retain_memory)
        torch.use_deterministic_algorithms(config.train.deterministic, warn_only=True)
        state = create_state(config, dataset.train)
        if checkpoint is not None:
            differences = _config_differences(checkpoint["config"], config_to_dict(config))
            if differences:
                echo(f"resuming with a changed config: {', '.join(differences)}")
            restore_state(state, checkpoint, str(run_dir / CHECKPOINT_NAME))
        run_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint is not None:
            _truncate_metrics(run_dir / "metrics.jsonl", state.step)
        save_config(config, run_dir / "config.yaml")
        return _loop(state, dataset, run_dir, on_step, echo)
    finally:
        torch.set_num_threads(previous_threads)
        torch.use_deterministic_algorithms(previous_deterministic)


def _write_run_info(run_dir: Path, info: dict[str, Any]) -> None:
    atomic_write_text(run_dir / "run.json", json.dumps(info, indent=2) + "\n")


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
        "environment": environment_info(),
        "dataset": _dataset_summary(dataset),
        "started_at_step": state.step,
    }
    _write_run_info(run_dir, info)
    logger = _Logger(run_dir, log_cfg.tensorboard)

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
    interval_steps = 0
    interval_start = time.perf_counter()
    last_checkpoint = time.perf_counter()
    train_psnr = val_psnr = None
    status = "finished"
    speed = {"steps_per_second": None, "rays_per_second": None}
    clock_origin = time.perf_counter() - state.elapsed
    n_rays = config.sampling.rays_per_batch

    try:
        with _StopRequest(echo if bar is None else bar.write) as stop:
            while True:
                progress = run_progress(config, state.step, state.elapsed)
                if progress >= 1.0:
                    break
                if stop.requested:
                    status = "interrupted"
                    break
                crop = (
                    config.sampling.precrop_fraction
                    if state.step < config.sampling.precrop_steps
                    else None
                )
                batch = sample_ray_batch(
                    images,
                    n_rays,
                    state.generator,
                    crop_fraction=crop,
                    cameras=cameras,
                    pixels=state.ray_pixels,
                    jitter=config.sampling.pixel_jitter,
                )
                lr = learning_rate(config, state.step, progress)
                terms = train_step(state, batch, lr)
                state.elapsed = time.perf_counter() - clock_origin
                loss_sum += terms.total
                mse_sum += terms.mse_fine
                interval_steps += 1
                if on_step is not None:
                    on_step(state, terms)

                done = run_progress(config, state.step, state.elapsed) >= 1.0
                if state.step % log_cfg.every_steps == 0 or done:
                    now = time.perf_counter()
                    seconds = max(now - interval_start, 1e-9)
                    loss = loss_sum.item() / interval_steps
                    train_psnr = float(mse_to_psnr(mse_sum.item() / interval_steps))
                    steps_per_second = interval_steps / seconds
                    speed = {
                        "steps_per_second": steps_per_second,
                        "rays_per_second": steps_per_second * n_rays,
                    }
                    record = {
                        "kind": "train",
                        "step": state.step,
                        "time": round(state.elapsed, 3),
                        "loss": loss,
                        "psnr": train_psnr,
                        "lr": lr,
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
                            f"{speed['rays_per_second']:.0f} rays/s eta {_format_eta(remaining)}",
                            refresh=True,
                        )
                    loss_sum.zero_()
                    mse_sum.zero_()
                    interval_steps = 0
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
                if periodic and not done:
                    started = time.perf_counter()
                    save_checkpoint(state, run_dir / CHECKPOINT_NAME)
                    last_checkpoint = time.perf_counter()
                    interval_start += last_checkpoint - started
    finally:
        if bar is not None:
            bar.close()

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
        **speed,
    )
    _write_run_info(run_dir, info)
    if status == "interrupted":
        echo(f"interrupted at step {state.step}; checkpoint saved to {run_dir / CHECKPOINT_NAME}")
    return TrainResult(run_dir, status, state.step, state.elapsed, train_psnr, val_psnr, state)
