"""One call from a scene YAML to a dataset folder: load, resolve, build, render, write.

:func:`make_dataset` is what ``nerf-make-scene`` runs. Besides the images (see
:mod:`nerf.scene.dataset`) it stores the scene's ground truth in the output folder:

* ``scene.yaml``: the resolved description (overrides applied, every seed explicit); rendering
  it again gives the same dataset.
* ``gaussians.json``: the analytic parameters of every Gaussian-mixture volume.
* ``density_grid.npz``: the total extinction ``sigma_t`` of all volumes sampled on a regular grid
  over the scene box (``density`` ``(R, R, R)`` indexed ``[ix, iy, iz]`` at the points
  ``linspace(bbox_min, bbox_max, R)`` per axis, plus ``bbox``).
* ``surfaces.ply``: the world-space triangle meshes of all surfaces, merged.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import trimesh

from nerf import distributed

from .build import BuiltScene, build_scene, make_render_fn
from .dataset import write_dataset
from .description import (
    SceneDescription,
    load_scene_description,
    resolve,
    scene_to_dict,
    scene_to_yaml,
)
from .mitsuba import MitsubaViews
from .rig import make_rig
from .views import RenderFn
from .workers import available_workers

__all__ = ["density_grid", "make_dataset", "write_ground_truth"]


def density_grid(built: BuiltScene, resolution: int, chunk: int = 65536) -> np.ndarray:
    """Total extinction on the ``resolution^3`` grid of ``linspace`` points over the scene box.

    Returns:
        ``(R, R, R)`` float32, indexed ``[ix, iy, iz]``.
    """
    lo, hi = (torch.tensor(c, dtype=torch.float64) for c in built.description.bbox)
    axes = [
        torch.linspace(lo[i].item(), hi[i].item(), resolution, dtype=torch.float64)
        for i in range(3)
    ]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    values = torch.cat([built.density(points[i : i + chunk]) for i in range(0, len(points), chunk)])
    return values.reshape(resolution, resolution, resolution).to(torch.float32).numpy()


def write_ground_truth(built: BuiltScene, folder: Path) -> list[str]:
    """Writes scene.yaml, gaussians.json, density_grid.npz and surfaces.ply (where they apply).

    Returns:
        The names of the files written.
    """
    description = built.description
    written = ["scene.yaml"]
    header = (
        f"# Resolved scene description of {description.name!r} (seed {description.seed}):\n"
        "# every default and seed is explicit; `nerf-make-scene scene.yaml OUT` renders it again.\n"
    )
    (folder / "scene.yaml").write_text(header + scene_to_yaml(description))
    if built.blobs:
        volumes = [
            {
                "volume": index,
                "centers": blobs.centers.tolist(),
                "radii": blobs.radii.tolist(),
                "peak_densities": blobs.peak_densities.tolist(),
                "colors": blobs.colors.tolist(),
            }
            for index, blobs in built.blobs
        ]
        data = {
            "density": "sigma(x) = sum_k peak_densities[k] * exp(-|x - centers[k]|^2 / (2 radii[k]^2))",
            "volumes": volumes,
        }
        (folder / "gaussians.json").write_text(json.dumps(data, indent=2) + "\n")
        written.append("gaussians.json")
    if built.media:
        grid = density_grid(built, description.ground_truth.density_resolution)
        np.savez_compressed(
            folder / "density_grid.npz",
            density=grid,
            bbox=np.asarray(description.bbox, dtype=np.float64),
        )
        written.append("density_grid.npz")
    if built.meshes:
        merged = trimesh.util.concatenate(built.meshes)
        merged.export(folder / "surfaces.ply")
        written.append("surfaces.ply")
    return written


def make_dataset(
    scene_yaml: str | os.PathLike | SceneDescription,
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    resolution: int | None = None,
    spp: int | None = None,
    views: dict[str, int] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    render_fn: Callable[[BuiltScene], RenderFn] | None = None,
    layout: str = "blender",
    workers: int | None = None,
    backend: str | None = None,
) -> Path:
    """Renders the dataset of a scene file into ``out_dir`` (atomically).

    Args:
        scene_yaml: the scene file (or an already loaded description).
        out_dir: destination folder; an existing dataset is replaced only with ``overwrite``.
        seed, resolution, spp, views, backend: overrides of the file's values
            (``backend``: ``render.backend``).
        overwrite: replace an existing dataset.
        progress: show a progress bar.
        render_fn: builds the renderer callable from the built scene (default
            :func:`nerf.scene.build.make_render_fn`); for tests.
        layout: ``blender`` or ``nerfstudio`` (:func:`nerf.scene.dataset.write_dataset`).
        workers: processes rendering views in parallel, one thread each (``None``: one per CPU
            core this process may use); the dataset does not depend on it.

    Returns:
        The dataset folder.

    Raises:
        SceneError: the scene file is missing or invalid, or an override is.
        DatasetError: ``out_dir`` exists and may not be replaced.
    """

    def load() -> tuple[SceneDescription, BuiltScene]:
        if isinstance(scene_yaml, SceneDescription):
            loaded = scene_yaml
        else:
            loaded = load_scene_description(scene_yaml)
        loaded = resolve(
            loaded, seed=seed, resolution=resolution, spp=spp, views=views, backend=backend
        )
        return loaded, build_scene(loaded)

    # In a torchrun job every rank loads the scene; a bad file is reported once, by rank 0.
    description, built = distributed.agree(load, "loading the scene")
    rig = make_rig(description.camera, description.bbox, description.seed)
    settings_render = description.render
    pixel_samples = settings_render.pixel_samples
    if pixel_samples is None:
        # Path tracing: every path through its own point of the pixel.
        pixel_samples = 0 if settings_render.integrator == "path" else 1
    if render_fn is not None:
        renderer = render_fn(built)
    else:
        # The samples per pixel are split among the pixel's rays (at least one path each).
        eval_spp = eval_total = settings_render.eval_spp or 4 * settings_render.spp
        if pixel_samples == 0:
            samples = {"train": settings_render.spp, "val": eval_spp, "test": eval_spp}
            train_spp = eval_spp = 1
        else:
            samples = pixel_samples
            train_spp = max(1, math.ceil(settings_render.spp / pixel_samples))
            eval_spp = max(1, math.ceil(eval_spp / pixel_samples))
        if settings_render.backend == "mitsuba":
            train = MitsubaViews(
                built.scene,
                spp=settings_render.spp,
                max_depth=settings_render.max_depth,
                tolerance=settings_render.tolerance,
                name=description.name or "the scene",
            )
            evaluation = train.with_spp(eval_total)  # one translated scene for every split
            renderer = {"train": train, "val": evaluation, "test": evaluation}
        else:
            renderer = {
                "train": make_render_fn(built, spp=train_spp),
                "val": make_render_fn(built, spp=eval_spp),
                "test": make_render_fn(built, spp=eval_spp),
            }
    settings = scene_to_dict(description)
    metadata = {
        "scene": description.name,
        "seed": description.seed,
        "settings": {"render": settings["render"], "camera": settings["camera"]},
        "pixel_samples": "spp" if pixel_samples == 0 else pixel_samples,
        "ground_truth": [],
        "renderer": settings_render.backend,
    }
    if settings_render.backend == "mitsuba" and render_fn is None:
        metadata["mitsuba"] = importlib.metadata.version("mitsuba")

    def extras(folder: Path) -> None:
        metadata["ground_truth"] = write_ground_truth(built, folder)

    return write_dataset(
        out_dir,
        rig,
        renderer,
        aabb=description.bbox,
        seed=description.render.seed,
        chunk_rays=description.render.chunk_rays,
        write_extras=extras,
        metadata=metadata,
        overwrite=overwrite,
        progress=progress,
        pixel_samples=samples if render_fn is None else max(pixel_samples, 1),
        depth_samples=settings_render.depth_samples if render_fn is None else None,
        layout=layout,
        workers=available_workers() if workers is None else workers,
    )
