"""Meshes and point clouds from a trained field: density on a grid, iso-surface, colours, files.

The density is sampled at the ``R^3`` points ``linspace(lo, hi, R)`` per axis over the scene box
(indexed ``[ix, iy, iz]``, the layout of a dataset's ``density_grid.npz``), in chunks. The
surface is the iso-surface ``sigma = level`` found by :func:`skimage.measure.marching_cubes`,
the grid padded by one layer of zero density so that surfaces cut by the box close there.

The default level (:func:`level_from_alpha`) is the density at which one occupancy-marching
step has opacity ``alpha_threshold``: ``sigma = -log(1 - alpha_threshold) / step_size`` with
``step_size = |box diagonal| / n_steps`` -- the density below which the occupancy grid calls
space empty. :func:`level_matching_opacity` instead picks the level whose silhouettes best match
the ground-truth opacity of some views.

Vertex colours are the field's colour at each vertex seen head-on from outside: the view
direction is the negative outward vertex normal. Colours are stored as the field gives them
(the sRGB-encoded values of the training images), 8 bits per channel.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nerf.cameras import Rays, ray_aabb_intersect
from nerf.io.atomic import atomic_write

__all__ = [
    "MESH_SUFFIXES",
    "DensityGrid",
    "colour_vertices",
    "extract_mesh",
    "grid_points",
    "level_from_alpha",
    "level_matching_opacity",
    "remove_small_components",
    "sample_density",
    "write_mesh",
    "write_point_cloud",
]

MESH_SUFFIXES = (".ply", ".obj", ".glb")
"""The mesh formats written (by trimesh, chosen by the file's suffix)."""

DensityFn = Callable[[torch.Tensor], torch.Tensor]
"""``positions (N, 3) -> sigma (N,)``."""


@dataclass
class DensityGrid:
    """Density sampled on the points of a regular grid.

    Attributes:
        sigma: ``(R, R, R)`` float32 density (1 / scene unit), indexed ``[ix, iy, iz]``.
        bbox: ``(2, 3)`` float64 box ``[min, max]``; point ``i`` of an axis is at
            ``min + i (max - min) / (R - 1)``.
    """

    sigma: np.ndarray
    bbox: np.ndarray

    @property
    def resolution(self) -> int:
        return self.sigma.shape[0]

    @property
    def spacing(self) -> np.ndarray:
        """``(3,)`` distance between neighbouring grid points per axis."""
        return (self.bbox[1] - self.bbox[0]) / (self.resolution - 1)

    def points(self) -> torch.Tensor:
        """``(R^3, 3)`` float32 grid points in ``[ix, iy, iz]`` order."""
        return grid_points(self.bbox, self.resolution)

    def save(self, path: str | os.PathLike, **extra) -> Path:
        """Writes ``density`` and ``bbox`` (the keys of ``density_grid.npz``), plus ``extra``
        arrays, to an ``.npz`` file atomically."""
        arrays = {"density": self.sigma, "bbox": self.bbox, **extra}
        return atomic_write(path, lambda temp: np.savez_compressed(temp, **arrays))


def grid_points(bbox: np.ndarray, resolution: int) -> torch.Tensor:
    """``(R^3, 3)`` float32 points ``linspace(min, max, R)`` per axis, ``[ix, iy, iz]`` order."""
    axes = [
        torch.linspace(float(bbox[0][i]), float(bbox[1][i]), resolution, dtype=torch.float64)
        for i in range(3)
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3).float()


@torch.inference_mode()
def sample_density(
    density: DensityFn,
    bbox: Sequence[Sequence[float]] | np.ndarray,
    resolution: int,
    *,
    chunk: int = 1 << 17,
    progress: bool = False,
    keep: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> DensityGrid:
    """The density of a field on the ``resolution^3`` grid of points over ``bbox``.

    Args:
        density: ``positions (N, 3) -> sigma (N,)``.
        bbox: ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``.
        resolution: grid points per axis (>= 2).
        chunk: points per density call.
        progress: a tqdm bar over the chunks (stderr).
        keep: optional ``positions (N, 3) -> (N,) bool``; density is set to 0 elsewhere (e.g.
            :meth:`nerf.render.occupancy.OccupancyGrid.is_occupied`: crop to the occupied cells).
    """
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    box = np.asarray(bbox, dtype=np.float64).reshape(2, 3)
    if not (box[1] > box[0]).all():
        raise ValueError(f"bbox must be [min, max] with min < max, got {box.tolist()}")
    points = grid_points(box, resolution)
    sigma = torch.empty(points.shape[0])
    starts = range(0, points.shape[0], chunk)
    if progress:
        import sys

        from tqdm import tqdm

        starts = tqdm(starts, desc="density", unit="chunk", file=sys.stderr, dynamic_ncols=True)
    for start in starts:
        batch = points[start : start + chunk]
        values = density(batch).float().reshape(-1)
        if keep is not None:
            values = torch.where(keep(batch), values, 0.0)
        sigma[start : start + chunk] = values
    sigma = sigma.reshape(resolution, resolution, resolution).numpy()
    return DensityGrid(np.ascontiguousarray(sigma, dtype=np.float32), box)


def level_from_alpha(alpha_threshold: float, step_size: float) -> float:
    """``-log(1 - alpha_threshold) / step_size``: the density whose interval of one marching step
    has opacity ``alpha_threshold``."""
    if not 0 < alpha_threshold < 1 or not step_size > 0:
        raise ValueError(
            f"need alpha_threshold in (0, 1) and step_size > 0, got {alpha_threshold}, {step_size}"
        )
    return -math.log1p(-alpha_threshold) / step_size


def _ray_maxima(grid: DensityGrid, rays: Rays, step: float, chunk: int = 4096) -> torch.Tensor:
    """The largest trilinearly interpolated density along each ray ``(n,)`` inside the box."""
    lo = torch.as_tensor(grid.bbox[0], dtype=torch.float32)
    hi = torch.as_tensor(grid.bbox[1], dtype=torch.float32)
    volume = torch.from_numpy(grid.sigma)[None, None]  # (1, 1, X, Y, Z)
    maxima = []
    for start in range(0, len(rays), chunk):
        batch = rays[start : start + chunk]
        t0, t1, hit = ray_aabb_intersect(batch, lo, hi)
        t0 = t0.clamp_min(0.0)
        length = torch.where(hit, (t1 - t0).clamp_min(0.0), 0.0)
        n_steps = max(2, math.ceil(float(length.max()) / step) + 1) if len(batch) else 2
        u = torch.linspace(0.0, 1.0, n_steps)
        t = t0[:, None] + u[None, :] * length[:, None]  # (n, n_steps)
        points = batch.origins[:, None, :] + t[..., None] * batch.directions[:, None, :]
        # grid_sample's coordinates are (x -> last axis, ..., z -> first axis) in [-1, 1].
        normalised = (2.0 * (points - lo) / (hi - lo) - 1.0).flip(-1)
        values = F.grid_sample(
            volume, normalised[None, :, :, None, :], align_corners=True, padding_mode="zeros"
        )[0, 0, :, :, 0]  # (n, n_steps)
        maxima.append(torch.where(hit, values.amax(dim=-1), 0.0))
    return torch.cat(maxima) if maxima else torch.zeros(0)


def level_matching_opacity(
    grid: DensityGrid,
    rays: Sequence[Rays],
    alphas: Sequence[torch.Tensor],
    *,
    n_levels: int = 96,
) -> tuple[float, float]:
    """The level whose silhouettes best match the ground-truth opacity.

    A pixel's ray lies in the silhouette of ``{sigma > level}`` when the largest (trilinearly
    interpolated) grid density along it inside the box exceeds ``level``. Among ``n_levels``
    log-spaced candidates between the grid's positive minimum and its maximum, the one whose
    silhouettes have the highest IoU with the ground truth's ``alpha > 0.5`` over all pixels
    of the given views is chosen.

    Args:
        grid: the sampled density.
        rays: per view, rays ``(H, W)`` (unit directions).
        alphas: per view, ground-truth opacity ``(H, W)``.

    Returns:
        ``(level, iou)``.
    """
    if len(rays) != len(alphas) or not rays:
        raise ValueError(f"need as many views of rays as of alphas (>= 1), got {len(rays)}")
    step = 0.5 * float(grid.spacing.min())
    maxima = torch.cat([_ray_maxima(grid, r.reshape(-1), step) for r in rays])
    opaque = torch.cat([a.reshape(-1) > 0.5 for a in alphas])
    positive = grid.sigma[grid.sigma > 0]
    if positive.size == 0:
        raise ValueError("the density is zero everywhere: no level to choose")
    lo, hi = float(positive.min()), float(positive.max())
    levels = torch.logspace(math.log10(lo), math.log10(hi), n_levels, dtype=torch.float64)
    inside = maxima.double()[None, :] > levels[:, None]  # (n_levels, n_pixels)
    union = (inside | opaque).sum(-1).clamp_min(1)
    iou = (inside & opaque).sum(-1) / union
    best = int(torch.argmax(iou))
    return float(levels[best]), float(iou[best])


def extract_mesh(grid: DensityGrid, level: float):
    """The iso-surface ``sigma = level`` of the grid as a :class:`trimesh.Trimesh`.

    Marching cubes runs on the grid padded by one layer of zeros, so a surface cut by the box is
    closed on it; faces are oriented with normals pointing out of ``{sigma > level}``.

    Raises:
        ValueError: ``level`` is not strictly inside the range of the grid's density.
    """
    import trimesh
    from skimage.measure import marching_cubes

    padded = np.pad(grid.sigma, 1, mode="constant", constant_values=0.0)
    if not float(padded.min()) < level < float(padded.max()):
        raise ValueError(
            f"the level {level:.4g} is outside the density's range "
            f"[{float(padded.min()):.4g}, {float(padded.max()):.4g}]: no surface"
        )
    spacing = grid.spacing
    vertices, faces, _, _ = marching_cubes(
        padded, level=level, spacing=tuple(float(s) for s in spacing), allow_degenerate=False
    )
    vertices = vertices + grid.bbox[0] - spacing  # the padding layer sits one step outside
    # skimage's "descent" orientation winds faces with normals towards lower values (outward
    # for density); the reversal below makes trimesh's right-handed normals agree with it.
    mesh = trimesh.Trimesh(vertices, faces[:, ::-1], process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def remove_small_components(mesh, min_faces: int):
    """``mesh`` without its connected components (faces joined by shared edges) of fewer than
    ``min_faces`` faces."""
    import trimesh

    if min_faces <= 1 or len(mesh.faces) == 0:
        return mesh
    labels = trimesh.graph.connected_component_labels(
        mesh.face_adjacency, node_count=len(mesh.faces)
    )
    counts = np.bincount(labels)
    keep = counts[labels] >= min_faces
    result = mesh.copy()
    result.update_faces(keep)
    result.remove_unreferenced_vertices()
    return result


@torch.inference_mode()
def colour_vertices(
    mesh,
    field_fn: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    *,
    chunk: int = 1 << 16,
):
    """Sets the mesh's vertex colours to the field's colour at each vertex, seen head-on.

    Args:
        mesh: a :class:`trimesh.Trimesh` with outward normals.
        field_fn: ``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``; the
            direction is the negative vertex normal (the viewer outside, looking along it).
    """
    vertices = torch.tensor(np.array(mesh.vertices), dtype=torch.float32)
    directions = -torch.tensor(np.array(mesh.vertex_normals), dtype=torch.float32)
    colours = []
    for start in range(0, vertices.shape[0], chunk):
        rgb, _ = field_fn(vertices[start : start + chunk], directions[start : start + chunk])
        colours.append(rgb.float().clamp(0.0, 1.0))
    rgb = torch.cat(colours) if colours else torch.zeros(0, 3)
    rgba = np.concatenate(
        [np.round(rgb.numpy() * 255).astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], -1
    )
    mesh.visual.vertex_colors = rgba
    return mesh


def _check_suffix(path: Path, suffixes: Sequence[str]) -> None:
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{path}: unsupported format {path.suffix!r}; use {', '.join(suffixes)}")


def write_mesh(mesh, path: str | os.PathLike) -> Path:
    """Writes a mesh as ``.ply`` (binary), ``.obj`` or ``.glb`` by its suffix, atomically."""
    path = Path(path)
    _check_suffix(path, MESH_SUFFIXES)
    return atomic_write(path, lambda temp: mesh.export(temp))


def write_point_cloud(points: np.ndarray, colours: np.ndarray, path: str | os.PathLike) -> Path:
    """Writes points ``(N, 3)`` with colours ``(N, 3)`` in ``[0, 1]`` as a binary ``.ply``,
    atomically."""
    import trimesh

    path = Path(path)
    _check_suffix(path, (".ply",))
    rgba = np.concatenate(
        [
            np.round(np.clip(colours, 0.0, 1.0) * 255).astype(np.uint8),
            np.full((len(colours), 1), 255, np.uint8),
        ],
        -1,
    )
    cloud = trimesh.PointCloud(np.asarray(points, dtype=np.float64), colors=rgba)
    return atomic_write(path, lambda temp: cloud.export(temp))
