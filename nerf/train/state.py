"""The training state and one optimisation step: fields, optimiser, generator, schedule.

Reproducibility: the seed fixes the initialisation (the global torch RNG, seeded right before the
fields are built) and every training draw (one ``torch.Generator``: pixels, stratified jitter,
importance samples, random backgrounds). The schedule is a function of the step -- or of elapsed
time with ``train.max_seconds``, which is then the one thing not reproducible bit for bit.

:func:`train_step` is a plain function of a :class:`TrainState` and a
:class:`~nerf.data.RayBatch`, and :func:`next_batch` draws the batch the loop would draw, so
benchmarks drive exactly the trainer's step.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from nerf import distributed
from nerf.config import Config
from nerf.data import Dataset, ImageSet, RayBatch, load_dataset, sample_ray_batch
from nerf.fields.protocol import RadianceField
from nerf.fields.registry import build_field
from nerf.losses import LossTerms, nerf_loss
from nerf.render.image import density_fn, render_batch
from nerf.render.occupancy import OccupancyGrid
from nerf.render.shards import RandomSource, RayShard
from nerf.runtime import set_memory_retention
from nerf.train.optim import discard_gradients, gradients_finite, make_optimizer
from nerf.train.parallel import GradientSync

__all__ = [
    "TrainState",
    "build_fields",
    "create_state",
    "learning_rate",
    "load_training_data",
    "loop_step",
    "next_batch",
    "parameters_finite",
    "ray_source",
    "run_progress",
    "scene_aabb",
    "train_step",
    "trainer_settings",
]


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
        skipped_steps: steps whose loss or gradient was not finite (NaN or inf): no update
            was made (the step still counts towards ``train.max_steps``); kept across resumes.
        bad_streak: such steps in a row up to now (``train.max_bad_steps`` of them stop a run).
        ray_pixels: flat indices of the training pixels whose rays can meet a cell the alpha
            masks did not carve; batches are drawn from these (the others render the background
            exactly and carry no gradient). ``None``: all pixels. Derived from the dataset.
        rank, world_size: this process's place in a data-parallel job (``0, 1``: alone); it
            renders its rows of every global batch (:mod:`nerf.train.parallel`).
        sync: sums the ranks' gradients after each backward pass (``None`` when alone).
    """

    config: Config
    coarse: RadianceField
    fine: RadianceField | None
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    occupancy: OccupancyGrid | None = None
    step: int = 0
    elapsed: float = 0.0
    samples: int = 0
    regularized_vertices: torch.Tensor | None = None
    ray_pixels: torch.Tensor | None = None
    skipped_steps: int = 0
    bad_streak: int = 0
    rank: int = 0
    world_size: int = 1
    sync: GradientSync | None = None

    def fields(self) -> tuple[RadianceField, RadianceField | None]:
        return self.coarse, self.fine

    def parameters(self) -> list[nn.Parameter]:
        params = list(self.coarse.parameters())
        if self.fine is not None:
            params += list(self.fine.parameters())
        return params


def build_fields(config: Config) -> tuple[RadianceField, RadianceField | None]:
    """The coarse network and the fine one (``None`` when the passes share one network or there
    is no fine pass). Both are built right after each other, so the seed fixes both."""
    coarse = build_field(config.field)
    needs_fine = config.field.separate_fine and config.render.n_fine > 0
    return coarse, (build_field(config.field) if needs_fine else None)


def scene_aabb(config: Config) -> list[float]:
    """The scene box ``[x0, y0, z0, x1, y1, z1]``: ``render.scene_aabb``, else the box of the
    field's options (the grid's for a field kind without one)."""
    box = config.render.scene_aabb
    if box is not None:
        return list(box)
    options = getattr(config.field, config.field.kind, None)
    return list(getattr(options, "aabb", None) or config.field.grid.aabb)


def create_state(config: Config, images: ImageSet | None = None) -> TrainState:
    """Fresh fields, optimiser, generator (from ``config.seed``) and occupancy grid.

    With ``images`` that carry masks (``images.valid``), training rays are drawn from the kept
    pixels only (outside a pre-crop warm-up, which draws from the centre crop).

    With ``images`` (the training split) and ``occupancy.grid.mask_carving``, the occupancy grid
    is carved from the images' alpha masks (:meth:`nerf.render.occupancy.OccupancyGrid.carve`); the
    seconds it takes are counted as training time (``state.elapsed``), as they are spent for it.
    """
    torch.manual_seed(config.seed)
    coarse, fine = build_fields(config)
    optimizer = make_optimizer(config.optimiser, coarse, fine)
    # A separate stream for training draws, so that changing the architecture (which consumes the
    # global RNG at initialisation) does not change which pixels are drawn.
    generator = torch.Generator().manual_seed(config.seed + 0x5EED)
    occupancy = None
    if config.occupancy.enabled:
        occupancy = OccupancyGrid(scene_aabb(config), config.occupancy.grid)
    state = TrainState(config, coarse, fine, optimizer, generator, occupancy)
    group = distributed.current()
    if group.distributed:
        state.rank, state.world_size, state.sync = group.rank, group.world_size, GradientSync()
    if occupancy is not None and config.occupancy.grid.mask_carving and images is not None:
        if images.has_alpha:
            started = time.perf_counter()
            occupancy.carve(images.alpha, images.c2w, images.intrinsics)
            informative = occupancy.informative_pixels(
                images.height, images.width, images.c2w, images.intrinsics
            ).reshape(-1)
            if 0 < int(informative.sum()) < informative.numel():
                state.ray_pixels = pixel_indices(informative)
            state.elapsed += time.perf_counter() - started
    if images is not None and images.valid is not None:
        # A capture's masks: draw only the pixels they keep (and, carved, that meet the hull).
        keep = images.valid.reshape(-1).clone()
        if state.ray_pixels is not None:
            hull = torch.zeros_like(keep)
            hull[state.ray_pixels] = True
            keep &= hull
        state.ray_pixels = pixel_indices(keep)
    return state


def pixel_indices(mask: torch.Tensor) -> torch.Tensor:
    """Flat indices ``(n,)`` of the true entries of a pixel mask, int32 where they fit: 100
    views at 800x800 are 64 M pixels, 256 MB of int32 indices at most (int64: twice that, kept
    for the whole run)."""
    indices = mask.reshape(-1).nonzero()[:, 0]
    return indices.int() if mask.numel() < 2**31 else indices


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


def next_batch(
    state: TrainState, images: ImageSet, cameras: torch.Tensor | None = None
) -> RayBatch:
    """The batch the training loop draws at ``state.step``: ``sampling.rays_per_batch`` pixels
    (from the centre crop during ``precrop_steps``, from ``state.ray_pixels`` when the hull was
    carved), from ``state.generator``.

    Args:
        state: the training state (its generator advances).
        images: the training split.
        cameras: ``images.camera_tensor()``, computed once by the caller (else per call).
    """
    sampling = state.config.sampling
    crop = sampling.precrop_fraction if state.step < sampling.precrop_steps else None
    source = ray_source(state)
    return sample_ray_batch(
        images,
        source.n_rays if isinstance(source, RayShard) else sampling.rays_per_batch,
        source,
        crop_fraction=crop,
        cameras=images.camera_tensor() if cameras is None else cameras,
        pixels=state.ray_pixels,
        jitter=sampling.pixel_jitter,
    )


def ray_source(state: TrainState) -> RandomSource:
    """Where the per-ray random numbers of a step come from: the training generator, or in a
    data-parallel job this rank's rows of the global batch drawn from it
    (:class:`~nerf.render.shards.RayShard`)."""
    if state.world_size == 1:
        return state.generator
    total = state.config.sampling.rays_per_batch
    return RayShard.of_rank(state.generator, total, state.rank, state.world_size)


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
            density_fn(state.coarse, config.train.bf16), state.step, generator=state.generator
        )
        state.regularized_vertices = None
    progress = run_progress(config, state.step, state.elapsed)
    if state.coarse.maybe_upsample(state.step, progress=progress):
        # The grids changed shape: a new optimiser (moments restart, as in DVGO).
        state.optimizer = make_optimizer(config.optimiser, state.coarse, state.fine)
        state.regularized_vertices = None
    if (
        state.occupancy is not None
        and state.coarse.regularized
        and state.regularized_vertices is None
    ):
        state.regularized_vertices = state.coarse.vertices_where(state.occupancy.is_occupied)
    for group in state.optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    output = render_batch(
        state.coarse,
        state.fine,
        batch.rays,
        config.render,
        bf16=config.train.bf16,
        occupancy=state.occupancy,
        marching=config.occupancy,
        generator=ray_source(state),
    )
    if state.occupancy is not None:
        state.samples += len(output.samples)
    else:
        state.samples += len(batch.rays) * (config.render.n_coarse + config.render.n_fine)
    target = batch.target(output.background)
    terms = nerf_loss(
        output, target, kind=config.train.loss, coarse_weight=config.train.coarse_loss_weight
    )
    baseline = floor_mse(target.detach(), output.background)
    total = terms.total
    if state.sync is not None:
        # This rank's share of the global mean; the regularisers are summed W times.
        share = len(batch.rays) / state.config.sampling.rays_per_batch
        terms = LossTerms(*(t * share for t in (*_values(terms), baseline)))
        baseline, total = terms.baseline_mse, terms.total
    if state.coarse.regularized:
        regularization = state.coarse.regularization(state.regularized_vertices)
        total = total + regularization / state.world_size
    total.backward()
    state.step += 1
    if state.sync is not None:
        terms = state.sync.reduce(state.parameters(), terms)
        baseline, total = terms.baseline_mse, terms.total
    if not gradients_finite(total, state.parameters()):
        # A NaN or inf would poison every parameter it reaches through Adam: no update.
        discard_gradients(state.optimizer)
        state.skipped_steps += 1
        state.bad_streak += 1
    else:
        if config.optimiser.grad_clip is not None:
            nn.utils.clip_grad_norm_(state.parameters(), config.optimiser.grad_clip)
        state.optimizer.step()
        state.optimizer.zero_grad(set_to_none=True)
        state.bad_streak = 0
    return LossTerms(
        terms.total.detach(),
        terms.fine.detach(),
        terms.coarse.detach(),
        terms.mse_fine,
        baseline,
    )


def _values(terms: LossTerms) -> tuple[torch.Tensor, ...]:
    return terms.total, terms.fine, terms.coarse, terms.mse_fine


def parameters_finite(state: TrainState) -> bool:
    """Whether every parameter of the fields is finite (checked before each checkpoint)."""
    return all(bool(p.detach().isfinite().all()) for p in state.parameters())


def floor_mse(target: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """The error a model that learned nothing reaches on a batch: the better of the batch's best
    constant colour (its per-channel variance) and the empty scene (the background itself)."""
    constant = target.var(dim=0, correction=0).mean()
    empty = (target - background.to(target.dtype)).square().mean()
    return torch.minimum(constant, empty)


def loop_step(
    state: TrainState, images: ImageSet, cameras: torch.Tensor | None = None
) -> tuple[LossTerms, float]:
    """One iteration of the training loop at ``state.step`` and ``state.elapsed``: the progress,
    :func:`next_batch`, the scheduled learning rate, :func:`train_step`.

    Returns:
        The step's detached losses and its learning rate.
    """
    progress = run_progress(state.config, state.step, state.elapsed)
    batch = next_batch(state, images, cameras)
    lr = learning_rate(state.config, state.step, progress)
    return train_step(state, batch, lr), lr


def load_training_data(
    config: Config, *, validation: bool = True, progress: bool = False
) -> Dataset:
    """The dataset a run trains on: the training split and, with ``validation``, the validation
    split (else the test split when that is missing, else none); ``progress``: a progress bar
    while the images load."""
    data = config.data
    return load_dataset(
        data.path,
        train_split=data.train_split,
        val_split=data.val_split if validation else None,
        fallback_val_split=data.test_split if validation else None,
        downscale=data.downscale,
        max_memory_gb=data.max_memory_gb,
        split_every=data.split_every,
        progress=progress,
    )


@contextlib.contextmanager
def trainer_settings(config: Config) -> Iterator[None]:
    """The process settings a run trains under -- ``train.threads``, memory retention,
    deterministic algorithms (warn-only) -- restored on exit (memory retention stays: see
    :func:`nerf.runtime.set_memory_retention`)."""
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        if config.train.threads is not None:
            torch.set_num_threads(config.train.threads)
        set_memory_retention(config.train.retain_memory)
        torch.use_deterministic_algorithms(config.train.deterministic, warn_only=True)
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
