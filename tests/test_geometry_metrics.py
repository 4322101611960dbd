"""Geometry metrics against answers known by construction: hand-made images and meshes."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from nerf.geometry.metrics import (
    density_errors,
    depth_errors,
    floater_fraction,
    normal_errors,
    opacity_errors,
    surface_distances,
)


def _half_opaque(height: int = 8, width: int = 10) -> torch.Tensor:
    """Alpha 1 on the left half, 0 on the right."""
    alpha = torch.zeros(height, width)
    alpha[:, : width // 2] = 1.0
    return alpha


def test_depth_errors_on_a_known_offset_and_scale():
    alpha = _half_opaque()
    true = torch.where(alpha > 0.5, 4.0, torch.inf)
    # Predicted: 0.1 too far everywhere on the opaque half -> RMSE 0.1, abs rel 0.1 / 4.
    result = depth_errors(true + 0.1, alpha, true, alpha)
    assert result["rmse"] == pytest.approx(0.1)
    assert result["abs_rel"] == pytest.approx(0.025)
    assert result["delta_1.25"] == 1.0 and result["pixels"] == 40
    # Half of the scored pixels off by a factor 1.5: delta < 1.25 holds on the other half.
    pred = true.clone()
    pred[:4, :5] = 6.0
    result = depth_errors(pred, alpha, true, alpha)
    assert result["delta_1.25"] == pytest.approx(0.5)
    assert result["rmse"] == pytest.approx(math.sqrt(0.5 * 2.0**2))


def test_depth_scores_only_pixels_both_call_opaque():
    alpha = _half_opaque()
    true = torch.where(alpha > 0.5, 4.0, torch.inf)
    opacity = alpha.clone()
    opacity[:, :2] = 0.3  # the prediction is transparent on two columns: not scored
    pred = torch.where(opacity > 0.5, 4.0, 100.0)  # wrong where transparent, right elsewhere
    result = depth_errors(pred, opacity, true, alpha)
    assert result["rmse"] == 0.0 and result["pixels"] == 8 * 3
    empty = depth_errors(pred, torch.zeros_like(alpha), true, alpha)
    assert empty["rmse"] is None and empty["pixels"] == 0


def test_opacity_iou_and_mae():
    alpha = _half_opaque()
    assert opacity_errors(alpha, alpha) == {"iou": 1.0, "mae": 0.0}
    shifted = torch.zeros_like(alpha)
    shifted[:, 3:8] = 1.0  # 2 of 5 columns overlap, union 8 columns
    result = opacity_errors(shifted, alpha)
    assert result["iou"] == pytest.approx(2 / 8)
    assert result["mae"] == pytest.approx(6 / 10)
    assert opacity_errors(1.0 - alpha, alpha)["iou"] == 0.0


def test_normal_angular_error_of_rotated_normals():
    alpha = _half_opaque()
    true = torch.zeros(8, 10, 3)
    true[:, :5, 2] = 1.0
    angle = math.radians(20.0)
    pred = torch.zeros(8, 10, 3)
    pred[..., 0], pred[..., 2] = math.sin(angle), math.cos(angle)  # 20 degrees off, everywhere
    pred *= 3.0  # not unit: normalised inside
    result = normal_errors(pred, alpha, true, alpha)
    assert result["mean_deg"] == pytest.approx(20.0, abs=1e-4)
    assert result["pixels"] == 40  # only the ground truth's surface pixels
    assert normal_errors(true, alpha, true, alpha)["mean_deg"] == pytest.approx(0.0, abs=1e-4)
    assert normal_errors(-true, alpha, true, alpha)["mean_deg"] == pytest.approx(180.0)


def test_floater_fraction_is_the_weight_share_in_front():
    weight = torch.tensor([1.0, 1.0, 0.5, 0.0])
    front = torch.tensor([0.0, 0.25, 0.5, 0.0])
    assert floater_fraction(front, weight) == pytest.approx(0.75 / 2.5)
    assert floater_fraction(torch.zeros(3), torch.zeros(3)) is None


def test_density_errors_on_the_support_only():
    true = torch.tensor([10.0, 5.0, 0.05, 0.0])  # 0.05 < 1 % of the maximum: outside
    pred = torch.tensor([11.0, 4.0, 7.0, 9.0])
    result = density_errors(pred, true)
    assert result["support_points"] == 2
    assert result["rmse"] == pytest.approx(1.0)
    assert result["relative"] == pytest.approx(math.sqrt(2) / math.sqrt(125))
    assert density_errors(true, true)["relative"] == 0.0
    with pytest.raises(ValueError, match="zero everywhere"):
        density_errors(pred, torch.zeros(4))


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=4, radius=0.5)


def test_chamfer_of_a_mesh_with_itself_is_zero_and_fscore_one(sphere):
    result = surface_distances(sphere, sphere, tau=0.01, n_samples=20_000)
    assert result["chamfer"] == 0.0 and result["chamfer_p95"] == 0.0
    assert result["fscore"] == 1.0 and result["precision"] == result["recall"] == 1.0


@pytest.mark.parametrize("shift", [0.05, 0.2])
def test_chamfer_of_a_shifted_copy_is_the_shift(shift):
    """A large plane shifted along its normal by s: every point is s from the other plane
    (up to the sampling near the borders, which the nearest neighbour shortens a little)."""
    plane = trimesh.creation.box(extents=[4.0, 4.0, 1e-3])
    plane = trimesh.Trimesh(plane.vertices, plane.faces)
    moved = plane.copy()
    moved.apply_translation([0.0, 0.0, shift])
    result = surface_distances(moved, plane, tau=0.5 * shift, n_samples=50_000)
    # Point spacing of 50k samples on both faces of a 4x4 plate: ~0.025; sampling error ~ that.
    assert result["chamfer"] == pytest.approx(shift, abs=0.01)
    assert result["accuracy"] == pytest.approx(result["completeness"], abs=0.005)
    # Every point is farther than tau = s / 2: precision, recall and F-score are 0.
    assert result["fscore"] == 0.0
    assert surface_distances(moved, plane, tau=2.0 * shift, n_samples=20_000)["fscore"] == 1.0


def test_chamfer_of_concentric_spheres_is_the_radius_difference(sphere):
    outer = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    result = surface_distances(outer, sphere, tau=0.05, n_samples=50_000)
    assert result["chamfer"] == pytest.approx(0.1, abs=0.005)
    assert result["chamfer_p95"] == pytest.approx(0.1, abs=0.01)
    assert result["fscore"] == 0.0
