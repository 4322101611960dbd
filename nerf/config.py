"""Typed training configs, loaded strictly from YAML, with ``key.sub=value`` overrides.

A config is a tree of dataclasses, one per component; every field has a docstring (the string
literal under it), which is the reference documentation of the YAML key of the same name::

    seed        the seed of every random draw of a run
    data        DataConfig        where the Blender-layout dataset is and how to load it
    sampling    SamplingConfig    how training rays are drawn from the images
    field       FieldConfig       which radiance field (``kind``) and its options
    render      RenderOptions     samples per ray, near/far, background (nerf.render.dense)
    occupancy   OccupancyConfig   empty-space skipping through an occupancy grid (render.marching)
    optimiser   OptimiserConfig   Adam and gradient clipping
    schedule    ScheduleConfig    the learning-rate curve over the run
    train       TrainLoopConfig   when to stop (steps and/or seconds), losses, bf16, threads
    logging     LoggingConfig     progress bar, metrics, validation images, checkpoints
    eval        EvalConfig        test rendering, background, the orbit video

Loading is strict (:mod:`nerf.schema`, the one loader of configs and scene files): an unknown
key, a wrong type or an invalid value raises :class:`ConfigError`, whose one-line message names the
file (or the command-line override), the dotted key and, for an unknown key, the nearest valid
one. Keys left out take the defaults below. Types follow the annotations: ``int`` accepts integers
only (not ``true``), ``float`` accepts integers, floats and numeric strings (PyYAML reads ``5e-4``
without a dot as a string), finite only; ``bool`` accepts ``true``/``false`` only, ``X | None``
also accepts ``null``.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from nerf import schema
from nerf.errors import ConfigError
from nerf.fields.grid import GridFieldOptions
from nerf.fields.hash import HashFieldOptions
from nerf.fields.kernels.dispatch import upgrade_legacy_kernel_keys
from nerf.fields.mlp import NeRFFieldOptions
from nerf.fields.registry import field_kinds
from nerf.fields.tensorf import TensorfFieldOptions
from nerf.io.atomic import atomic_write_text
from nerf.render.dense import RenderOptions
from nerf.render.marching import OccupancyConfig
from nerf.resources import read_preset_yaml
from nerf.runtime import native_bf16

if TYPE_CHECKING:
    from nerf.data import Dataset

__all__ = [
    "MAX_VIDEO_FRAMES",
    "Config",
    "ConfigError",
    "DataConfig",
    "EvalConfig",
    "FieldConfig",
    "LoggingConfig",
    "OccupancyConfig",
    "OptimiserConfig",
    "SamplingConfig",
    "ScheduleConfig",
    "TrainLoopConfig",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "resolve_config",
    "save_config",
]


# --------------------------------------------------------------------------------------------
# The schema
# --------------------------------------------------------------------------------------------


@dataclass
class DataConfig:
    """The dataset: a folder in the Blender ``transforms_{split}.json`` layout."""

    path: str = "data/blob"
    """Dataset folder holding ``transforms_train.json`` etc.; relative paths are taken from the
    current directory."""
    downscale: float = 1.0
    """Divide the image size by this factor (2 = the paper's ``half_res``); area-averaged, focal
    lengths and principal point scale with the image."""
    train_split: str = "train"
    """Split used for training (``transforms_<name>.json``)."""
    val_split: str = "val"
    """Split rendered during training for validation; if its json is missing the test split is
    used, and if that is missing too, validation is skipped."""
    test_split: str = "test"
    """Default split of ``nerf-eval``."""
    bounds_from_dataset: bool = True
    """Take ``near``/``far`` (and ``aabb``) from the transforms json when it has them, in place of
    ``render.near``/``render.far``/``render.scene_aabb``; the values used go into the run's
    resolved config."""
    max_memory_gb: float = 8.0
    """Refuse to load a dataset whose in-memory images (4 bytes a pixel for 8-bit files at their
    size, 8 for float sources, 16 for downscaled images; ``nerf.data.dataset``) need more than
    this many GiB, or more than the memory available; and refuse, before anything is allocated,
    a run whose fields with their optimiser state plus a training step need more
    (``nerf.train.budget``: 16 bytes a parameter, e.g. ~180 MB for ``fast`` and ``hash``)."""
    split_every: int = 8
    """A nerfstudio ``transforms.json`` without ``train_filenames`` / ``test_filenames`` holds
    out every ``split_every``-th frame (0, 8, 16, ...) for test and validation; the rule used is
    recorded in ``run.json`` (``dataset.notes``)."""

    def __post_init__(self) -> None:
        if not self.downscale > 0:
            raise ValueError(f"downscale must be > 0, got {self.downscale}")
        if not self.max_memory_gb > 0:
            raise ValueError(f"max_memory_gb must be > 0, got {self.max_memory_gb}")
        if self.split_every < 2:
            raise ValueError(f"split_every must be >= 2, got {self.split_every}")


@dataclass
class SamplingConfig:
    """How training rays are drawn: pixels uniformly across all training images."""

    rays_per_batch: int = 1024
    """Rays (pixels) per optimisation step."""
    precrop_steps: int = 0
    """Centre-crop warm-up: for this many first steps, pixels come from the central crop only
    (keeps the network from collapsing to the background on mostly empty images)."""
    precrop_fraction: float = 0.5
    """Side of the warm-up crop as a fraction of the image side."""
    pixel_jitter: bool = False
    """Training rays through a random point of their pixel rather than its centre (the ground
    truth is the pixel's area average); evaluation always uses centres."""

    def __post_init__(self) -> None:
        if self.rays_per_batch < 1:
            raise ValueError(f"rays_per_batch must be >= 1, got {self.rays_per_batch}")
        if self.precrop_steps < 0:
            raise ValueError(f"precrop_steps must be >= 0, got {self.precrop_steps}")
        if not 0 < self.precrop_fraction <= 1:
            raise ValueError(f"precrop_fraction must be in (0, 1], got {self.precrop_fraction}")


@dataclass
class FieldConfig:
    """The radiance field(s). ``kind`` picks a builder from ``nerf.fields.registry``; each kind
    reads its own options section (``mlp`` for ``kind: mlp``). The ``aabb`` of the grid, hash and
    tensorf sections is replaced by the dataset's scene box when the dataset has one. Memory
    with the optimiser: 16 bytes a parameter (``nerf.train.budget``)."""

    kind: str = "mlp"
    """Registered field kind (``nerf.fields.registry.field_kinds()``); ``mlp`` is the NeRF MLP."""
    separate_fine: bool = True
    """Train a second network for the fine pass (the paper); ``false`` shares one network."""
    mlp: NeRFFieldOptions = field(default_factory=NeRFFieldOptions)
    """Options of the NeRF MLP (``nerf.fields.mlp.NeRFFieldOptions``)."""
    grid: GridFieldOptions = field(default_factory=GridFieldOptions)
    """Options of the voxel-grid field for ``kind: grid`` (``nerf.fields.grid.GridFieldOptions``)."""
    hash: HashFieldOptions = field(default_factory=HashFieldOptions)
    """Options of the hash-grid field for ``kind: hash`` (``nerf.fields.hash.HashFieldOptions``,
    instant-ngp's encoding; ~190 MB with the optimiser at the defaults)."""
    tensorf: TensorfFieldOptions = field(default_factory=TensorfFieldOptions)
    """Options of the factorised tensor field for ``kind: tensorf`` (TensoRF's vector-matrix
    decomposition, ``nerf.fields.tensorf.TensorfFieldOptions``; ~205 MB at the defaults)."""


@dataclass
class OptimiserConfig:
    """Adam on all field parameters."""

    lr: float = 5e-4
    """Initial learning rate."""
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    """Adam's moment decay rates."""
    eps: float = 1e-7
    """Adam's epsilon (1e-7 in the NeRF reference code)."""
    weight_decay: float = 0.0
    """L2 penalty added by Adam."""
    grad_clip: float | None = None
    """Clip the global gradient norm to this value; ``null`` disables clipping."""
    fused: bool = True
    """Use PyTorch's fused Adam kernel (the same update, one kernel for all parameters)."""

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0 or null, got {self.grad_clip}")
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")


@dataclass
class ScheduleConfig:
    """The learning rate as a function of the run's progress ``p`` in ``[0, 1]``.

    ``p`` is the larger of ``step / train.max_steps`` and ``seconds / train.max_seconds``, so with
    a wall-clock budget the decay follows the clock and ends when the budget does.
    """

    kind: str = "exponential"
    """``exponential``: ``lr (lr_final / lr)^p`` (the paper); ``constant``: ``lr``."""
    lr_final: float = 5e-5
    """Learning rate at the end of the run (``exponential`` only)."""
    warmup_steps: int = 0
    """Multiply the rate by ``step / warmup_steps`` over the first steps (0: no warm-up)."""

    def __post_init__(self) -> None:
        if self.kind not in ("exponential", "constant"):
            raise ValueError(f"kind must be exponential or constant, got {self.kind!r}")
        if not self.lr_final > 0:
            raise ValueError(f"lr_final must be > 0, got {self.lr_final}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")


@dataclass
class TrainLoopConfig:
    """When training stops and what it optimises."""

    max_steps: int | None = 250_000
    """Stop after this many optimisation steps (``null``: no step limit)."""
    max_seconds: float | None = None
    """Stop after this many seconds of training wall-clock time (``null``: no time limit); the
    learning-rate schedule follows whichever limit comes first."""
    loss: str = "mse"
    """Photometric loss: ``mse`` (the paper), ``huber`` or ``charbonnier``."""
    coarse_loss_weight: float = 1.0
    """Weight of the coarse pass's loss (the paper sums both; 0 trains the coarse net not at all)."""
    bf16: bool | str = False
    """Evaluate the fields under bfloat16 autocast; compositing stays float32. ``auto``: where
    the CPU multiplies bf16 natively (AVX512-BF16, AMX; :func:`nerf.runtime.native_bf16`) --
    elsewhere bf16 is emulated and several times slower than float32. ``auto`` is resolved when
    the config is built, so a run's ``config.yaml`` records what it ran."""
    threads: int | None = None
    """``torch.set_num_threads`` for the run; ``null`` keeps PyTorch's default (physical cores)."""
    retain_memory: bool = True
    """Keep freed memory in the process for the next step (glibc ``mallopt``; see
    :mod:`nerf.runtime`): no page faults on every step's activations."""
    deterministic: bool = True
    """``torch.use_deterministic_algorithms`` (warn-only): same seed and threads, same result."""
    max_bad_steps: int = 10
    """Steps in a row with a non-finite (NaN or inf) loss or gradient after which the run stops
    as diverged (exit status 3), keeping its last finite checkpoint; each such step is skipped
    (no update) and counted in ``run.json``."""

    def __post_init__(self) -> None:
        if isinstance(self.bf16, str):
            if self.bf16 != "auto":
                raise ValueError(f"bf16 must be true, false or auto, got {self.bf16!r}")
            self.bf16 = native_bf16()
        if self.max_steps is None and self.max_seconds is None:
            raise ValueError("set max_steps or max_seconds (or both)")
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0, got {self.max_seconds}")
        if self.loss not in ("mse", "huber", "charbonnier"):
            raise ValueError(f"loss must be mse, huber or charbonnier, got {self.loss!r}")
        if self.coarse_loss_weight < 0:
            raise ValueError(f"coarse_loss_weight must be >= 0, got {self.coarse_loss_weight}")
        if self.threads is not None and not 1 <= self.threads <= MAX_THREADS:
            raise ValueError(f"threads must be in 1..{MAX_THREADS} or null, got {self.threads}")
        if self.max_bad_steps < 1:
            raise ValueError(f"max_bad_steps must be >= 1, got {self.max_bad_steps}")


@dataclass
class LoggingConfig:
    """What a run writes while it trains."""

    every_steps: int = 50
    """Interval of the scalar log (``metrics.jsonl``, progress bar, TensorBoard)."""
    val_every_steps: int = 5000
    """Render ``val_views`` validation images every this many steps and at the end (0: only at
    the end)."""
    val_views: int = 1
    """Validation views rendered each time (the first ones of the split; 0: no validation)."""
    checkpoint_every_steps: int = 5000
    """Write ``checkpoint.pt`` every this many steps (it is always written at the end and on
    Ctrl-C)."""
    checkpoint_every_seconds: float = 600.0
    """Also write it when this much wall-clock time passed since the last one."""
    progress_bar: bool = True
    """Show a tqdm bar with loss, PSNR, rays/s and ETA on stderr."""
    tensorboard: bool = False
    """Also write TensorBoard event files to ``RUN/tensorboard`` (needs the ``tensorboard``
    package); ``metrics.jsonl`` and the PNGs are always written."""

    def __post_init__(self) -> None:
        for name in ("every_steps", "val_every_steps", "val_views", "checkpoint_every_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.every_steps < 1:
            raise ValueError(f"every_steps must be >= 1, got {self.every_steps}")


MAX_THREADS = 1024
"""Most intra-op threads a run may ask for (``train.threads``)."""
MAX_VIDEO_FRAMES = 3600
"""Most frames of an orbit video (six minutes at 10 fps)."""


@dataclass
class EvalConfig:
    """Rendering test views (and validation views during training)."""

    background: str | list[float] = "white"
    """Background for evaluation renders and for compositing RGBA ground truth (white is the
    Blender synthetic convention)."""
    chunk: int = 8192
    """Rays rendered at once (memory versus speed)."""
    max_views: int | None = None
    """Evaluate only the first views of the split (``null``: all)."""
    save_images: bool = True
    """Write per-view grids (ground truth | prediction | error), depth and opacity maps."""
    video_frames: int = 40
    """Frames of the orbit video around the scene (0: no video)."""
    video_fps: float = 10.0
    """Frames per second of the orbit video."""
    video_format: str = "gif"
    """``gif`` or ``mp4`` (falls back to GIF when no MP4 encoder is installed)."""

    def __post_init__(self) -> None:
        if isinstance(self.background, str):
            if self.background not in ("white", "black"):
                raise ValueError(
                    f"background must be white, black or an RGB triple, got {self.background!r}"
                )
        elif len(self.background) != 3:
            raise ValueError(f"background must be an RGB triple, got {self.background}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not 0 <= self.video_frames <= MAX_VIDEO_FRAMES or not self.video_fps > 0:
            raise ValueError(
                f"need 0 <= video_frames <= {MAX_VIDEO_FRAMES} and video_fps > 0, got "
                f"{self.video_frames}, {self.video_fps}"
            )
        if self.max_views is not None and self.max_views < 1:
            raise ValueError(f"max_views must be >= 1 or null, got {self.max_views}")
        if self.video_format not in ("gif", "mp4"):
            raise ValueError(f"video_format must be gif or mp4, got {self.video_format!r}")


@dataclass
class Config:
    """A complete training run."""

    seed: int = 0
    """Seed of the network initialisation and of every training draw (rays, jitter, background)."""
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    """The dataset."""
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    """Ray batches."""
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    """The radiance field."""
    render: RenderOptions = dataclasses.field(
        default_factory=lambda: RenderOptions(background="random")
    )
    """Sampling along rays and compositing during training (``nerf.render.dense.RenderOptions``);
    ``background: random`` composites each ray and its ground truth over one random colour."""
    occupancy: OccupancyConfig = dataclasses.field(default_factory=OccupancyConfig)
    """Empty-space skipping (off by default: the paper's sampling)."""
    optimiser: OptimiserConfig = dataclasses.field(default_factory=OptimiserConfig)
    """The optimiser."""
    schedule: ScheduleConfig = dataclasses.field(default_factory=ScheduleConfig)
    """The learning-rate schedule."""
    train: TrainLoopConfig = dataclasses.field(default_factory=TrainLoopConfig)
    """The training loop."""
    logging: LoggingConfig = dataclasses.field(default_factory=LoggingConfig)
    """Logs, validation renders and checkpoints."""
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    """Evaluation."""

    def __post_init__(self) -> None:
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be in [0, 2^63), got {self.seed}")


# --------------------------------------------------------------------------------------------
# Loading and saving
# --------------------------------------------------------------------------------------------


def config_from_dict(data: Mapping[str, Any] | None, source: str = "<config>") -> Config:
    """Builds a :class:`Config` from nested mappings, strictly.

    Args:
        data: the parsed YAML (``None`` or ``{}`` gives the defaults).
        source: names the origin in error messages (a file path).

    Raises:
        ConfigError: unknown key, wrong type or invalid value.
    """
    data = upgrade_legacy_kernel_keys({} if data is None else data)
    return schema.load(Config, data, source=source, error=ConfigError)


def config_to_dict(config: Any) -> dict[str, Any]:
    """The config as plain nested dicts and lists (what :func:`save_config` writes)."""
    return schema.dump(config)


def apply_overrides(tree: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Applies ``key.sub=value`` strings to plain config data (in place, also returned).

    Raises:
        ConfigError: an override without ``=`` or naming an unknown key.
    """
    return schema.apply_overrides(tree, overrides, Config, error=ConfigError)


def load_config(path: str | os.PathLike, overrides: Sequence[str] = ()) -> Config:
    """Loads a YAML config strictly and applies command-line overrides.

    Args:
        path: the YAML file, or the name of a training preset (``fast``, ``cpu``: see
            :func:`nerf.resources.find_preset`).
        overrides: ``key.sub=value`` strings, applied in order after the file.

    Raises:
        ConfigError: missing or malformed file, unknown key, wrong type or invalid value; the
            message names the file (or the override) and the key.
    """
    path, data = read_preset_yaml(path, "train", "config", ConfigError)
    config = config_from_dict(data, str(path))  # errors of the file itself name the file
    source = str(path)
    if overrides:
        source = f"{path} with overrides {' '.join(overrides)}"
        try:
            config = config_from_dict(apply_overrides(copy.deepcopy(data or {}), overrides), source)
        except ConfigError as error:
            raise _blame_override(path, data, overrides) or error from None
    _check_field_kind(config, source)
    return config


def _blame_override(path: Path, data: Any, overrides: Sequence[str]) -> ConfigError | None:
    """The error of the first override that breaks the config, naming that override alone."""
    for count in range(1, len(overrides) + 1):
        try:
            tree = apply_overrides(copy.deepcopy(data or {}), overrides[:count])
            config_from_dict(tree, f"{path} with override {overrides[count - 1]}")
        except ConfigError as error:
            return error
    return None


def _check_field_kind(config: Config, source: str) -> None:
    kinds = field_kinds()
    if config.field.kind not in kinds:
        close = schema.nearest(config.field.kind, kinds)
        hint = f"; did you mean {close!r}?" if close else ""
        raise ConfigError(
            f"{source}: key 'field.kind' has unknown value {config.field.kind!r}{hint} "
            f"(registered kinds: {', '.join(kinds)})"
        )


def save_config(config: Config, path: str | os.PathLike) -> None:
    """Writes the resolved config as YAML, atomically (temporary file + rename)."""
    path = Path(path)
    text = "# Resolved config of this run: nerf-train this file to re-run it.\n"
    text += yaml.safe_dump(config_to_dict(config), sort_keys=False, default_flow_style=None)
    atomic_write_text(path, text)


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
    if "scene_aabb" in changes:  # the grid, hash and tensorf fields cover the scene box
        box, kinds = changes["scene_aabb"], ("grid", "hash", "tensorf")
        boxed = {k: dataclasses.replace(getattr(field_config, k), aabb=list(box)) for k in kinds}
        field_config = dataclasses.replace(field_config, **boxed)
    return dataclasses.replace(config, render=render, field=field_config)
