"""Geometry metrics: depth, opacity, normals, surfaces, media density and floaters.

Every function takes tensors or meshes and returns plain floats, so a report can store them as
they are. The conventions, stated once and recorded in every report
(:func:`conventions`):

* **Opaque pixel**: opacity (``alpha = 1 - transmittance``) above :data:`OPAQUE_ALPHA` = 0.5.
* **Depth** is the *expected ray distance* ``sum_i w_i t_i / sum_i w_i`` along the unit ray
  (not z-depth, not the median), the same quantity the reference renderer writes to
  ``r_N_distance.exr``; it is scored on the pixels that both the prediction and the ground
  truth call opaque. ``abs_rel`` is ``mean |d - d*| / d*`` and ``delta_1.25`` the fraction of
  those pixels with ``max(d / d*, d* / d) < 1.25``.
* **Opacity**: IoU of the opaque masks and mean absolute error of the opacities over all pixels.
* **Normals**: mean angle (degrees) between predicted and ground-truth unit normals on the
  pixels whose ground truth shows a surface and that both call opaque.
* **Surfaces**: both meshes sampled uniformly by area (:data:`SURFACE_SAMPLES` points each,
  seeded); nearest neighbours by :class:`scipy.spatial.cKDTree`. Accuracy is the mean distance
  of the predicted points to the ground truth, completeness the converse; the symmetric Chamfer
  distance is their average (also at the 95th percentile). Precision / recall at ``tau`` are
  the fractions of points within ``tau`` of the other surface and the F-score their harmonic
  mean; ``tau`` defaults to :data:`TAU_FRACTION` of the scene box's diagonal.
* **Media**: density RMSE and relative L2 error ``|sigma - sigma*| / |sigma*|`` over the
  points where the ground-truth density exceeds :data:`SUPPORT_FRACTION` of its maximum.
* **Floaters**: the fraction of the rendered weight that lies in front of the ground-truth first
  surface by more than ``margin`` (default :data:`MARGIN_FRACTION` of the box diagonal), rays
  that the ground truth calls empty counting as free space throughout.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

__all__ = [
    "MARGIN_FRACTION",
    "OPAQUE_ALPHA",
    "SUPPORT_FRACTION",
    "SURFACE_SAMPLES",
    "TAU_FRACTION",
    "conventions",
    "density_errors",
    "depth_errors",
    "floater_fraction",
    "normal_errors",
    "opacity_errors",
    "surface_distances",
]

OPAQUE_ALPHA = 0.5
"""Opacity above which a pixel counts as opaque (prediction and ground truth alike)."""
TAU_FRACTION = 0.01
"""Default F-score distance ``tau`` as a fraction of the scene box's diagonal."""
MARGIN_FRACTION = 0.02
"""Default floater margin as a fraction of the scene box's diagonal."""
SUPPORT_FRACTION = 0.01
"""A medium's support: where its ground-truth density exceeds this fraction of its maximum."""
SURFACE_SAMPLES = 50_000
"""Points sampled on each surface for the Chamfer distance and the F-score. Two samplings of
one surface lie about ``0.5 sqrt(area / n)`` apart (0.007 for the 10 square units of the
presets' solids): the floor of the Chamfer distance. The nearest-neighbour queries slow down
as the surfaces move apart (every query searches a ball of the distance), hence not more."""


def conventions() -> dict[str, Any]:
    """The definitions behind the numbers, as stored in a report."""
    return {
        "opaque_alpha": OPAQUE_ALPHA,
        "depth": "expected ray distance sum(w t) / sum(w) along the unit ray vs r_N_distance.exr, "
        "on pixels both call opaque",
        "opacity": "IoU of alpha > 0.5 masks; MAE of alpha over all pixels",
        "normals": "angle (deg) of the rendered normal, the weight-averaged normalised negative "
        "density gradient (central differences at the samples) to r_N_normal.exr, on surface "
        "pixels both call opaque",
        "surfaces": f"{SURFACE_SAMPLES} area-uniform samples per mesh, cKDTree nearest "
        "neighbours; chamfer = (accuracy + completeness) / 2; F-score at tau",
        "tau": f"{TAU_FRACTION} x scene box diagonal unless given",
        "media": f"density RMSE and relative L2 error where true sigma > {SUPPORT_FRACTION} x max",
        "floaters": f"weight fraction at t < first surface - margin, margin {MARGIN_FRACTION} x "
        "box diagonal; empty ground-truth rays are free space",
    }


def _check_same_shape(**tensors: torch.Tensor) -> None:
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"shapes differ: {shapes}")


def _mean_or_none(values: torch.Tensor) -> float | None:
    return float(values.double().mean()) if values.numel() else None


def depth_errors(
    distance: torch.Tensor,
    opacity: torch.Tensor,
    true_distance: torch.Tensor,
    true_alpha: torch.Tensor,
) -> dict[str, float | int | None]:
    """Depth errors of a rendered distance map against the ground truth.

    Args:
        distance: ``(H, W)`` predicted expected ray distance (scene units).
        opacity: ``(H, W)`` predicted opacity in ``[0, 1]``.
        true_distance: ``(H, W)`` ground-truth expected ray distance (``inf`` where empty).
        true_alpha: ``(H, W)`` ground-truth opacity.

    Returns:
        ``{"rmse", "abs_rel", "delta_1.25", "pixels"}`` over the pixels both call opaque
        (``None`` values when there are none).
    """
    _check_same_shape(
        distance=distance, opacity=opacity, true_distance=true_distance, true_alpha=true_alpha
    )
    mask = (opacity > OPAQUE_ALPHA) & (true_alpha > OPAQUE_ALPHA) & torch.isfinite(true_distance)
    mask &= true_distance > 0
    pred, true = distance[mask].double(), true_distance[mask].double()
    ratio = torch.maximum(pred / true, true / pred.clamp_min(1e-12))
    return {
        "rmse": None if not mask.any() else math.sqrt(float((pred - true).square().mean())),
        "abs_rel": _mean_or_none((pred - true).abs() / true),
        "delta_1.25": _mean_or_none((ratio < 1.25).double()),
        "pixels": int(mask.sum()),
    }


def opacity_errors(opacity: torch.Tensor, true_alpha: torch.Tensor) -> dict[str, float | None]:
    """IoU of the opaque masks (``None`` when both are empty) and mean absolute error of the
    opacities ``(H, W)`` over all pixels."""
    _check_same_shape(opacity=opacity, true_alpha=true_alpha)
    pred, true = opacity > OPAQUE_ALPHA, true_alpha > OPAQUE_ALPHA
    union = int((pred | true).sum())
    return {
        "iou": int((pred & true).sum()) / union if union else None,
        "mae": float((opacity.double() - true_alpha.double()).abs().mean()),
    }


def normal_errors(
    normals: torch.Tensor,
    opacity: torch.Tensor,
    true_normals: torch.Tensor,
    true_alpha: torch.Tensor,
) -> dict[str, float | int | None]:
    """Angular error of predicted normals on the ground truth's surface pixels.

    Args:
        normals: ``(H, W, 3)`` predicted normals (normalised here; zero vectors are skipped).
        opacity: ``(H, W)`` predicted opacity.
        true_normals: ``(H, W, 3)`` ground-truth unit normals, 0 where no surface is hit.
        true_alpha: ``(H, W)`` ground-truth opacity.

    Returns:
        ``{"mean_deg", "median_deg", "pixels"}`` over the pixels with a ground-truth surface
        that both call opaque.
    """
    _check_same_shape(normals=normals, true_normals=true_normals)
    _check_same_shape(opacity=opacity, true_alpha=true_alpha, shape=normals[..., 0])
    pred_norm, true_norm = normals.double().norm(dim=-1), true_normals.double().norm(dim=-1)
    mask = (opacity > OPAQUE_ALPHA) & (true_alpha > OPAQUE_ALPHA)
    mask &= (pred_norm > 1e-12) & (true_norm > 0.5)
    cosine = (normals.double() * true_normals.double()).sum(-1) / (pred_norm * true_norm).clamp(
        min=1e-12
    )
    angles = torch.rad2deg(torch.acos(cosine[mask].clamp(-1.0, 1.0)))
    return {
        "mean_deg": _mean_or_none(angles),
        "median_deg": float(angles.median()) if angles.numel() else None,
        "pixels": int(mask.sum()),
    }


def floater_fraction(front_weight: torch.Tensor, weight: torch.Tensor) -> float | None:
    """``sum(front_weight) / sum(weight)`` over all rays: the share of the rendered weight in
    free space (see :func:`nerf.render.geometry.render_image_geometry`); ``None`` when nothing
    is rendered."""
    _check_same_shape(front_weight=front_weight, weight=weight)
    total = float(weight.double().sum())
    return float(front_weight.double().sum()) / total if total > 0 else None


def _sample_surface(mesh, count: int, seed: int) -> np.ndarray:
    import trimesh

    if len(mesh.faces) == 0:
        raise ValueError("cannot sample an empty mesh")
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, dtype=np.float64)


def surface_distances(
    mesh,
    true_mesh,
    tau: float,
    *,
    n_samples: int = SURFACE_SAMPLES,
    seed: int = 0,
) -> dict[str, Any]:
    """Chamfer distance and F-score between a predicted and a ground-truth surface.

    Args:
        mesh: the predicted :class:`trimesh.Trimesh` (non-empty).
        true_mesh: the ground-truth mesh.
        tau: the F-score's distance threshold (scene units).
        n_samples: area-uniform points sampled on each mesh.
        seed: sampling seed (the same for both meshes: a mesh against itself scores 0).

    Returns:
        ``{"chamfer", "chamfer_p95", "accuracy", "completeness", "precision", "recall",
        "fscore", "tau", "n_samples"}`` plus ``"distances"``: ``(n_samples,)`` distances of the
        predicted points to the ground truth and the points themselves (``"points"``), for
        figures (not JSON).
    """
    from scipy.spatial import cKDTree

    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    points = _sample_surface(mesh, n_samples, seed)
    true_points = _sample_surface(true_mesh, n_samples, seed)
    to_true, _ = cKDTree(true_points).query(points, workers=-1)
    to_pred, _ = cKDTree(points).query(true_points, workers=-1)
    precision = float((to_true < tau).mean())
    recall = float((to_pred < tau).mean())
    accuracy, completeness = float(to_true.mean()), float(to_pred.mean())
    return {
        "chamfer": 0.5 * (accuracy + completeness),
        "chamfer_p95": 0.5 * float(np.percentile(to_true, 95) + np.percentile(to_pred, 95)),
        "accuracy": accuracy,
        "completeness": completeness,
        "precision": precision,
        "recall": recall,
        "fscore": 2 * precision * recall / (precision + recall) if precision + recall else 0.0,
        "tau": float(tau),
        "n_samples": int(n_samples),
        "distances": to_true,
        "points": points,
    }


def density_errors(sigma: torch.Tensor, true_sigma: torch.Tensor) -> dict[str, float | int]:
    """Density errors on the support of a medium.

    Args:
        sigma: ``(N,)`` predicted density at some points (1 / scene unit).
        true_sigma: ``(N,)`` ground-truth extinction at the same points.

    Returns:
        ``{"rmse", "relative", "support_points"}``: RMSE and ``|sigma - sigma*|_2 / |sigma*|_2``
        over the points where ``true_sigma > SUPPORT_FRACTION * max(true_sigma)``.
    """
    _check_same_shape(sigma=sigma, true_sigma=true_sigma)
    true = true_sigma.double().reshape(-1)
    if true.numel() == 0 or not float(true.max()) > 0:
        raise ValueError("the ground-truth density is zero everywhere: no medium to score")
    support = true > SUPPORT_FRACTION * float(true.max())
    pred, true = sigma.double().reshape(-1)[support], true[support]
    error = pred - true
    return {
        "rmse": math.sqrt(float(error.square().mean())),
        "relative": float(error.norm() / true.norm()),
        "support_points": int(support.sum()),
    }
