"""Scoring a trained run's geometry against a dataset's exact ground truth.

:func:`evaluate_geometry` is what ``nerf-eval`` adds to ``metrics.json`` under ``geometry``
(and ``nerf-bench`` to each run's record): per view and mean depth, opacity, normal and floater
metrics of the rendered views, the Chamfer distance and F-score of the exported mesh against
``surfaces.ply``, and the density errors inside a medium's support. What a dataset lacks is not
scored and the ``notes`` say so (public datasets such as the NeRF synthetic scenes carry no
geometry at all). The definitions are :func:`nerf.geometry.metrics.conventions`, stored in
the report.

The mesh is the one ``nerf-export --mesh`` writes by default (:mod:`nerf.geometry.mesh`): the
final pass's field sampled on a grid of :data:`EVAL_MESH_RESOLUTION` points per axis over the
scene box, iso-surface at the density of one occupancy-marching step of opacity
``occupancy.grid.alpha_threshold``; no crop and no component removal, so floaters count.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from nerf.config import Config
from nerf.data import ImageSet
from nerf.fields.protocol import RadianceField
from nerf.geometry.mesh import (
    colour_vertices,
    extract_mesh,
    level_from_alpha,
    sample_density,
    write_mesh,
)
from nerf.geometry.metrics import (
    MARGIN_FRACTION,
    TAU_FRACTION,
    conventions,
    density_errors,
    depth_errors,
    floater_fraction,
    normal_errors,
    opacity_errors,
    surface_distances,
)
from nerf.geometry.truth import load_density_truth, load_surfaces, load_view_truth
from nerf.io import write_image
from nerf.render.geometry import default_normal_step, render_image_geometry
from nerf.render.image import density_fn
from nerf.render.occupancy import OccupancyGrid
from nerf.train.state import scene_aabb

__all__ = ["EVAL_MESH_RESOLUTION", "default_level", "evaluate_geometry", "summary_line"]

EVAL_MESH_RESOLUTION = 128
"""Grid points per axis of the mesh scored by ``nerf-eval``."""

_MEAN_KEYS = (
    "depth_rmse",
    "depth_abs_rel",
    "depth_delta_1.25",
    "opacity_iou",
    "opacity_mae",
    "normal_error_deg",
    "floater_fraction",
)


def default_level(config: Config) -> tuple[float, str]:
    """The default iso-level of a run's mesh and how it was derived.

    ``-log(1 - alpha_threshold) / step_size`` with the config's ``occupancy.grid.alpha_threshold``
    and ``step_size = |box diagonal| / occupancy.grid.n_steps`` (whether or not the run marches
    an occupancy grid: the density of one marching step below which space counts as empty).
    """
    grid = config.occupancy.grid
    box = torch.tensor(scene_aabb(config), dtype=torch.float64)
    step = float((box[3:] - box[:3]).norm()) / grid.n_steps
    level = level_from_alpha(grid.alpha_threshold, step)
    return level, f"-log(1 - {grid.alpha_threshold:g}) / ({step:.4g} = |diagonal| / {grid.n_steps})"


def _diagonal(config: Config) -> float:
    box = torch.tensor(scene_aabb(config), dtype=torch.float64)
    return float((box[3:] - box[:3]).norm())


def _view_metrics(out: dict[str, torch.Tensor], truth) -> dict[str, Any]:
    depth = depth_errors(out["depth"], out["opacity"], truth.distance, truth.alpha)
    opacity = opacity_errors(out["opacity"], truth.alpha)
    record: dict[str, Any] = {
        "depth_rmse": depth["rmse"],
        "depth_abs_rel": depth["abs_rel"],
        "depth_delta_1.25": depth["delta_1.25"],
        "depth_pixels": depth["pixels"],
        "opacity_iou": opacity["iou"],
        "opacity_mae": opacity["mae"],
        "normal_error_deg": None,
        "floater_fraction": None,
    }
    if truth.normals is not None:
        normals = normal_errors(out["normals"], out["opacity"], truth.normals, truth.alpha)
        record["normal_error_deg"] = normals["mean_deg"]
        record["normal_pixels"] = normals["pixels"]
        record["floater_fraction"] = floater_fraction(out["front_weight"], out["weight"])
    return record


def _means(views: list[dict[str, Any]]) -> dict[str, float | None]:
    means = {}
    for key in _MEAN_KEYS:
        values = [v[key] for v in views if v.get(key) is not None]
        means[key] = sum(values) / len(values) if values else None
    return means


def evaluate_geometry(
    config: Config,
    images: ImageSet,
    coarse: RadianceField,
    fine: RadianceField | None,
    occupancy: OccupancyGrid | None,
    *,
    n_views: int,
    out_dir: Path | None = None,
    mesh_resolution: int = EVAL_MESH_RESOLUTION,
    progress: bool = False,
) -> dict[str, Any]:
    """Scores the geometry of the first ``n_views`` views of ``images`` and of the whole field.

    Args:
        config: the run's config (``data.path`` is the dataset with the ground truth).
        images: the split scored (its name finds the ground-truth files).
        coarse, fine, occupancy: the trained fields, as :func:`nerf.train.load_trained` gives.
        n_views: how many of the split's views.
        out_dir: where to write ``normal_NNN.png``, ``mesh.ply`` and ``geometry.png`` (``None``:
            nothing is written).
        mesh_resolution: grid points per axis of the scored mesh.
        progress: progress bars on stderr.

    Returns:
        ``{"available", "notes", "conventions", "mean", "views", "surface", "media"}``; absent
        ground truth gives ``None`` entries and a note.
    """
    root = Path(config.data.path)
    diagonal = _diagonal(config)
    margin, tau = MARGIN_FRACTION * diagonal, TAU_FRACTION * diagonal
    notes: list[str] = []
    truths = None
    if config.data.downscale != 1:
        notes.append("images downscaled: the full-size ground-truth EXRs are not compared")
    else:
        truths = load_view_truth(root, images.name, n_views, split_every=config.data.split_every)
        if truths is not None and tuple(truths[0].alpha.shape) != (images.height, images.width):
            notes.append("ground-truth EXRs differ in size from the images: not compared")
            truths = None
    if truths is None and config.data.downscale == 1:
        notes.append(
            "no per-view ground truth (r_N_distance.exr, r_N_alpha.exr): depth, opacity, normals "
            "and floaters are not scored (public datasets such as NeRF synthetic have none)"
        )
    elif truths is not None and truths[0].normals is None:
        notes.append("no surfaces (no r_N_normal.exr): normals and floaters are not scored")
    final = fine if fine is not None else coarse
    eval_cfg = config.eval
    views: list[dict[str, Any]] = []
    if truths is not None:
        step = default_normal_step(scene_aabb(config))
        for index, truth in enumerate(truths):
            out = render_image_geometry(
                coarse,
                fine,
                images.rays(index),
                config.render,
                normal_step=step,
                surface_distance=truth.first_surface,
                margin=margin,
                background=eval_cfg.background,
                chunk=eval_cfg.chunk,
                bf16=config.train.bf16,
                occupancy=occupancy,
                marching=config.occupancy,
            )
            views.append({"index": index, **_view_metrics(out, truth)})
            if out_dir is not None and eval_cfg.save_images:
                shown = torch.where(out["opacity"][..., None] > 0.5, 0.5 + 0.5 * out["normals"], 1)
                write_image(out_dir / f"normal_{index:03d}.png", shown.clamp(0, 1))

    surface = None
    true_mesh = load_surfaces(root)
    if true_mesh is None:
        notes.append("no surfaces.ply: Chamfer distance and F-score are not scored")
    else:
        surface = _score_mesh(config, final, true_mesh, tau, mesh_resolution, out_dir, progress)

    media = None
    density_truth = load_density_truth(root)
    if density_truth is None:
        notes.append("no density_grid.npz or gaussians.json: media density is not scored")
    else:
        points, true_sigma, source = density_truth
        sigma = _density_at(density_fn(final, config.train.bf16), points)
        media = {"source": source, **density_errors(sigma, true_sigma)}

    return {
        "available": {
            "views": truths is not None,
            "surfaces": true_mesh is not None,
            "media": density_truth is not None,
        },
        "notes": notes,
        "conventions": {**conventions(), "margin": margin, "tau": tau},
        "mean": _means(views),
        "views": views,
        "surface": surface,
        "media": media,
    }


@torch.inference_mode()
def _density_at(density, points: torch.Tensor, chunk: int = 1 << 17) -> torch.Tensor:
    parts = [density(points[i : i + chunk]).float() for i in range(0, len(points), chunk)]
    return torch.cat(parts) if parts else torch.zeros(0)


def _score_mesh(config, field, true_mesh, tau, resolution, out_dir, progress) -> dict[str, Any]:
    level, derivation = default_level(config)
    box = scene_aabb(config)
    grid = sample_density(
        density_fn(field, config.train.bf16), [box[:3], box[3:]], resolution, progress=progress
    )
    record: dict[str, Any] = {"level": level, "level_from": derivation, "resolution": resolution}
    try:
        mesh = extract_mesh(grid, level)
    except ValueError as error:
        return {**record, "error": str(error), "chamfer": None, "fscore": None}
    scores = surface_distances(mesh, true_mesh, tau)
    scores.pop("distances"), scores.pop("points")
    record.update(scores, faces=len(mesh.faces), area=float(mesh.area))
    if out_dir is not None:
        from nerf.geometry.figure import plot_surface_comparison

        colour_vertices(mesh, field)
        write_mesh(mesh, out_dir / "mesh.ply")
        plot_surface_comparison(
            true_mesh,
            mesh,
            tau,
            out_dir / "geometry.png",
            title=f"Chamfer {scores['chamfer']:.4f}, F-score@{tau:.3g} {scores['fscore']:.3f}",
        )
        record["files"] = {"mesh": "mesh.ply", "figure": "geometry.png"}
    return record


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summary_line(geometry: dict[str, Any]) -> str:
    """One line of the geometry scores (``nerf-eval``'s output), or the reason there are none."""
    mean, surface, media = geometry["mean"], geometry.get("surface"), geometry.get("media")
    parts = []
    if geometry["available"]["views"]:
        parts.append(
            f"depth RMSE {_fmt(mean['depth_rmse'], '.4f')}, opacity IoU "
            f"{_fmt(mean['opacity_iou'], '.3f')}"
        )
        if mean["normal_error_deg"] is not None:
            parts.append(f"normal error {mean['normal_error_deg']:.1f} deg")
        if mean["floater_fraction"] is not None:
            parts.append(f"floaters {100 * mean['floater_fraction']:.2f} %")
    if surface is not None:
        parts.append(
            f"Chamfer {_fmt(surface.get('chamfer'), '.4f')}, F-score "
            f"{_fmt(surface.get('fscore'), '.3f')}"
        )
    if media is not None:
        parts.append(f"density relative error {media['relative']:.3f}")
    return "geometry: " + ("; ".join(parts) if parts else "no ground truth in the dataset")
