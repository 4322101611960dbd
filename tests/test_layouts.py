"""Both dataset layouts: Blender transforms_{split}.json and one nerfstudio transforms.json.

The same dataset written in both layouts loads to the same rays, pixels and bounds; nerfstudio's
per-frame cameras, OpenCV distortion, split rules and refusals; the CLI's one-line errors.
"""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from conftest import REPO, smoke_overrides

from nerf.cameras import Intrinsics, look_at, pixel_rays, project_points, rays_for_pixels
from nerf.cli import train_main
from nerf.data import load_dataset, load_split
from nerf.distortion import distort, undistort
from nerf.errors import DatasetError
from nerf.scene import make_dataset

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = REPO / "configs" / "scenes" / "tiny.yaml"


@pytest.fixture(scope="module")
def both_layouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("layouts")
    blender = make_dataset(TINY, root / "blender", progress=False)
    nerfstudio = make_dataset(TINY, root / "nerfstudio", progress=False, layout="nerfstudio")
    return blender, nerfstudio


def _edit(root, change, tmp_path):
    """A copy of the nerfstudio dataset ``root`` with ``change(meta)`` applied to its json."""
    copy = tmp_path / "edited"
    shutil.copytree(root, copy)
    meta = json.loads((copy / "transforms.json").read_text())
    change(meta)
    (copy / "transforms.json").write_text(json.dumps(meta))
    return copy


def test_one_dataset_in_both_layouts_gives_the_same_rays_pixels_and_bounds(both_layouts):
    blender, nerfstudio = both_layouts
    assert (nerfstudio / "transforms.json").is_file()
    assert not list(nerfstudio.glob("transforms_*.json"))
    for split in ("train", "val", "test"):
        a, b = load_split(blender, split), load_split(nerfstudio, split)
        assert (a.layout, b.layout) == ("blender", "nerfstudio")
        assert len(a) == len(b) > 0 and a.files == b.files
        assert torch.equal(a.rgb, b.rgb) and torch.equal(a.alpha, b.alpha)
        assert torch.equal(a.c2w, b.c2w) and a.intrinsics == b.intrinsics
        assert (a.near, a.far, a.aabb) == (b.near, b.far, b.aabb)
        for i in range(len(a)):
            ra, rb = a.rays(i), b.rays(i)
            assert torch.equal(ra.origins, rb.origins) and torch.equal(ra.directions, rb.directions)
    assert load_split(nerfstudio, "train").notes["split"] == "train_filenames"


def test_per_frame_cameras_load_each_frame_with_its_own(both_layouts, tmp_path):
    _, nerfstudio = both_layouts

    def two_cameras(meta):
        for i, frame in enumerate(meta["frames"]):
            if i % 2:
                frame.update(fl_x=30.0, fl_y=31.0, cx=15.0, cy=17.0)

    images = load_split(_edit(nerfstudio, two_cameras, tmp_path), "train")
    meta = json.loads((nerfstudio / "transforms.json").read_text())
    wanted = {f["file_path"]: i for i, f in enumerate(meta["frames"])}
    for file, k in zip(images.files, images.intrinsics, strict=True):
        if wanted[file] % 2:
            assert (k.fx, k.fy, k.cx, k.cy) == (30.0, 31.0, 15.0, 17.0)
        else:
            assert (k.fx, k.cx) == (meta["fl_x"], meta["cx"])
    assert len({k.fx for k in images.intrinsics}) == 2


COEFFICIENTS = torch.tensor([0.08, -0.02, 0.001, -0.0015, 0.004], dtype=torch.float64)


def test_undistortion_inverts_the_distortion():
    g = torch.Generator().manual_seed(0)
    x, y = (torch.rand(2, 4000, generator=g, dtype=torch.float64) - 0.5) * 1.2
    xd, yd = distort(x, y, COEFFICIENTS)
    assert (xd - x).abs().max() > 1e-3  # a real distortion
    xu, yu = undistort(xd, yd, COEFFICIENTS)
    assert (xu - x).abs().max() < 1e-12 and (yu - y).abs().max() < 1e-12
    # Pure radial k1 on the x axis has a closed-form inverse: k1 x^3 + x - x_d = 0 has the one
    # real root of Cardano's formula (p = 1 / k1 > 0).
    k1 = 0.05
    xd = torch.linspace(-0.6, 0.6, 101, dtype=torch.float64)
    p, q = 1 / k1, -xd / k1
    s = torch.sqrt(q * q / 4 + p**3 / 27)
    closed = torch.sign(-q / 2 + s) * (-q / 2 + s).abs() ** (1 / 3)
    closed = closed + torch.sign(-q / 2 - s) * (-q / 2 - s).abs() ** (1 / 3)
    radial = torch.tensor([k1, 0, 0, 0, 0.0], dtype=torch.float64)
    xu, _ = undistort(xd, torch.zeros_like(xd), radial)
    assert (xu - closed).abs().max() < 1e-12


def test_distorted_rays_recover_the_directions_of_projected_points():
    camera = Intrinsics(80.0, 82.0, 33.0, 31.0, 64, 64, tuple(COEFFICIENTS.tolist()))
    c2w = look_at((3.0, -1.0, 2.0))
    g = torch.Generator().manual_seed(1)
    points = (torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    uv, z = project_points(points, camera, c2w)
    inside = (z > 0) & (uv >= 0).all(-1) & (uv < 64).all(-1)
    uv, points = uv[inside], points[inside]
    cols, rows = uv[:, 0].floor(), uv[:, 1].floor()
    offsets = torch.stack([uv[:, 0] - cols, uv[:, 1] - rows], dim=-1)
    n = len(points)
    rays = rays_for_pixels(
        c2w.expand(n, 4, 4),
        torch.tensor([camera.camera_vector()], dtype=torch.float64).expand(n, 9),
        rows.long(),
        cols.long(),
        offsets,
    )
    expected = points - c2w[:3, 3]
    expected = expected / expected.norm(dim=-1, keepdim=True)
    assert n > 100 and (rays.directions - expected).abs().max() < 1e-9
    # Whole images agree with per-pixel rays; without distortion the rays differ.
    image = pixel_rays(camera, c2w, dtype=torch.float64)
    ideal = pixel_rays(Intrinsics(80.0, 82.0, 33.0, 31.0, 64, 64), c2w, dtype=torch.float64)
    assert (image.directions - ideal.directions).abs().max() > 1e-3


def test_opencv_coefficients_are_read(both_layouts, tmp_path):
    _, nerfstudio = both_layouts

    def opencv(meta):
        meta.update(camera_model="OPENCV", k1=0.01, k2=-0.002, p1=0.0005, p2=0.0)

    images = load_split(_edit(nerfstudio, opencv, tmp_path), "test")
    assert images.intrinsics[0].distortion == (0.01, -0.002, 0.0005, 0.0, 0.0)
    assert images.camera_tensor().shape == (len(images), 9)


def test_without_split_lists_every_eighth_frame_is_held_out(both_layouts, tmp_path):
    _, nerfstudio = both_layouts

    def unlisted(meta):
        for key in ("train_filenames", "val_filenames", "test_filenames", "near", "far", "aabb"):
            meta.pop(key)
        meta["aabb_scale"] = 4

    root = _edit(nerfstudio, unlisted, tmp_path)
    meta = json.loads((root / "transforms.json").read_text())
    frames = sorted(f["file_path"] for f in meta["frames"])  # held out by file_path order
    dataset = load_dataset(root, split_every=4)
    assert dataset.train.files == [f for i, f in enumerate(frames) if i % 4]
    assert dataset.val.files == frames[::4]
    assert "every 4th frame by file_path" in dataset.train.notes["split"]
    # Bounds from the cameras (they all look at the origin): the box holds the scene.
    assert "camera positions" in dataset.train.notes["bounds"]
    assert dataset.train.notes["aabb_scale"] == 4 and "aabb_scale_note" in dataset.train.notes
    aabb = torch.tensor(dataset.train.aabb)
    assert (aabb[:3] < -0.5).all() and (aabb[3:] > 0.5).all()
    distances = dataset.train.c2w[:, :3, 3].norm(dim=-1)
    assert dataset.train.near < distances.min() - 1.0 < distances.max() + 1.0 < dataset.train.far


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: [m.pop(k) for k in ("fl_x", "camera_angle_x")], "no camera_angle_x and no fl_x"),
        (
            lambda m: m.update(camera_model="OPENCV_FISHEYE"),
            "camera_model 'OPENCV_FISHEYE' is not supported",
        ),
        (
            lambda m: m["train_filenames"].append("train/r_99.png"),
            "train_filenames lists 'train/r_99.png'",
        ),
        (lambda m: m.update(orientation_override="none"), "orientation_override is not supported"),
        (
            lambda m: m["frames"][0].update(mask_path="train/r_0.png"),
            "have a mask_path: all or none",
        ),
    ],
)
def test_bad_nerfstudio_files_exit_2_with_one_line(both_layouts, tmp_path, capsys, change, message):
    _, nerfstudio = both_layouts
    root = _edit(nerfstudio, change, tmp_path)
    status = train_main(["smoke", "--out", str(tmp_path / "run"), *smoke_overrides(root)])
    err = capsys.readouterr().err.strip()
    assert status == 2 and len(err.splitlines()) == 1 and message in err, err
    assert "transforms.json" in err
    assert not (tmp_path / "run").exists()
    with pytest.raises(DatasetError, match=r"transforms\.json"):
        load_dataset(root)


def test_the_distortion_helpers_are_finite_at_the_centre():
    zero = torch.zeros(3, dtype=torch.float64)
    x, y = undistort(zero, zero, COEFFICIENTS)
    assert torch.equal(x, zero) and torch.equal(y, zero)
    xd, yd = distort(torch.tensor(0.1, dtype=torch.float64), torch.tensor(0.0), COEFFICIENTS)
    # x s + p2 (r^2 + 2 x^2) with r^2 = 0.01: s = 1 + k1 r^2 + k2 r^4 + k3 r^6.
    expected = 0.1 * (1 + 0.08 * 0.01 - 0.02 * 1e-4 + 0.004 * 1e-6) - 0.0015 * 0.03
    assert math.isclose(float(xd), expected, rel_tol=1e-14)
    assert math.isclose(float(yd), 0.001 * 0.01, rel_tol=1e-12)  # p1 (r^2 + 2 y^2)


def test_partial_split_lists_fill_in_and_overlaps_are_refused(both_layouts, tmp_path):
    _, nerfstudio = both_layouts
    meta = json.loads((nerfstudio / "transforms.json").read_text())

    def no_val(m):
        m.pop("val_filenames")

    dataset = load_dataset(_edit(nerfstudio, no_val, tmp_path))
    assert dataset.val.name == "val" and dataset.val.files == meta["test_filenames"]
    assert "test_filenames (no val list)" in dataset.val.notes["split"]
    assert not set(dataset.train.files) & set(dataset.val.files)

    def overlap(m):
        m["test_filenames"].append(m["train_filenames"][0])

    with pytest.raises(DatasetError, match="listed for training and for evaluation"):
        load_dataset(_edit(nerfstudio, overlap, tmp_path / "b"))


def test_bounds_need_cameras_that_look_in_at_a_centre(both_layouts, tmp_path):
    _, nerfstudio = both_layouts

    def forward_facing(m):
        for key in ("near", "far", "aabb"):
            m.pop(key)
        for i, frame in enumerate(m["frames"]):
            pose = torch.eye(4, dtype=torch.float64)
            pose[:3, 3] = torch.tensor([0.1 * (i % 3), 0.05 * i, 0.0])
            frame["transform_matrix"] = pose.tolist()

    with pytest.raises(DatasetError, match="do not look in at a common centre"):
        load_split(_edit(nerfstudio, forward_facing, tmp_path), "train")


def test_a_distortion_that_folds_back_inside_the_image_is_refused(both_layouts, tmp_path):
    _, nerfstudio = both_layouts

    def folding(m):
        m.update(camera_model="OPENCV", k1=-0.9, k2=0.0, fl_x=10.0, fl_y=10.0)

    with pytest.raises(DatasetError, match="cannot be undone over the whole image"):
        load_split(_edit(nerfstudio, folding, tmp_path), "test")


def _with_masks(root, tmp_path, keep_left: bool):
    """A copy of the nerfstudio dataset with a mask per frame: all ones, or only the right half
    kept (0 = leave the pixel out, as nerfstudio reads masks)."""
    from nerf.io import write_image

    def masks(meta):
        (tmp_path / "edited" / "masks").mkdir()
        for i, frame in enumerate(meta["frames"]):
            mask = torch.ones(32, 32)
            if not keep_left:
                mask[:, :16] = 0.0
            write_image(tmp_path / "edited" / "masks" / f"{i}.png", mask)
            frame["mask_path"] = f"masks/{i}.png"

    return _edit(root, masks, tmp_path)


def test_masks_keep_pixels_out_of_training_draws_and_scores(both_layouts, tmp_path):
    from nerf.config import load_config
    from nerf.metrics import psnr
    from nerf.train.state import create_state, next_batch

    _, nerfstudio = both_layouts
    full = load_split(nerfstudio, "train")
    ones = load_split(_with_masks(nerfstudio, tmp_path / "a", keep_left=True), "train")
    assert ones.valid is not None and bool(ones.valid.all()) and "masks" in ones.notes
    white = torch.ones(3)
    error = torch.full((32, 32, 3), 0.02)
    error[:, :16] = 0.1  # larger errors on the left half
    pred = full.image(0, white) + error
    assert (
        ones.psnr(0, pred, white)
        == full.psnr(0, pred, white)
        == float(psnr(pred, full.image(0, white)))
    )

    root = _with_masks(nerfstudio, tmp_path / "b", keep_left=False)
    half = load_split(root, "train")
    assert not bool(half.valid[:, :, :16].any()) and bool(half.valid[:, :, 16:].all())
    truth = half.image(0, white)
    expected = float(psnr(pred[:, 16:].contiguous(), truth[:, 16:].contiguous()))
    assert math.isclose(half.psnr(0, pred, white), expected, rel_tol=1e-6)
    assert half.psnr(0, pred, white) != full.psnr(0, pred, white)

    config = load_config("smoke", [f"data.path={root}"])
    state = create_state(config, half)
    for _ in range(3):
        batch = next_batch(state, half)
        # Rays through the kept half only: every direction matches a kept pixel's.
        kept = torch.cat([half.rays(i)[:, 16:].reshape(-1).directions for i in range(len(half))])
        distance = torch.cdist(batch.rays.directions.double(), kept.double()).min(dim=1).values
        assert float(distance.max()) < 1e-6
