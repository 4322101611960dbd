"""The geometry figure: ground-truth mesh | exported mesh | exported mesh coloured by its error.

Three matplotlib 3-D panels from one viewpoint; the meshes are drawn as shaded polygons (a
Lambertian light from the viewer's upper left), the third colours every face of the exported
mesh by the distance of its centroid to the ground-truth surface (``inferno``, 0 to ``4 tau``,
lightly shaded so that the shape stays readable).
Large meshes are drawn with a random subset of their faces (:data:`MAX_FACES`), enough at
figure size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nerf.io.atomic import atomic_write

__all__ = ["MAX_FACES", "plot_surface_comparison"]

MAX_FACES = 200_000
"""Faces drawn per panel at most."""

_LIGHT = np.array([-0.4, -0.6, 0.7]) / np.linalg.norm([-0.4, -0.6, 0.7])


def _faces_to_draw(mesh, seed: int) -> np.ndarray:
    n = len(mesh.faces)
    if n <= MAX_FACES:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, MAX_FACES, replace=False))


def _shade(mesh, faces: np.ndarray, base: np.ndarray, ambient: float = 0.25) -> np.ndarray:
    """``(F, 4)`` RGBA face colours: ``base`` ``(F, 3)`` times ``ambient`` plus a Lambert term
    (two-sided) for the rest."""
    lambert = np.abs(mesh.face_normals[faces] @ _LIGHT)
    rgb = base * (ambient + (1.0 - ambient) * lambert)[:, None]
    return np.concatenate([np.clip(rgb, 0, 1), np.ones((len(faces), 1))], axis=1)


def plot_surface_comparison(
    true_mesh,
    mesh,
    tau: float,
    path: str | os.PathLike,
    *,
    title: str = "",
    seed: int = 0,
) -> Path:
    """Writes the three-panel figure (PNG, atomically) and returns its path.

    Args:
        true_mesh: the ground-truth :class:`trimesh.Trimesh`.
        mesh: the exported mesh (vertex colours used when it has them).
        tau: the F-score distance; the error colour scale runs from 0 to ``4 tau``.
        path: the PNG to write.
        title: a line above the panels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import cKDTree

    true_faces = _faces_to_draw(true_mesh, seed)
    faces = _faces_to_draw(mesh, seed + 1)
    samples = true_mesh.sample(200_000, seed=seed) if len(true_mesh.faces) else np.zeros((1, 3))
    error, _ = cKDTree(samples).query(mesh.triangles_center[faces], workers=1)
    vmax = 4.0 * tau
    cmap = matplotlib.colormaps["inferno"]
    errors = cmap(np.clip(error / vmax, 0.0, 1.0))[:, :3]

    grey = np.full((len(true_faces), 3), 0.8)
    colours = getattr(mesh.visual, "vertex_colors", None)
    if colours is not None and len(colours) == len(mesh.vertices):
        base = np.asarray(colours)[mesh.faces[faces], :3].mean(axis=1) / 255.0
    else:
        base = np.full((len(faces), 3), 0.8)
    panels = [
        ("ground truth (surfaces.ply)", true_mesh, true_faces, _shade(true_mesh, true_faces, grey)),
        ("exported mesh", mesh, faces, _shade(mesh, faces, base)),
        ("distance to ground truth", mesh, faces, _shade(mesh, faces, errors, ambient=0.6)),
    ]
    lo = np.minimum(true_mesh.bounds[0], mesh.bounds[0])
    hi = np.maximum(true_mesh.bounds[1], mesh.bounds[1])
    centre, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    fig = plt.figure(figsize=(12, 4.4))
    for index, (name, shown, chosen, face_colours) in enumerate(panels):
        ax = fig.add_subplot(1, 3, index + 1, projection="3d")
        collection = Poly3DCollection(shown.triangles[chosen], facecolors=face_colours)
        collection.set_edgecolor("none")
        ax.add_collection3d(collection)
        for axis, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            setter(centre[axis] - half, centre[axis] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=30, azim=-60)
        ax.set_axis_off()
        ax.set_title(name, fontsize=10)
    mappable = plt.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0.0, vmax))
    bar = fig.colorbar(mappable, cax=fig.add_axes((0.915, 0.2, 0.012, 0.55)))
    bar.set_label(f"distance (scene units; tau = {tau:.3g})", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.02, top=0.88, wspace=0.0)
    try:
        return atomic_write(path, lambda temp: fig.savefig(temp, dpi=90))
    finally:
        plt.close(fig)
