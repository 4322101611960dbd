"""Writing a rendered dataset in the Blender synthetic layout, atomically.

Layout of ``OUT_DIR`` (readable unchanged by NeRF tools that read the NeRF synthetic scenes)::

    transforms_{train,val,test}.json   camera_angle_x, frames[].file_path ("./train/r_0"),
                                       frames[].transform_matrix (camera-to-world, OpenGL);
                                       plus fl_x, fl_y, cx, cy, w, h, near, far, aabb
    train/r_0.png                      RGBA, 8-bit sRGB, straight alpha, transparent background
    train/r_0.exr                      RGBA float32 linear radiance, premultiplied (EXR convention)
    train/r_0_depth_z.exr              z-depth along the camera's -Z axis (channel Z; inf = miss)
    train/r_0_distance.exr             distance along the unit ray (channel Z; inf = miss)
    train/r_0_alpha.exr                alpha = 1 - transmittance (channel A)
    train/r_0_normal.exr               world-space unit normals of the first surface hit (RGB = XYZ;
                                       0 where no surface), only for scenes with surfaces
    train/r_0_stderr.exr               Monte Carlo standard error of r_0.exr's RGB (path tracing)
    dataset.json                       versions, wall time, settings
    (+ ground truth files written by the caller: scene.yaml, gaussians.json, density_grid.npz...)

The PNG colour is the radiance of the scene's content alone: the renderer callable returns colour
*premultiplied* by alpha with the environment seen through the volume removed (Blender's
``film_transparent``), and the writer divides by alpha before the sRGB encoding.

Nothing is written in place: everything goes into a hidden sibling folder, which replaces the
old dataset only once complete (old renamed to a backup, new renamed into place, backup
deleted). On any error or Ctrl-C the temporary folder is removed and the old dataset is intact.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from nerf import distributed
from nerf import io as nerf_io
from nerf.errors import DatasetError
from nerf.reference import native

from .procedural import derive_seed
from .rig import SPLITS, Rig
from .views import RayRender, RenderFn, ViewImages, render_view
from .workers import fork_available, shard_views, tile_views

__all__ = [
    "LAYOUTS",
    "DatasetError",
    "RayRender",
    "RenderFn",
    "ViewImages",
    "render_view",
    "write_dataset",
    "write_view",
]

MANIFEST = "dataset.json"


def write_view(folder: Path, stem: str, images: ViewImages) -> None:
    """Writes the PNG and EXRs of one view into ``folder`` (see the module docstring)."""
    straight = images.straight_rgb().clamp(0.0, 1.0)
    png = torch.cat([nerf_io.linear_to_srgb(straight), images.alpha[..., None]], dim=-1)
    nerf_io.write_image(folder / f"{stem}.png", png)
    nerf_io.write_image(
        folder / f"{stem}.exr", torch.cat([images.rgb, images.alpha[..., None]], dim=-1)
    )
    nerf_io.write_depth_exr(folder / f"{stem}_depth_z.exr", images.depth_z)
    nerf_io.write_depth_exr(folder / f"{stem}_distance.exr", images.distance)
    nerf_io.write_depth_exr(folder / f"{stem}_alpha.exr", images.alpha, channel="A")
    if images.normals is not None:
        nerf_io.write_image(folder / f"{stem}_normal.exr", images.normals)
    if images.rgb_error is not None:
        nerf_io.write_image(folder / f"{stem}_stderr.exr", images.rgb_error)


def _transforms(rig: Rig, split: str, aabb: Any) -> dict[str, Any]:
    views = rig.splits[split]
    k = views.intrinsics
    frames = [
        {"file_path": f"./{split}/r_{i}", "transform_matrix": pose.tolist()}
        for i, pose in enumerate(views.poses.to(torch.float64))
    ]
    return {
        "camera_angle_x": k.camera_angle_x,
        "fl_x": k.fx,
        "fl_y": k.fy,
        "cx": k.cx,
        "cy": k.cy,
        "w": k.width,
        "h": k.height,
        "near": rig.near,
        "far": rig.far,
        "aabb": [list(map(float, aabb[0])), list(map(float, aabb[1]))],
        "frames": frames,
    }


LAYOUTS = ("blender", "nerfstudio")
"""The layouts a dataset can be written in (:mod:`nerf.data.layouts` reads both)."""


def _layout_files(transforms: dict[str, dict[str, Any]], layout: str) -> dict[str, Any]:
    """The camera files of a dataset: one ``transforms_{split}.json`` per split (Blender), or one
    nerfstudio ``transforms.json``: the same intrinsics and bounds at the top level, a
    ``PINHOLE`` camera model, every frame with its image's extension, and the splits as
    ``{split}_filenames``."""
    if layout == "blender":
        return {f"transforms_{split}.json": content for split, content in transforms.items()}
    first = next(iter(transforms.values()))
    single: dict[str, Any] = {"camera_model": "PINHOLE"}
    single.update({k: v for k, v in first.items() if k != "frames"})
    single["frames"] = []
    for split, content in transforms.items():
        # A split whose camera differs from the first one's carries it per frame.
        own = {k: v for k, v in content.items() if k != "frames" and single.get(k) != v}
        names = []
        for frame in content["frames"]:
            name = frame["file_path"].removeprefix("./") + ".png"
            single["frames"].append({**own, **frame, "file_path": name})
            names.append(name)
        single[f"{split}_filenames"] = names
    return {"transforms.json": single}


def _check_destination(out_dir: Path, overwrite: bool) -> None:
    if not out_dir.exists() and not out_dir.is_symlink():
        if out_dir.parent.exists() and not out_dir.parent.is_dir():
            raise DatasetError(f"{out_dir}: {str(out_dir.parent)!r} is not a folder")
        return
    if not out_dir.is_dir() or out_dir.is_symlink():
        raise DatasetError(f"{out_dir}: exists and is not a folder; not replacing it")
    if not any(out_dir.iterdir()):
        return
    if not (out_dir / MANIFEST).is_file():
        raise DatasetError(
            f"{out_dir}: exists, is not empty and has no {MANIFEST}: not a dataset, not replacing it"
        )
    if not overwrite:
        raise DatasetError(
            f"{out_dir}: a dataset already exists there; pass --overwrite to replace it"
        )


def write_dataset(
    out_dir: str | os.PathLike,
    rig: Rig,
    render_fn: RenderFn | Mapping[str, RenderFn],
    *,
    aabb: Any,
    seed: int,
    chunk_rays: int = 8192,
    write_extras: Callable[[Path], None] | None = None,
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    pixel_samples: int | Mapping[str, int] = 1,
    depth_samples: int | None = None,
    layout: str = "blender",
    workers: int = 1,
) -> Path:
    """Renders every view of ``rig`` and writes the dataset to ``out_dir`` atomically.

    Args:
        out_dir: destination folder (missing parent folders are created).
        rig: cameras and near/far.
        render_fn: ``(rays, seed) -> RayRender`` (see :class:`RayRender`), or one per split
            (``{"train": ..., "val": ..., "test": ...}``).
        aabb: ``((3,), (3,))`` scene box, written as ``aabb``.
        seed: the render seed; view ``i`` of split ``s`` uses ``derive_seed(seed, s, i)``.
        chunk_rays: rays per ``render_fn`` call.
        write_extras: called with the temporary folder to add ground-truth files.
        metadata: extra entries for ``dataset.json`` (settings, versions).
        overwrite: replace an existing dataset (a folder holding ``dataset.json``).
        progress: show a tqdm bar over views on stderr.
        pixel_samples: rays per pixel through random points of it (see :func:`render_view`),
            or one count per split.
        depth_samples: at most this many of them give a pixel's distance and z-depth
            (:func:`render_view`); ``None``: all.
        layout: ``blender`` (``transforms_{split}.json``) or ``nerfstudio`` (one
            ``transforms.json`` listing the splits; :func:`_layout_files`).
        workers: processes rendering views in parallel, one intra-op thread each
            (:mod:`nerf.scene.workers`); the images do not depend on it.

    Returns:
        ``out_dir`` as a Path.

    Raises:
        DatasetError: ``out_dir`` exists and may not be replaced. Any error of ``render_fn`` or
            of the writers propagates after the temporary folder is removed; the previous
            dataset, if any, is untouched.
    """
    out_dir = Path(out_dir).absolute()
    group = distributed.current()

    def check() -> None:
        if not group.is_main:
            return  # rank 0 alone writes, into its own file system
        _check_destination(out_dir, overwrite)
        try:
            out_dir.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise DatasetError(f"{out_dir}: cannot create its parent folder: {error}") from None
        if layout not in LAYOUTS:
            raise DatasetError(
                f"{out_dir}: layout must be one of {', '.join(LAYOUTS)}, got {layout!r}"
            )

    distributed.agree(check, "checking the destination")
    start = time.perf_counter()
    split_times = dict.fromkeys(SPLITS, 0.0)
    transforms = {split: _transforms(rig, split, aabb) for split in SPLITS}
    tasks = [(split, index) for split in SPLITS for index in range(len(rig.splits[split]))]

    def rays_of(task: tuple[str, int]) -> int:
        samples = pixel_samples[task[0]] if isinstance(pixel_samples, Mapping) else pixel_samples
        intrinsics = rig.splits[task[0]].intrinsics
        return intrinsics.width * intrinsics.height * samples

    # The views with the most rays first (the evaluation splits' extra samples), so that the
    # processes run out of work together instead of one finishing a long view alone.
    tasks.sort(key=rays_of, reverse=True)

    def render_task(task: tuple[str, int]) -> tuple[ViewImages, float]:
        split, index = task
        views = rig.splits[split]
        split_render = render_fn[split] if isinstance(render_fn, Mapping) else render_fn
        samples = pixel_samples[split] if isinstance(pixel_samples, Mapping) else pixel_samples
        view_start = time.perf_counter()
        # A view renderer (the Mitsuba backend) renders whole views; a RenderFn batches of rays.
        whole_view = getattr(split_render, "render_view", None)
        images = (whole_view or functools.partial(render_view, split_render))(
            views.intrinsics,
            views.poses[index],
            derive_seed(seed, split, index),
            chunk_rays,
            samples,
            depth_samples,
        )
        return images, time.perf_counter() - view_start

    processes = group.world_size * (min(workers, len(tasks)) if fork_available() else 1)
    if not group.is_main:
        few = len(tasks) < 2 * group.world_size
        views = tile_views(render_task, tasks) if few else shard_views(render_task, tasks, workers)
        with contextlib.closing(views) as results:
            for _ in results:
                pass  # rank 0 receives the views
        distributed.barrier("waiting for rank 0 to write the dataset")
        return out_dir
    with nerf_io.atomic_folder(out_dir) as temp:
        for split in SPLITS:
            (temp / split).mkdir()
        bar = tqdm(total=len(tasks), unit="view", disable=not progress, dynamic_ncols=True)
        bar.set_description(f"rendering ({processes} process(es))")
        n_rays = 0
        few = group.distributed and len(tasks) < 2 * group.world_size  # share views' chunks
        results = (
            tile_views(render_task, tasks) if few else shard_views(render_task, tasks, workers)
        )
        with bar, contextlib.closing(results):
            for (split, index), (images, seconds) in results:
                write_view(temp / split, f"r_{index}", images)
                split_times[split] += seconds
                intrinsics = rig.splits[split].intrinsics
                n_rays += intrinsics.width * intrinsics.height
                elapsed = max(time.perf_counter() - start, 1e-9)
                bar.set_postfix_str(f"{n_rays / elapsed:,.0f} rays/s")
                bar.update(1)
        render_wall = time.perf_counter() - start
        for name, content in _layout_files(transforms, layout).items():
            (temp / name).write_text(json.dumps(content, indent=2) + "\n")
        if write_extras is not None:
            write_extras(temp)
        manifest = {
            "format": "blender_synthetic" if layout == "blender" else "nerfstudio",
            "generator": "nerf.scene",
            "render_seed": int(seed),
            "views": {s: len(rig.splits[s]) for s in SPLITS},
            "near": rig.near,
            "far": rig.far,
            "aabb": [list(map(float, aabb[0])), list(map(float, aabb[1]))],
            "wall_time_s": round(time.perf_counter() - start, 3),
            "render_time_s": {s: round(t, 3) for s, t in split_times.items()},
            "render_processes": processes,
            # The reference renderer's C volume walks (same estimators either way; speed only).
            "native_volume_walks": native.available(),
            "ranks_shared": "chunks of each view" if few else "views",
            **group.describe(),
            "rays_per_s": round(n_rays / max(render_wall, 1e-9), 1),
            "versions": _versions(),
            **(metadata or {}),
        }
        (temp / MANIFEST).write_text(json.dumps(manifest, indent=2, default=_json_default) + "\n")
    distributed.barrier("waiting for rank 0 to write the dataset")
    return out_dir


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray | torch.Tensor):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _versions() -> dict[str, str]:
    import platform

    import OpenImageIO
    import trimesh

    from nerf.runtime import package_version

    return {
        "nerf": package_version(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "trimesh": trimesh.__version__,
        "OpenImageIO": OpenImageIO.__version__,
    }
