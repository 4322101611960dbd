"""Evaluation: the report's numbers are the metrics of the images it saved."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import constant_colour_psnr as reference_constant_psnr
from PIL import Image

from nerf.config import load_config
from nerf.data import load_split
from nerf.errors import RunFolderError
from nerf.evaluate import constant_colour_psnr, evaluate_run, metrics_path, orbit_cameras
from nerf.io import read_image
from nerf.metrics import psnr, ssim
from nerf.train import CHECKPOINT_NAME

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def report(smoke_run):
    _, run_dir = smoke_run
    return evaluate_run(run_dir, progress=False, video_frames=3), run_dir


def test_metrics_json_holds_per_view_and_mean_values(report):
    _, run_dir = report
    on_disk = json.loads(metrics_path(run_dir).read_text())
    assert metrics_path(run_dir) == run_dir / "metrics.json"
    assert on_disk["n_views"] == 4 and len(on_disk["views"]) == 4
    assert on_disk["mean"]["psnr"] == pytest.approx(sum(v["psnr"] for v in on_disk["views"]) / 4)
    assert on_disk["mean"]["ssim"] == pytest.approx(sum(v["ssim"] for v in on_disk["views"]) / 4)
    assert on_disk["seed"] == 0 and on_disk["config"]["eval"]["background"] == "white"
    assert on_disk["environment"]["torch"] == torch.__version__
    assert on_disk["checkpoint_step"] == 150


def test_reported_metrics_are_those_of_the_saved_images(report):
    """Re-score the saved 8-bit predictions against the white-composited ground truth."""
    result, run_dir = report
    config = load_config(run_dir / "config.yaml")
    images = load_split(config.data.path, "test")
    white = torch.ones(3)
    for view in result["views"]:
        saved = read_image(run_dir / "eval" / "test" / f"rgb_{view['index']:03d}.png")
        truth = images.image(view["index"], white)
        # 8-bit rounding moves PSNR by far less than 0.2 dB at these error levels
        assert float(psnr(saved, truth)) == pytest.approx(view["psnr"], abs=0.2)
        assert float(ssim(saved.double(), truth.double())) == pytest.approx(view["ssim"], abs=5e-3)


def test_report_images_depth_opacity_and_video(report):
    result, run_dir = report
    folder = run_dir / "eval" / "test"
    grid = read_image(folder / "grid.png")
    assert grid.shape[0] > 4 * 24 and grid.shape[1] > 3 * 24  # 4 rows of gt | pred | error
    assert (folder / "orbit.gif").stat().st_size > 0
    assert result["files"]["video"] == "eval/test/orbit.gif"
    # the blob fills the image centre and leaves the corners empty: the learnt opacity agrees
    from nerf.io import read_depth_exr

    depth = read_depth_exr(folder / "depth_000.exr")
    centre = depth[10:14, 10:14].mean()
    assert 3.0 < centre < 4.0  # cameras at distance 4 from a blob of radius ~0.5-1
    opacity = torch.from_numpy(np.array(Image.open(folder / "opacity_000.png"))) / 255.0
    assert opacity.shape == (24, 24)
    assert opacity[10:14, 10:14].min() > 0.9 and opacity[0, 0] < 0.1 and opacity[-1, -1] < 0.1


def test_geometry_section_says_the_dataset_has_no_ground_truth(report):
    """The blob fixture is laid out like the public NeRF synthetic scenes: images only, so no
    geometry is scored, and metrics.json says why."""
    _, run_dir = report
    geometry = json.loads(metrics_path(run_dir).read_text())["geometry"]
    assert geometry["available"] == {"views": False, "surfaces": False, "media": False}
    assert geometry["views"] == [] and geometry["surface"] is None and geometry["media"] is None
    assert all(value is None for value in geometry["mean"].values())
    notes = " ".join(geometry["notes"])
    assert "r_N_distance.exr" in notes and "surfaces.ply" in notes and "density_grid.npz" in notes
    assert geometry["conventions"]["opaque_alpha"] == 0.5


def test_constant_colour_baseline_closed_form():
    half = torch.zeros(2, 4, 4, 3)
    half[:, :, 2:] = 1.0  # half black, half white: best constant 0.5, mse 0.25
    assert constant_colour_psnr(half) == pytest.approx(10 * math.log10(4))
    noisy = torch.rand(3, 8, 8, 3, generator=torch.Generator().manual_seed(0))
    assert constant_colour_psnr(noisy) == pytest.approx(reference_constant_psnr(noisy), abs=1e-4)


def test_orbit_cameras_keep_the_test_cameras_radius_and_height(blob_dataset):
    images = load_split(blob_dataset, "test")  # orbit at 40 degrees, radius 4
    poses = orbit_cameras(images, 6)
    positions = poses[:, :3, 3]
    assert torch.allclose(
        positions.norm(dim=-1), torch.full((6,), 4.0, dtype=torch.float64), atol=1e-5
    )
    assert torch.allclose(
        torch.rad2deg(torch.asin(positions[:, 2] / 4.0)),
        torch.full((6,), 40.0, dtype=torch.float64),
        atol=1e-3,
    )


def test_bad_run_folders(tmp_path, smoke_run):
    with pytest.raises(RunFolderError, match="run folder does not exist"):
        evaluate_run(tmp_path / "nothing", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunFolderError, match=r"no config\.yaml"):
        evaluate_run(tmp_path / "empty", progress=False)
    _, run_dir = smoke_run
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.yaml").write_bytes((run_dir / "config.yaml").read_bytes())
    with pytest.raises(RunFolderError, match="no checkpoint"):
        evaluate_run(broken, progress=False)
    (broken / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(RunFolderError, match="corrupt checkpoint"):
        evaluate_run(broken, progress=False)
    assert not (broken / "metrics.json").exists()


def test_noise_ceiling_propagates_the_stored_standard_error(tmp_path):
    """Constant linear colour c with standard error e: the ceiling is -10 log10((V'(c) e)^2),
    V' the slope of the sRGB curve; no standard-error images, no ceiling."""
    from nerf.evaluate import noise_psnr_ceiling
    from nerf.io import write_image

    c, e = 0.2, 0.01
    (tmp_path / "test").mkdir()
    frame = {"file_path": "./test/r_0", "transform_matrix": torch.eye(4).tolist()}
    (tmp_path / "transforms_test.json").write_text(
        json.dumps({"camera_angle_x": 0.7, "frames": [frame]})
    )
    rgba = torch.cat([torch.full((8, 8, 3), c), torch.ones(8, 8, 1)], dim=-1)
    write_image(tmp_path / "test" / "r_0.exr", rgba)
    assert noise_psnr_ceiling(tmp_path) is None
    write_image(tmp_path / "test" / "r_0_stderr.exr", torch.full((8, 8, 3), e))
    slope = 1.055 / 2.4 * c ** (1 / 2.4 - 1)
    expected = -10 * math.log10((slope * e) ** 2)
    assert noise_psnr_ceiling(tmp_path) == pytest.approx(expected, abs=1e-3)
