"""The geometric ground truth a dataset written by ``nerf-make-scene`` carries.

Per view, next to each image ``r_N`` (see :mod:`nerf.scene.dataset`): ``r_N_distance.exr``
(expected ray distance, channel Z, ``inf`` where empty), ``r_N_alpha.exr`` (channel A) and, for
scenes with surfaces, ``r_N_normal.exr`` (world-space unit normals facing the camera, 0 where no
surface is hit). For the scene: ``surfaces.ply`` (the meshes, merged), ``density_grid.npz``
(``density (R, R, R)`` on ``linspace`` points over ``bbox``) and ``gaussians.json`` (the
analytic mixture). Public datasets (the NeRF synthetic scenes) have none of these: every loader
returns ``None`` then.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nerf.data.layouts import IMAGE_SUFFIXES, split_source
from nerf.errors import DatasetError
from nerf.geometry.mesh import grid_points
from nerf.io import read_depth_exr, read_image

__all__ = [
    "ViewTruth",
    "gaussian_mixture_density",
    "load_density_truth",
    "load_surfaces",
    "load_view_truth",
]


@dataclass
class ViewTruth:
    """The geometry of one view.

    Attributes:
        distance: ``(H, W)`` expected ray distance (``inf`` where nothing is hit).
        alpha: ``(H, W)`` opacity.
        normals: ``(H, W, 3)`` unit normals of the first surface (0 where none), or ``None``
            for scenes without surfaces.
        first_surface: ``(H, W)`` distance of the first surface (``inf`` where none), or
            ``None`` without surfaces: the distance where a surface is hit with opacity 1.
    """

    distance: torch.Tensor
    alpha: torch.Tensor
    normals: torch.Tensor | None

    @property
    def first_surface(self) -> torch.Tensor | None:
        if self.normals is None:
            return None
        surface = (self.normals.norm(dim=-1) > 0.5) & torch.isfinite(self.distance)
        return torch.where(surface, self.distance, torch.inf)


def _stem(root: Path, frame: dict) -> Path:
    stem = root / frame.get("file_path", "")
    return stem.with_suffix("") if stem.suffix.lower() in IMAGE_SUFFIXES else stem


def load_view_truth(
    root: str | os.PathLike,
    split: str,
    n_views: int | None = None,
    *,
    split_every: int = 8,
) -> list[ViewTruth] | None:
    """The ground-truth geometry of the first ``n_views`` views of ``split``, or ``None`` when
    a view lacks its distance or alpha EXR (normals are optional: scenes without surfaces)."""
    root = Path(root)
    try:
        frames = split_source(root, split, split_every=split_every).frames[:n_views]
    except DatasetError:
        return None
    views = []
    for frame in frames:
        stem = _stem(root, frame)
        distance_file, alpha_file = Path(f"{stem}_distance.exr"), Path(f"{stem}_alpha.exr")
        normal_file = Path(f"{stem}_normal.exr")
        if not (distance_file.is_file() and alpha_file.is_file()):
            return None
        normals = read_image(normal_file)[..., :3] if normal_file.is_file() else None
        views.append(
            ViewTruth(
                read_depth_exr(distance_file, channel="Z"),
                read_depth_exr(alpha_file, channel="A"),
                normals,
            )
        )
    return views or None


def load_surfaces(root: str | os.PathLike):
    """``surfaces.ply`` as a :class:`trimesh.Trimesh`, or ``None`` when the dataset has none."""
    import trimesh

    path = Path(root) / "surfaces.ply"
    if not path.is_file():
        return None
    mesh = trimesh.load(path, force="mesh", process=False)
    if len(mesh.faces) == 0:
        raise DatasetError(f"{path}: the ground-truth surface file holds no faces")
    return mesh


def gaussian_mixture_density(data: dict, points: torch.Tensor) -> torch.Tensor:
    """``sigma(x) = sum_k a_k exp(-|x - c_k|^2 / (2 r_k^2))`` of a ``gaussians.json`` content at
    ``points (N, 3)``, float64 ``(N,)``."""
    points = points.to(torch.float64)
    sigma = torch.zeros(points.shape[0], dtype=torch.float64)
    for volume in data["volumes"]:
        centres = torch.tensor(volume["centers"], dtype=torch.float64)  # (K, 3)
        radii = torch.tensor(volume["radii"], dtype=torch.float64)
        peaks = torch.tensor(volume["peak_densities"], dtype=torch.float64)
        for c, r, a in zip(centres, radii, peaks, strict=True):
            sigma += a * torch.exp(-((points - c) ** 2).sum(-1) / (2.0 * r * r))
    return sigma


def load_density_truth(
    root: str | os.PathLike, resolution: int = 64
) -> tuple[torch.Tensor, torch.Tensor, str] | None:
    """Ground-truth density at points: ``(points (N, 3) float32, sigma (N,) float64, source)``.

    From ``density_grid.npz`` (its own points) when present, else from ``gaussians.json`` on a
    ``resolution^3`` grid over the ``bbox`` of ``scene.yaml`` (or ``[-1.5, 1.5]^3``); ``None``
    when the dataset holds neither (no media, or not a generated dataset).
    """
    root = Path(root)
    grid_file, gaussians_file = root / "density_grid.npz", root / "gaussians.json"
    if grid_file.is_file():
        with np.load(grid_file) as data:
            sigma = np.asarray(data["density"], dtype=np.float64)
            bbox = np.asarray(data["bbox"], dtype=np.float64).reshape(2, 3)
        points = grid_points(bbox, sigma.shape[0])
        return points, torch.from_numpy(sigma.reshape(-1)), "density_grid.npz"
    if gaussians_file.is_file():
        data = json.loads(gaussians_file.read_text())
        bbox = np.array([[-1.5] * 3, [1.5] * 3])
        scene_file = root / "scene.yaml"
        if scene_file.is_file():
            import yaml

            scene = yaml.safe_load(scene_file.read_text()) or {}
            if "bbox" in scene:
                bbox = np.asarray(scene["bbox"], dtype=np.float64).reshape(2, 3)
        points = grid_points(bbox, resolution)
        return points, gaussian_mixture_density(data, points), "gaussians.json"
    return None
