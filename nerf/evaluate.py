"""Evaluation of a trained run: render every test view, score it, write a report.

``evaluate_run(RUN)`` (the ``nerf-eval RUN`` command) reads ``RUN/config.yaml`` and
``RUN/checkpoint.pt``, renders every view of the test split deterministically with the fine pass
over ``eval.background`` (white: the Blender synthetic convention), and writes::

    RUN/metrics.json                  per-view and mean PSNR / SSIM, baseline, config, versions
                                      (``metrics_<split>.json`` for a split other than test)
    RUN/eval/<split>/grid.png         ground truth | prediction | error heat map, one row a view
    RUN/eval/<split>/view_NNN.png     the same row for one view
    RUN/eval/<split>/rgb_NNN.png      the prediction alone
    RUN/eval/<split>/depth_NNN.png    expected ray distance, colour-mapped (raw in depth_NNN.exr)
    RUN/eval/<split>/opacity_NNN.png  accumulated opacity
    RUN/eval/<split>/orbit.gif        a turn around the scene at the test cameras' mean height
    RUN/eval/<split>/normal_NNN.png   density-gradient normals (datasets with ground truth)
    RUN/eval/<split>/mesh.ply         the scored mesh; geometry.png: GT | mesh | its error

PSNR is on ``[0, 1]`` colours (predictions clamped), averaged over views; SSIM is
:func:`nerf.metrics.ssim`, the Gaussian-window SSIM of the NeRF papers and scikit-image. The
report also gives the PSNR of the best constant colour per view (each view's mean colour), the
floor a model has to beat to have learned anything, and for path-traced ground truth the
ceiling its own Monte Carlo noise puts on any model (:func:`noise_psnr_ceiling`).

``metrics.json["geometry"]`` scores the geometry against the dataset's exact ground truth
(depth, opacity, normals, floaters per view and mean; Chamfer / F-score of the mesh; media
density), or says why it cannot (:func:`nerf.geometry.evaluate_geometry`).
"""

from __future__ import annotations

import functools
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from nerf import distributed
from nerf.cameras import Rays, orbit_poses, pixel_rays
from nerf.config import MAX_VIDEO_FRAMES, Config, config_to_dict, load_config
from nerf.data import ImageSet, load_split
from nerf.data.layouts import IMAGE_SUFFIXES, split_source
from nerf.errors import ConfigError, DatasetError, RunFolderError
from nerf.geometry import evaluate_geometry
from nerf.io import (
    apply_colormap,
    atomic_folder,
    atomic_write_json,
    finite_for_display,
    image_grid,
    read_image,
    save_video_or_gif,
    write_depth_exr,
    write_image,
)
from nerf.metrics import psnr
from nerf.render.dense import background_color
from nerf.render.image import render_image
from nerf.runtime import environment_info
from nerf.scene.workers import shard_views
from nerf.train.budget import check_render_memory
from nerf.train.checkpoint import load_trained

__all__ = [
    "constant_colour_psnr",
    "evaluate_run",
    "metrics_path",
    "noise_psnr_ceiling",
    "orbit_cameras",
    "report_summary",
]

_ERROR_VMAX = 0.25
"""Mean absolute error (per pixel, over channels) drawn at the top of the heat map's scale."""


def metrics_path(run_dir: str | os.PathLike, split: str = "test") -> Path:
    """``RUN/metrics.json`` for the test split, ``RUN/metrics_<split>.json`` otherwise."""
    name = "metrics.json" if split == "test" else f"metrics_{split}.json"
    return Path(run_dir) / name


def constant_colour_psnr(images: torch.Tensor) -> float:
    """Mean over images ``(N, H, W, 3)`` of the PSNR of each image's mean colour: the best a
    prediction that is one colour per view can do."""
    values = [float(psnr(img.mean(dim=(0, 1)).expand_as(img).contiguous(), img)) for img in images]
    return sum(values) / len(values)


def _masked_constant_colour_psnr(images: ImageSet, n_views: int, background) -> float:
    """:func:`constant_colour_psnr` over the pixels the masks keep: each view's best constant
    colour is its mean over them."""
    values = []
    for index in range(n_views):
        truth = images.image(index, background)
        mean = truth[images.valid[index]].mean(dim=0)
        values.append(images.psnr(index, mean.expand_as(truth).contiguous(), background))
    return sum(values) / len(values)


def noise_psnr_ceiling(
    root: str | os.PathLike,
    split: str = "test",
    background: float | torch.Tensor = 1.0,
    max_views: int | None = None,
    split_every: int = 8,
) -> float | None:
    """The PSNR a perfect model would score against a Monte Carlo rendered split, or ``None``.

    Path-traced ground truth carries its own noise; its per-pixel standard error is stored next
    to each image (``*_stderr.exr``, linear premultiplied radiance, see :mod:`nerf.scene`).
    Propagated through compositing on ``background`` and the sRGB curve (first order:
    ``d sRGB / dL`` at the pixel), its mean square is the expected squared error of the exact
    image against the stored one; the ceiling is ``-10 log10`` of it per view, averaged over the
    views as PSNR is. Alpha noise is not included, so this is an upper bound on any model's
    expected PSNR. ``None`` when the split has no standard-error images (deterministic renders,
    photographs). ``background`` is a grey level or an RGB ``(3,)``; ``max_views`` limits the
    average to the first views (as an evaluation of fewer views does).
    """
    root = Path(root)
    try:
        frames = split_source(root, split, split_every=split_every).frames[:max_views]
    except DatasetError:
        return None
    background = torch.as_tensor(background, dtype=torch.float64)
    ceilings = []
    for frame in frames:
        stem = root / frame.get("file_path", "")
        stem = stem.with_suffix("") if stem.suffix.lower() in IMAGE_SUFFIXES else stem
        error_file, exr_file = Path(f"{stem}_stderr.exr"), Path(f"{stem}.exr")
        if not (error_file.is_file() and exr_file.is_file()):
            return None
        error = read_image(error_file)[..., :3].double()
        linear = read_image(exr_file).double()
        colour = (linear[..., :3] + (1.0 - linear[..., 3:4]) * background).clamp(1e-6, 1.0)
        slope = torch.where(
            colour <= 0.0031308,
            torch.full_like(colour, 12.92),
            1.055 / 2.4 * colour ** (1.0 / 2.4 - 1.0),
        )
        mse = float((slope * error).square().mean())
        ceilings.append(math.inf if mse == 0 else -10.0 * math.log10(mse))
    return sum(ceilings) / len(ceilings) if ceilings else None


def orbit_cameras(images: ImageSet, n_frames: int, target=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """``(n_frames, 4, 4)`` poses on a circle at the split's mean camera distance and elevation
    (world +Z up, as in Blender), looking at ``target``."""
    offsets = images.c2w[:, :3, 3].to(torch.float64) - torch.tensor(target, dtype=torch.float64)
    radius = offsets.norm(dim=-1)
    elevation = torch.asin((offsets[:, 2] / radius).clamp(-1, 1)).mean()
    return orbit_poses(
        n_frames, radius=float(radius.mean()), elevation_deg=math.degrees(elevation), target=target
    )


def _load_run_config(run_dir: Path) -> Config:
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: run folder does not exist")
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunFolderError(f"{run_dir}: no config.yaml (not a run folder of nerf-train)")
    return load_config(path)


def evaluate_run(
    run_dir: str | os.PathLike,
    split: str | None = None,
    *,
    max_views: int | None = None,
    video_frames: int | None = None,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Renders and scores every view of ``split`` and writes the report into ``run_dir``.

    Args:
        run_dir: a run folder written by :func:`nerf.train.loop.train`.
        split: the split (default: ``data.test_split`` of the run's config).
        max_views: override ``eval.max_views``.
        video_frames: override ``eval.video_frames`` (0: no orbit video).
        progress: show a progress bar.
        echo: one-line messages (default: stderr).

    Returns:
        The content of the metrics file (see the module docstring).

    Raises:
        nerf.errors.UserError: bad input (run folder, config, dataset, images); nothing is
            written then.
    """
    run_dir = Path(run_dir)
    echo = echo or (lambda message: print(message, file=sys.stderr))
    if max_views is not None and max_views < 1:
        raise ConfigError(f"--max-views must be >= 1, got {max_views}")
    if video_frames is not None and not 0 <= video_frames <= MAX_VIDEO_FRAMES:
        raise ConfigError(f"--video-frames must be in 0..{MAX_VIDEO_FRAMES}, got {video_frames}")

    def setup() -> tuple[Config, str, ImageSet, tuple]:
        config = _load_run_config(run_dir)
        check_render_memory(config)
        chosen = split or config.data.test_split
        images = load_split(
            config.data.path,
            chosen,
            downscale=config.data.downscale,
            max_memory_gb=config.data.max_memory_gb,
            split_every=config.data.split_every,
        )
        return config, chosen, images, load_trained(run_dir, config)

    config, split, images, trained = distributed.agree(setup, "loading the run")
    coarse, fine, occupancy, step = trained
    eval_cfg = config.eval
    max_views = eval_cfg.max_views if max_views is None else max_views
    n_views = len(images) if max_views is None else min(max_views, len(images))
    n_frames = eval_cfg.video_frames if video_frames is None else video_frames
    final_dir = run_dir / "eval" / split
    if not distributed.current().is_main:  # render this rank's share of the views for rank 0
        _evaluate(
            run_dir, config, split, images, trained, n_views, n_frames, None, None, False, echo
        )
        return {}
    try:
        final_dir.parent.mkdir(exist_ok=True)
    except OSError as error:
        raise RunFolderError(f"{final_dir.parent}: cannot create it ({error.strerror})") from None
    with atomic_folder(final_dir) as out_dir:
        report = _evaluate(
            run_dir,
            config,
            split,
            images,
            (coarse, fine, occupancy, step),
            n_views,
            n_frames,
            out_dir,
            final_dir,
            progress,
            echo,
        )
    path = metrics_path(run_dir, split)
    atomic_write_json(path, report)
    report["path"] = str(path)
    return report


def _orbit(config: Config, images: ImageSet, n_frames: int) -> torch.Tensor:
    """The orbit video's cameras, around the scene box's centre (else the origin)."""
    target = (0.0, 0.0, 0.0)
    if config.render.scene_aabb is not None:
        box = torch.tensor(config.render.scene_aabb, dtype=torch.float64)
        target = tuple(float(v) for v in 0.5 * (box[:3] + box[3:]))
    return orbit_cameras(images, n_frames, target) if n_frames else torch.empty(0, 4, 4)


def _orbit_rays(images: ImageSet, c2w: torch.Tensor) -> Callable[[], Rays]:
    return lambda: pixel_rays(images.intrinsics[0], c2w)


def _rendered(
    coarse, fine, config: Config, options: dict, ray_sets: list[Callable[[], Rays]]
) -> Iterator[tuple[int, dict[str, torch.Tensor]]]:
    """``(i, render)`` of every ray set ``i`` (``ray_sets[i]()``: the rays): here in order; in a ``torchrun`` job rank ``r`` renders sets ``r, r + W, ...`` and
    rank 0 receives all of them (:func:`nerf.scene.workers.shard_views`; the others yield
    nothing). Rendering is deterministic, so the scores do not depend on the ranks."""

    def render(i: int) -> dict[str, torch.Tensor]:
        out = render_image(coarse, fine, ray_sets[i](), config.render, **options)
        return {k: out[k] for k in ("rgb", "depth", "opacity")}

    if not distributed.current().distributed:
        for i in range(len(ray_sets)):
            yield i, render(i)
        return
    yield from shard_views(render, range(len(ray_sets)), 1)


def _evaluate(
    run_dir: Path,
    config: Config,
    split: str,
    images: ImageSet,
    trained: tuple,
    n_views: int,
    n_frames: int,
    out_dir: Path | None,
    final_dir: Path | None,
    progress: bool,
    echo: Callable[[str], None],
) -> dict[str, Any]:
    """Renders, scores and draws the views into ``out_dir`` (which becomes ``final_dir``).

    In a ``torchrun`` job the views and orbit frames are rendered by all ranks
    (:func:`_rendered`); rank 0 scores and writes them, the others (``out_dir=None``) return
    after rendering their share."""
    coarse, fine, occupancy, step = trained
    eval_cfg = config.eval
    background = background_color(eval_cfg.background, 1)[0]
    render_opts = {
        "background": eval_cfg.background,
        "chunk": eval_cfg.chunk,
        "bf16": config.train.bf16,
        "occupancy": occupancy,
        "marching": config.occupancy,
    }

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=n_views + n_frames,
            desc=f"eval {split}",
            unit="view",
            file=sys.stderr,
            dynamic_ncols=True,
        )
    start = time.perf_counter()
    renders = _rendered(
        coarse,
        fine,
        config,
        render_opts,
        [functools.partial(images.rays, i) for i in range(n_views)],
    )
    if out_dir is None:
        frame_rays = [_orbit_rays(images, c2w) for c2w in _orbit(config, images, n_frames)]
        for _ in renders:
            pass
        for _ in _rendered(coarse, fine, config, render_opts, frame_rays):
            pass
        return {}
    scored: dict[int, tuple[dict, list, torch.Tensor]] = {}
    for index, out in renders:
        truth = images.image(index, background)
        pred, non_finite = finite_for_display(out["rgb"])
        if non_finite:
            echo(
                f"warning: view {index}: {non_finite} rendered pixel values are NaN or inf "
                "(scored as 0)"
            )
        value_psnr = images.psnr(index, pred, background)
        value_ssim = images.ssim(index, pred, background)
        view = {"index": index, "file": images.files[index], "psnr": value_psnr, "ssim": value_ssim}
        if non_finite:
            view["non_finite_values"] = non_finite
        scored[index] = (view, [], truth)
        if eval_cfg.save_images:
            error = apply_colormap(
                (pred - truth).abs().mean(-1), "inferno", vmin=0.0, vmax=_ERROR_VMAX
            )
            row = image_grid([truth, pred, error], ncols=3)
            scored[index][1].extend([truth, pred, error])
            write_image(out_dir / f"view_{index:03d}.png", row)
            write_image(out_dir / f"rgb_{index:03d}.png", pred)
            write_image(
                out_dir / f"depth_{index:03d}.png",
                apply_colormap(
                    finite_for_display(out["depth"])[0],
                    "turbo",
                    vmin=config.render.near,
                    vmax=config.render.far,
                ),
            )
            write_depth_exr(out_dir / f"depth_{index:03d}.exr", out["depth"])
            write_image(out_dir / f"opacity_{index:03d}.png", finite_for_display(out["opacity"])[0])
        if bar is not None:
            bar.set_postfix_str(f"psnr {value_psnr:.2f} ssim {value_ssim:.3f}")
            bar.update(1)
    render_seconds = time.perf_counter() - start
    views = [scored[i][0] for i in sorted(scored)]
    rows = [scored[i][1] for i in sorted(scored) if scored[i][1]]
    truths = [scored[i][2] for i in sorted(scored)]
    files: dict[str, str] = {}
    if rows:
        grid = image_grid([tile for row in rows for tile in row], ncols=3)
        write_image(out_dir / "grid.png", grid)
        files["grid"] = str((final_dir / "grid.png").relative_to(run_dir))

    if n_frames:
        frame_rays = [_orbit_rays(images, c2w) for c2w in _orbit(config, images, n_frames)]
        frames_at = {}
        for index, out in _rendered(coarse, fine, config, render_opts, frame_rays):
            frames_at[index] = finite_for_display(out["rgb"])[0]
            if bar is not None:
                bar.update(1)
        frames = [frames_at[i] for i in sorted(frames_at)]
        suffix = ".gif" if eval_cfg.video_format == "gif" else ".mp4"
        written = save_video_or_gif(out_dir / f"orbit{suffix}", frames, fps=eval_cfg.video_fps)
        files["video"] = str((final_dir / written.name).relative_to(run_dir))
    if bar is not None:
        bar.close()
    geometry = evaluate_geometry(
        config, images, coarse, fine, occupancy, n_views=n_views, out_dir=out_dir
    )

    psnrs = [v["psnr"] for v in views]
    ssims = [v["ssim"] for v in views]
    pixels = n_views * images.width * images.height
    report = {
        "split": split,
        "checkpoint_step": step,
        "n_views": n_views,
        "mean": {"psnr": sum(psnrs) / n_views, "ssim": sum(ssims) / n_views},
        "baseline_constant_colour_psnr": (
            constant_colour_psnr(torch.stack(truths))
            if images.valid is None
            else _masked_constant_colour_psnr(images, n_views, background)
        ),
        # What a perfect model would score against Monte Carlo ground truth (None: no stderr
        # images, or downscaled images whose noise the full-size stderr does not describe).
        "noise_ceiling_psnr": (
            noise_psnr_ceiling(
                config.data.path, split, background, n_views, config.data.split_every
            )
            if config.data.downscale == 1
            else None
        ),
        "views": views,
        "geometry": geometry,
        "background": eval_cfg.background,
        "image_size": [images.width, images.height],
        "render_seconds": round(render_seconds, 3),
        "rays_per_second": round(pixels / max(render_seconds, 1e-9), 1),
        "files": files,
        "seed": config.seed,
        "config": config_to_dict(config),
        "environment": environment_info(),
    }
    return report


def report_summary(report: dict[str, Any]) -> str:
    """What ``nerf-eval`` prints of a report: the means, the floor and ceiling, the geometry."""
    mean = report["mean"]
    ceiling = report.get("noise_ceiling_psnr")
    line = (
        f"{report['split']}: PSNR {mean['psnr']:.2f} dB, SSIM {mean['ssim']:.4f} over "
        f"{report['n_views']} views (best constant colour: "
        f"{report['baseline_constant_colour_psnr']:.2f} dB"
        + ("" if ceiling is None else f", ground-truth noise ceiling: {ceiling:.2f} dB")
        + f"); report {report['path']}"
    )
    if report.get("geometry") is not None:
        from nerf.geometry.evaluation import summary_line

        line += "\n" + summary_line(report["geometry"])
    return line
