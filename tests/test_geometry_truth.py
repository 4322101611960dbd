"""The geometry evaluation against the ground truth itself: the exact density rendered by the
project's renderer scores (near) ideal values on datasets written by ``nerf-make-scene``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import REPO

from nerf.config import load_config
from nerf.data import load_split
from nerf.fields.protocol import FieldBase
from nerf.geometry import evaluate_geometry, load_density_truth, load_view_truth
from nerf.geometry.truth import gaussian_mixture_density
from nerf.scene import make_dataset

pytestmark = pytest.mark.usefixtures("one_thread")

SMOKE = REPO / "configs" / "train" / "smoke.yaml"
TINY = REPO / "configs" / "scenes" / "tiny.yaml"

SPHERE_SCENE = """
seed: 0
surfaces:
  - shape: icosphere
    radius: 0.5
    subdivisions: 4
    material: {albedo: [0.6, 0.4, 0.3]}
lights:
  - {type: directional, direction: [-1, -1, -2], irradiance: [3, 3, 3]}
camera: {resolution: 32, views: {train: 1, val: 0, test: 2}}
render: {integrator: path, spp: 4, eval_spp: 16, max_depth: 1}
"""


class AnalyticField(FieldBase):
    """A field of a given density and a constant grey colour."""

    def __init__(self, density) -> None:
        super().__init__()
        self._density = density

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return self._density(positions).float()

    def forward(self, positions, directions):
        return torch.full((*positions.shape[:-1], 3), 0.5), self.density(positions)


def _config(root: Path, *extra: str):
    test = load_split(root, "test")
    overrides = [
        f"data.path={root}",
        "render.n_fine=0",
        f"render.near={test.near}",
        f"render.far={test.far}",
        f"render.scene_aabb={test.aabb}",
        *extra,
    ]
    return load_config(SMOKE, overrides), test


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return make_dataset(TINY, tmp_path_factory.mktemp("tiny") / "data", progress=False)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sphere")
    (folder / "sphere.yaml").write_text(SPHERE_SCENE)
    return make_dataset(folder / "sphere.yaml", folder / "data", progress=False)


def test_tiny_ground_truth_density_scores_ideal_values(tiny):
    """The Gaussian mixture of gaussians.json rendered with 1024 midpoint samples per ray: the
    expected ray distance equals the reference's r_N_distance.exr to quadrature error, the
    opacity its alpha, and the density the density grid exactly."""
    gaussians = json.loads((tiny / "gaussians.json").read_text())
    field = AnalyticField(lambda p: gaussian_mixture_density(gaussians, p))
    config, test = _config(tiny, "render.n_coarse=1024")
    result = evaluate_geometry(config, test, field, None, None, n_views=len(test))
    assert result["available"] == {"views": True, "surfaces": False, "media": True}
    mean = result["mean"]
    step = (test.far - test.near) / 1024
    assert mean["depth_rmse"] < step
    assert mean["depth_abs_rel"] < 1e-3 and mean["depth_delta_1.25"] == 1.0
    assert mean["opacity_iou"] == 1.0 and mean["opacity_mae"] < 1e-3
    assert result["media"]["relative"] < 1e-5 and result["media"]["source"] == "density_grid.npz"
    # No surfaces: nothing to say about normals, floaters or Chamfer -- and the notes say so.
    assert mean["normal_error_deg"] is None and mean["floater_fraction"] is None
    assert result["surface"] is None
    assert any("surfaces.ply" in note for note in result["notes"])


def test_a_wrong_density_is_seen_by_every_metric(tiny):
    """The same mixture moved by 0.1 along x and with twice the density: depth, opacity and
    density errors all grow well beyond the ideal values above."""
    gaussians = json.loads((tiny / "gaussians.json").read_text())
    shift = torch.tensor([0.1, 0.0, 0.0])
    field = AnalyticField(lambda p: 2.0 * gaussian_mixture_density(gaussians, p - shift))
    config, test = _config(tiny, "render.n_coarse=256")
    result = evaluate_geometry(config, test, field, None, None, n_views=len(test))
    assert result["mean"]["depth_rmse"] > 0.02
    assert result["mean"]["opacity_mae"] > 0.01
    assert result["media"]["relative"] > 0.5


def sigmoid_sphere(positions: torch.Tensor) -> torch.Tensor:
    """Density 500 inside the sphere of radius 0.5, a sigmoid edge 0.005 wide."""
    return 500.0 * torch.sigmoid((0.5 - positions.norm(dim=-1)) / 0.005)


def test_sphere_surface_ground_truth_scores_near_ideal_values(sphere, tmp_path):
    """A sharp analytic sphere against the path-traced icosphere: pixel-area averaged ground
    truth (16 paths through random points of each pixel) against pixel-centre rays, and an
    icosphere against a sphere, leave small errors -- a fraction of a pixel's footprint in
    depth, edge pixels in the opacity IoU, the icosphere's facets in the normals."""
    field = AnalyticField(sigmoid_sphere)
    # Level = -log(1 - 0.99) / (|diagonal| / 282) = 250: the sigmoid's middle, radius 0.5.
    config, test = _config(
        sphere,
        "render.n_coarse=512",
        "occupancy.grid.n_steps=282",
        "occupancy.grid.alpha_threshold=0.99",
    )
    result = evaluate_geometry(
        config, test, field, None, None, n_views=2, out_dir=tmp_path, mesh_resolution=64
    )
    assert result["available"] == {"views": True, "surfaces": True, "media": False}
    mean, surface = result["mean"], result["surface"]
    assert mean["depth_rmse"] < 0.03 and mean["depth_delta_1.25"] == 1.0
    assert mean["opacity_iou"] > 0.8 and mean["opacity_mae"] < 0.03
    assert mean["normal_error_deg"] < 3.0
    assert mean["floater_fraction"] < 0.01
    voxel = 3.0 / 63
    assert surface["level"] == pytest.approx(250.0, rel=1e-3)
    assert surface["chamfer"] < 0.25 * voxel and surface["fscore"] == 1.0
    assert (tmp_path / "mesh.ply").is_file() and (tmp_path / "geometry.png").stat().st_size > 0
    assert sorted(p.name for p in tmp_path.glob("normal_*.png")) == [
        "normal_000.png",
        "normal_001.png",
    ]


def test_floaters_in_front_of_the_surface_are_counted(sphere):
    """A thin slab of fog in front of the sphere, between it and the first test camera, holds
    weight in free space: the floater fraction rises far above the clean sphere's."""
    test = load_split(sphere, "test")
    eye = test.c2w[0, :3, 3]
    direction = eye / eye.norm()

    def foggy(positions: torch.Tensor) -> torch.Tensor:
        along = positions @ direction
        fog = 1.5 * ((along > 0.9) & (along < 1.1)).float()  # optical depth 0.3 in front
        return sigmoid_sphere(positions) + fog

    config, test = _config(sphere, "render.n_coarse=512")
    result = evaluate_geometry(
        config, test, AnalyticField(foggy), None, None, n_views=1, mesh_resolution=48
    )
    assert result["views"][0]["floater_fraction"] > 0.2


def test_loaders_return_none_without_ground_truth(blob_dataset):
    """The test fixture's blob dataset is written like the NeRF synthetic scenes: images only."""
    assert load_view_truth(blob_dataset, "test") is None
    assert load_density_truth(blob_dataset) is None
