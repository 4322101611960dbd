"""Export of a trained run's geometry: a mesh, a coloured point cloud, the density grid.

``export_run(RUN, ...)`` (the ``nerf-export RUN`` command) reads ``RUN/config.yaml`` and
``RUN/checkpoint.pt`` and writes, each atomically (temporary file, then rename):

* ``mesh``: the iso-surface of the density of the field that renders the final pass, sampled
  on ``resolution^3`` grid points over the scene box (:mod:`nerf.geometry.mesh`), at ``level``:
  ``"auto"`` -- the density of one occupancy-marching step of opacity
  ``occupancy.grid.alpha_threshold`` (:func:`nerf.geometry.default_level`); ``"opacity"`` -- the
  level whose silhouettes best match the test views' ground-truth alpha
  (:func:`nerf.geometry.level_matching_opacity`); or a density. Optionally cropped to the run's
  occupancy grid (density 0 in its empty cells) and without the connected components of fewer
  than ``min_component`` faces. Vertex colours are the field's colour seen along the negative
  normal. ``.ply``, ``.obj`` or ``.glb`` by the suffix.
* ``points``: a ``.ply`` point cloud: the expected-termination points ``o + depth d`` of the
  pixels of the ``split`` views (``all``: every split) whose rendered opacity exceeds
  ``min_opacity``, coloured by the rendered colour un-premultiplied (``rgb / opacity`` over
  black).
* ``density``: the sampled grid as ``.npz`` (``density (R, R, R)`` indexed ``[ix, iy, iz]``,
  ``bbox``, ``level``): the layout of a dataset's ``density_grid.npz``.

Arguments are checked before anything is computed; a bad one raises
:class:`nerf.errors.ExportError` (``nerf-export`` prints it on one line and exits with 2) and
nothing is written.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nerf.config import load_config
from nerf.data import load_split
from nerf.data.layouts import has_split
from nerf.errors import ExportError, RunFolderError
from nerf.geometry import (
    MESH_SUFFIXES,
    colour_vertices,
    default_level,
    extract_mesh,
    level_matching_opacity,
    remove_small_components,
    sample_density,
    write_mesh,
    write_point_cloud,
)
from nerf.render.image import density_fn, render_image
from nerf.train.checkpoint import load_trained
from nerf.train.state import scene_aabb

__all__ = ["MAX_RESOLUTION", "SPLITS", "export_run"]

MAX_RESOLUTION = 1024
"""Grid points per axis at most (1024^3 float32 densities are 4 GiB)."""
SPLITS = ("test", "val", "train", "all")
"""The ``points`` views: one split, or every split the dataset has."""


def _output(path: str | os.PathLike | None, suffixes: tuple[str, ...], what: str) -> Path | None:
    if path is None:
        return None
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ExportError(f"{path}: {what} must end in {' or '.join(suffixes)}")
    if not path.parent.is_dir():
        raise ExportError(f"{path}: folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise ExportError(f"{path}: is a folder")
    return path


def _parse_level(level: str | float) -> str | float:
    if level in ("auto", "opacity"):
        return level
    try:
        value = float(level)
    except (TypeError, ValueError):
        raise ExportError(f"level must be auto, opacity or a density > 0, got {level!r}") from None
    if not value > 0 or not np.isfinite(value):
        raise ExportError(f"level must be auto, opacity or a density > 0, got {level!r}")
    return value


def _check_arguments(mesh, points, density, resolution, level, min_component, split, opacity):
    outputs = {
        "mesh": _output(mesh, MESH_SUFFIXES, "--mesh"),
        "points": _output(points, (".ply",), "--points"),
        "density": _output(density, (".npz",), "--density"),
    }
    given = [p.resolve() for p in outputs.values() if p is not None]
    if not given:
        raise ExportError("nothing to export: give --mesh, --points and/or --density")
    if len(set(given)) != len(given):
        raise ExportError("--mesh, --points and --density must be different files")
    if not 2 <= resolution <= MAX_RESOLUTION:
        raise ExportError(f"resolution must be in [2, {MAX_RESOLUTION}], got {resolution}")
    if min_component < 0:
        raise ExportError(f"min-component must be >= 0 faces, got {min_component}")
    if split not in SPLITS:
        raise ExportError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not 0 <= opacity < 1:
        raise ExportError(f"min-opacity must be in [0, 1), got {opacity}")
    return outputs, _parse_level(level)


def export_run(
    run_dir: str | os.PathLike,
    *,
    mesh: str | os.PathLike | None = None,
    points: str | os.PathLike | None = None,
    density: str | os.PathLike | None = None,
    resolution: int = 256,
    level: str | float = "auto",
    crop: bool = False,
    min_component: int = 0,
    split: str = "test",
    min_opacity: float = 0.5,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Writes the requested exports of a run (see the module docstring).

    Args:
        run_dir: a run folder written by ``nerf-train``.
        mesh, points, density: output files (``None``: not exported; at least one).
        resolution: grid points per axis of the density (mesh and density).
        level: ``"auto"``, ``"opacity"`` or a density (1 / scene unit).
        crop: zero the density outside the run's occupied occupancy cells.
        min_component: drop mesh components of fewer faces (0: keep all).
        split: the views of the point cloud (``all``: every split).
        min_opacity: the point cloud keeps pixels of rendered opacity above this.
        progress: progress bars on stderr.
        echo: one-line messages (default: stderr).

    Returns:
        ``{"mesh": {...}, "points": {...}, "density": {...}}`` for what was written.

    Raises:
        nerf.errors.UserError: bad arguments, run folder, checkpoint or dataset; nothing is
            written then.
    """
    echo = echo or (lambda message: print(message, file=sys.stderr))
    outputs, level = _check_arguments(
        mesh, points, density, resolution, level, min_component, split, min_opacity
    )
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise RunFolderError(f"{run_dir}: no config.yaml (not a run folder of nerf-train)")
    config = load_config(run_dir / "config.yaml")
    coarse, fine, occupancy, _ = load_trained(run_dir, config)
    if crop and occupancy is None:
        raise ExportError(f"{run_dir}: --crop needs a run with an occupancy grid")
    data = config.data
    options = {
        "downscale": data.downscale,
        "max_memory_gb": data.max_memory_gb,
        "split_every": data.split_every,
    }
    level_images = None
    if outputs["mesh"] is not None and level == "opacity":
        level_images = load_split(data.path, data.test_split, **options)
        if not level_images.has_alpha:
            raise ExportError(f"{data.path}: --level opacity needs images with alpha")
    point_splits = []
    if outputs["points"] is not None:
        names = ("train", "val", "test") if split == "all" else (split,)
        point_splits = [
            n for n in names if has_split(Path(data.path), n, split_every=data.split_every)
        ]
        if not point_splits:
            raise ExportError(f"{data.path}: the dataset has no {split} split")

    final = fine if fine is not None else coarse
    result: dict[str, Any] = {}
    writes: list[Callable[[], object]] = []  # run once everything is computed
    box = scene_aabb(config)
    if outputs["mesh"] is not None or outputs["density"] is not None:
        keep = occupancy.is_occupied if crop else None
        grid = sample_density(
            density_fn(final, config.train.bf16),
            [box[:3], box[3:]],
            resolution,
            progress=progress,
            keep=keep,
        )
        if level == "auto":
            value, derivation = default_level(config)
        elif level == "opacity":
            n = min(len(level_images), 8)
            value, iou = level_matching_opacity(
                grid,
                [level_images.rays(i) for i in range(n)],
                [level_images.alpha[i] for i in range(n)],
            )
            derivation = f"best silhouette IoU {iou:.3f} with the alpha of {n} test views"
        else:
            value, derivation = float(level), "given"
        if outputs["mesh"] is not None:
            surface = _mesh(grid, value, final, min_component, outputs["mesh"])
            writes.append(lambda: write_mesh(surface, outputs["mesh"]))
            result["mesh"] = {
                "path": str(outputs["mesh"]),
                "vertices": len(surface.vertices),
                "faces": len(surface.faces),
                "level": value,
                "level_from": derivation,
            }
        if outputs["density"] is not None:
            writes.append(lambda: grid.save(outputs["density"], level=np.float64(value)))
            result["density"] = {"path": str(outputs["density"]), "resolution": resolution}
    if outputs["points"] is not None:
        cloud, rgb = _points(
            config, coarse, fine, occupancy, point_splits, options, min_opacity, progress
        )
        if len(cloud) == 0:
            raise ExportError(f"{outputs['points']}: no pixel has opacity above {min_opacity}")
        writes.append(lambda: write_point_cloud(cloud, rgb, outputs["points"]))
        result["points"] = {"path": str(outputs["points"]), "points": len(cloud)}
        result["points"]["splits"] = point_splits
    for write in writes:
        write()
    if "mesh" in result:
        record = result["mesh"]
        echo(
            f"nerf-export: mesh of {record['faces']} faces at level {record['level']:.4g} "
            f"({record['level_from']}) -> {record['path']}"
        )
    if "density" in result:
        echo(f"nerf-export: density grid {resolution}^3 -> {outputs['density']}")
    if "points" in result:
        echo(f"nerf-export: {result['points']['points']} points -> {outputs['points']}")
    return result


def _mesh(grid, level, field, min_component, path):
    try:
        mesh = extract_mesh(grid, level)
    except ValueError as error:
        raise ExportError(f"{path}: {error}") from None
    mesh = remove_small_components(mesh, min_component)
    if len(mesh.faces) == 0:
        raise ExportError(f"{path}: no faces left after --min-component {min_component}")
    return colour_vertices(mesh, field)


def _points(
    config, coarse, fine, occupancy, splits, options, min_opacity, progress
) -> tuple[np.ndarray, np.ndarray]:
    render_opts = {
        "background": "black",
        "chunk": config.eval.chunk,
        "bf16": config.train.bf16,
        "occupancy": occupancy,
        "marching": config.occupancy,
    }
    clouds, colours = [], []
    views = [(name, load_split(config.data.path, name, **options)) for name in splits]
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(images) for _, images in views)
        bar = tqdm(total=total, desc="points", unit="view", file=sys.stderr, dynamic_ncols=True)
    for _, images in views:
        for index in range(len(images)):
            rays = images.rays(index).reshape(-1)
            out = render_image(coarse, fine, rays, config.render, **render_opts)
            keep = out["opacity"] > min_opacity
            opacity = out["opacity"][keep, None]
            clouds.append(rays.origins[keep] + out["depth"][keep, None] * rays.directions[keep])
            colours.append(out["rgb"][keep] / opacity.clamp_min(1e-6))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    cloud = torch.cat(clouds).double().numpy()
    rgb = torch.cat(colours).clamp(0, 1).double().numpy()
    return cloud, rgb
