"""Time to quality: train a configuration against the clock through ``nerf-train``'s own step
and record its test PSNR against training wall time.

:func:`prepare_run` sets a run up as :func:`nerf.train.loop.train` does (the same
:func:`~nerf.train.state.load_training_data`, :func:`~nerf.train.state.trainer_settings` and
:func:`~nerf.train.state.create_state`), and :meth:`QualityRun.step` is one iteration of its
loop, :func:`nerf.train.state.loop_step` (the batch the loop draws, pre-crop and hull pixels
included, the scheduled learning rate, :func:`~nerf.train.state.train_step`). The one
difference is the clock: the benchmark's evaluations are not training time, where the loop counts its validations and checkpoints in
``state.elapsed``. Logging, validation and checkpoints change nothing in the state and are not
run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from nerf.config import Config, load_config, resolve_config
from nerf.data import ImageSet, load_split
from nerf.geometry import evaluate_geometry
from nerf.losses import LossTerms
from nerf.render.image import render_image
from nerf.runtime import peak_rss_bytes
from nerf.train.state import (
    TrainState,
    create_state,
    load_training_data,
    loop_step,
    trainer_settings,
)

__all__ = [
    "BENCH_MESH_RESOLUTION",
    "GEOMETRY_KEYS",
    "THRESHOLDS_DB",
    "QualityRun",
    "measure",
    "prepare_run",
    "time_to_quality",
]

THRESHOLDS_DB = (25.0, 28.0, 30.0)
"""The test PSNRs (dB) whose training times are reported."""

GEOMETRY_KEYS = ("depth_rmse", "opacity_iou", "normal_error_deg", "floater_fraction")
"""The mean geometry metrics of a run's record (:func:`nerf.geometry.evaluate_geometry`)."""
BENCH_MESH_RESOLUTION = 128
"""Grid points per axis of the mesh whose Chamfer distance a run reports (32 with ``quick``)."""

QUICK_OVERRIDES = {
    "grid": (
        "field.grid.resolution=24",
        "field.grid.initial_resolution=16",
        "field.grid.upsample_progress=null",
        "field.grid.upsample_steps=[10]",
        "field.grid.n_features=4",
        "field.grid.mlp_width=16",
        "sampling.rays_per_batch=512",
    ),
    "mlp": ("sampling.rays_per_batch=256", "render.n_coarse=16", "render.n_fine=16"),
    "occupancy": (
        "occupancy.grid.resolution=16",
        "occupancy.grid.n_steps=128",
        "occupancy.grid.first_update=0",
        "occupancy.grid.warmup_steps=8",
        "occupancy.grid.update_every=4",
    ),
}
"""Overrides of ``--quick`` (the test suite's tiny runs): by field kind, and ``occupancy`` for
configs that march an occupancy grid."""


def bench_training_config(
    preset: str,
    overrides: Sequence[str],
    data_path: str | Path,
    *,
    budget: float,
    seed: int,
    quick: bool = False,
) -> Config:
    """The training config of one benchmark run: ``preset`` with ``overrides``, the dataset,
    the seed and a wall-clock budget of ``budget`` seconds (no step limit); with ``quick`` the
    :data:`QUICK_OVERRIDES` of its field kind (and of its occupancy grid) on top.

    Raises:
        nerf.errors.ConfigError: a missing or malformed config, or a bad override.
    """
    overrides = [
        *overrides,
        f"data.path={data_path}",
        f"seed={seed}",
        "train.max_steps=null",
        f"train.max_seconds={budget}",
    ]
    config = load_config(preset, overrides)
    if quick:
        quick_overrides = [*QUICK_OVERRIDES.get(config.field.kind, ())]
        if config.occupancy.enabled:
            quick_overrides += QUICK_OVERRIDES["occupancy"]
        config = load_config(preset, [*overrides, *quick_overrides])
    return config


@dataclass
class QualityRun:
    """A training run set up as ``nerf-train`` sets it up, stepped by the benchmark's clock.

    Attributes:
        config: the resolved config.
        state: the training state (:func:`nerf.train.state.create_state`).
        images: the training split.
        cameras: ``images.camera_tensor()``, computed once as the loop does.
    """

    config: Config
    state: TrainState
    images: ImageSet
    cameras: torch.Tensor

    def step(self, elapsed: float) -> LossTerms:
        """One iteration of the training loop after ``elapsed`` training seconds.

        ``state.elapsed`` holds, as in the loop, the training time when the step starts; the
        progress it gives (with the step count) drives the learning-rate schedule and, inside
        :func:`~nerf.train.state.train_step`, the grid upsampling.
        """
        self.state.elapsed = elapsed
        return loop_step(self.state, self.images, self.cameras)[0]

    def render(self, rays) -> torch.Tensor:
        """Rays ``(H, W)`` -> colour ``(H, W, 3)`` over white, rendered as the evaluator does
        (deterministic, through the occupancy grid when there is one)."""
        state, config = self.state, self.config
        out = render_image(
            state.coarse,
            state.fine,
            rays,
            config.render,
            background="white",
            chunk=config.eval.chunk,
            bf16=config.train.bf16,
            occupancy=state.occupancy,
            marching=config.occupancy,
        )
        return out["rgb"]


def prepare_run(config: Config) -> QualityRun:
    """Loads the training split, resolves the config against it and creates the state, as
    :func:`nerf.train.loop.train` does; call it under :func:`trainer_settings`. Seconds spent
    carving the occupancy grid are already in ``state.elapsed`` (training time, as in the
    loop)."""
    dataset = load_training_data(config, validation=False)
    config = resolve_config(config, dataset)
    state = create_state(config, dataset.train)
    return QualityRun(config, state, dataset.train, dataset.train.camera_tensor())


def _test_psnr(render_fn, test_images, max_views: int | None) -> float:
    white = torch.ones(3)
    n = len(test_images) if max_views is None else min(max_views, len(test_images))
    values = []
    for i in range(n):
        pred = render_fn(test_images.rays(i))
        values.append(test_images.psnr(i, pred, white))
    return sum(values) / len(values)


def time_to_quality(
    step_fn: Callable[[float], object],
    render_fn: Callable[[Any], torch.Tensor],
    test_images,
    *,
    budget_seconds: float,
    eval_every_seconds: float,
    max_steps: int | None = None,
    max_test_views: int | None = None,
    curve_views: int | None = None,
    eval_growth: float = 0.0,
    thresholds: Sequence[float] = THRESHOLDS_DB,
    setup_seconds: float = 0.0,
) -> dict[str, Any]:
    """Train until the budget and record test PSNR against training wall time.

    Only the time inside ``step_fn`` counts (plus ``setup_seconds`` spent before the first step
    for training, e.g. carving the occupancy grid); evaluations pause the clock.

    Args:
        step_fn: one training step, given the training seconds so far.
        render_fn: rays ``(H, W)`` -> colour ``(H, W, 3)`` on white.
        test_images: the test :class:`~nerf.data.ImageSet`.
        budget_seconds: training seconds.
        eval_every_seconds: training seconds between evaluations.
        max_steps: optional step limit.
        max_test_views: evaluate on the first views only (``None``: all).
        curve_views: evaluate the curve (and so the times to quality) on the first views only,
            the final PSNR on ``max_test_views``; ``None``: the same views for both.
        eval_growth: space evaluations by ``max(eval_every_seconds, eval_growth * elapsed)``:
            a constant relative precision of the times to quality over long budgets.
        thresholds: the PSNRs (dB) whose crossing times are reported.
        setup_seconds: training time already spent when the first step starts.

    Returns:
        ``{"curve": [[seconds, step, psnr], ...], "time_to": {"25": s or None, ...},
        "time_after": {"25": s, ...}, "final_psnr", "steps", "train_seconds",
        "render_ms_per_frame"}``. ``time_to`` is the first evaluation at or above the
        threshold; ``time_after`` the evaluation before it (the threshold was crossed in
        between), or ``0`` when the first evaluation already reached it.
    """
    if not budget_seconds > 0 or not eval_every_seconds > 0:
        raise ValueError(
            f"budget_seconds and eval_every_seconds must be > 0, got {budget_seconds} and "
            f"{eval_every_seconds}"
        )
    if curve_views is None:
        curve_views = max_test_views
    elapsed, steps, next_eval = setup_seconds, 0, setup_seconds + eval_every_seconds
    curve = []
    while elapsed < budget_seconds and (max_steps is None or steps < max_steps):
        start = time.perf_counter()
        step_fn(elapsed)
        elapsed += time.perf_counter() - start
        steps += 1
        if elapsed >= next_eval:
            curve.append([elapsed, steps, _test_psnr(render_fn, test_images, curve_views)])
            next_eval = elapsed + max(eval_every_seconds, eval_growth * elapsed)
    start = time.perf_counter()
    final = _test_psnr(render_fn, test_images, max_test_views)
    n_views = len(test_images) if max_test_views is None else min(max_test_views, len(test_images))
    render_ms = 1e3 * (time.perf_counter() - start) / max(n_views, 1)
    if curve_views == max_test_views and (not curve or curve[-1][1] != steps):
        curve.append([elapsed, steps, final])
    time_to, time_after = {}, {}
    for db in thresholds:
        hit = next((i for i, (_, _, p) in enumerate(curve) if p >= db), None)
        time_to[f"{db:g}"] = None if hit is None else curve[hit][0]
        time_after[f"{db:g}"] = None if hit is None else (curve[hit - 1][0] if hit else 0.0)
    return {
        "curve": curve,
        "time_to": time_to,
        "time_after": time_after,
        "final_psnr": final,
        "steps": steps,
        "train_seconds": elapsed,
        "render_ms_per_frame": render_ms,
    }


def measure(job: dict[str, Any]) -> dict[str, Any]:
    """One configuration on one dataset: train against the clock, evaluate, return the record.

    Args:
        job: ``name``, ``preset``, ``overrides``, ``data_path``, ``budget`` (seconds), ``seed``,
            ``quick``, ``eval_every`` (seconds or ``None``), ``max_views``, ``curve_views``,
            ``eval_growth`` and ``threads`` (torch threads where the config sets none); plain
            values, so that a job can be sent to a fresh process.
    """
    budget = job["budget"]
    config = bench_training_config(
        job["preset"],
        job["overrides"],
        job["data_path"],
        budget=budget,
        seed=job["seed"],
        quick=job["quick"],
    )
    torch.set_num_threads(job["threads"])
    with trainer_settings(config):
        run = prepare_run(config)
        data = run.config.data
        test = load_split(
            data.path,
            data.test_split,
            downscale=data.downscale,
            max_memory_gb=data.max_memory_gb,
            split_every=data.split_every,
        )
        setup = run.state.elapsed
        every = job["eval_every"] or (1.0 if job["quick"] else max(budget / 12, 5.0))
        result = time_to_quality(
            run.step,
            run.render,
            test,
            budget_seconds=budget,
            eval_every_seconds=every,
            max_test_views=job["max_views"],
            curve_views=job["curve_views"],
            eval_growth=job["eval_growth"],
            setup_seconds=setup,
        )
        run.state.elapsed = result["train_seconds"]
        geometry = _final_geometry(run, test, job)
    seconds = max(result["train_seconds"], 1e-9)
    return {
        "dataset": Path(job["data_path"]).name,
        "config": job["name"],
        "resolution": [int(test.pixels.shape[2]), int(test.pixels.shape[1])],
        # This process's high-water mark: the run alone in the fresh process of an isolated
        # benchmark, everything before it too with --no-isolate.
        "peak_rss_gb": peak_rss_bytes() / 1e9,
        "steps_per_second": result["steps"] / seconds,
        "setup_seconds": setup,
        "rays_per_second": result["steps"] * run.config.sampling.rays_per_batch / seconds,
        "samples_per_second": run.state.samples / seconds,
        **result,
        "geometry": geometry,
    }


def _final_geometry(run: QualityRun, test: ImageSet, job: dict[str, Any]) -> dict[str, Any]:
    """The trained state's mean geometry metrics on the final PSNR's test views, and its mesh's
    Chamfer distance and F-score (``None`` where the dataset has no ground truth); outside the
    training clock."""
    n = len(test) if job["max_views"] is None else min(job["max_views"], len(test))
    state = run.state
    report = evaluate_geometry(
        run.config,
        test,
        state.coarse,
        state.fine,
        state.occupancy,
        n_views=n,
        mesh_resolution=32 if job["quick"] else BENCH_MESH_RESOLUTION,
    )
    surface = report["surface"] or {}
    return {
        **{key: report["mean"][key] for key in GEOMETRY_KEYS},
        "chamfer": surface.get("chamfer"),
        "fscore": surface.get("fscore"),
        "tau": surface.get("tau"),
    }
