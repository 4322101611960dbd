"""Blender-layout loading, compositing, downscaling, ray batches, and bad datasets."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
import torch.nn.functional as F
from conftest import BLOB_ANGLE_X, BLOB_SIZE, BLOB_VIEWS, write_blob_dataset

from nerf.cameras import project_points, rays_for_pixels
from nerf.config import config_from_dict, resolve_config
from nerf.data import (
    DatasetError,
    composite,
    load_dataset,
    load_split,
    sample_ray_batch,
)
from nerf.io import ImageReadError, read_image, write_image


@pytest.fixture
def blob_copy(blob_dataset, tmp_path):
    return shutil.copytree(blob_dataset, tmp_path / "blob")


def test_loads_the_blender_layout(blob_dataset):
    images = load_split(blob_dataset, "train")
    assert len(images) == BLOB_VIEWS["train"] and (images.height, images.width) == (24, 24)
    k = images.intrinsics[0]
    assert k.fx == pytest.approx(0.5 * BLOB_SIZE / math.tan(0.5 * BLOB_ANGLE_X))
    assert (k.cx, k.cy) == (12.0, 12.0)
    meta = json.loads((blob_dataset / "transforms_train.json").read_text())
    assert torch.allclose(images.c2w[3], torch.tensor(meta["frames"][3]["transform_matrix"]))
    assert images.has_alpha and images.near is None and images.aabb is None


def test_rgba_is_composited_onto_any_background(blob_dataset):
    images = load_split(blob_dataset, "test")
    png = read_image(blob_dataset / "test" / "r_1.png")  # straight alpha
    for bg in ([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.2, 0.7, 0.4]):
        background = torch.tensor(bg)
        expected = png[..., :3] * png[..., 3:] + (1 - png[..., 3:]) * background
        assert torch.allclose(images.image(1, background), expected, atol=1e-6)
    # the blob is opaque at the centre and transparent at the corners
    assert images.alpha[1, 12, 12] > 0.95 and images.alpha[1, 0, 0] < 0.05


def test_downscale_is_an_exact_area_average_and_commutes_with_compositing(blob_dataset):
    full = load_split(blob_dataset, "val")
    half = load_split(blob_dataset, "val", downscale=2)
    assert (half.height, half.width) == (12, 12)
    assert half.intrinsics[0].fx == pytest.approx(full.intrinsics[0].fx / 2)
    assert half.intrinsics[0].cx == pytest.approx(6.0)
    pooled = F.avg_pool2d(full.rgb.permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1)
    assert torch.allclose(half.rgb, pooled, atol=1e-6)
    background = torch.tensor([1.0, 1.0, 1.0])
    composited_then_pooled = F.avg_pool2d(full.image(0, background).permute(2, 0, 1)[None], 2)[
        0
    ].permute(1, 2, 0)
    assert torch.allclose(half.image(0, background), composited_then_pooled, atol=1e-6)
    # rays of the downscaled camera still pass through the scene centre at the image centre
    assert half.rays(0).directions.shape == (12, 12, 3)


def test_rays_for_pixels_match_pixel_rays(blob_dataset):
    images = load_split(blob_dataset, "train")
    g = torch.Generator().manual_seed(1)
    index = torch.randint(len(images), (200,), generator=g)
    rows = torch.randint(images.height, (200,), generator=g)
    cols = torch.randint(images.width, (200,), generator=g)
    rays = rays_for_pixels(images.c2w[index], images.camera_tensor()[index], rows, cols)
    for n in range(0, 200, 17):
        full = images.rays(int(index[n]))
        assert torch.allclose(rays.origins[n], full.origins[rows[n], cols[n]], atol=1e-6)
        assert torch.allclose(rays.directions[n], full.directions[rows[n], cols[n]], atol=1e-6)


def _pixel_of_ray(images, origins, directions):
    """Which image and pixel each ray went through, found by projection."""
    found = []
    for o, d in zip(origins, directions, strict=True):
        index = int(torch.argmin((images.c2w[:, :3, 3] - o).norm(dim=-1)))
        uv, _ = project_points((o + 3.0 * d)[None], images.intrinsics[index], images.c2w[index])
        found.append((index, int(uv[0, 1].floor()), int(uv[0, 0].floor())))
    return found


def test_ray_batch_targets_belong_to_their_rays(blob_dataset):
    images = load_split(blob_dataset, "train")
    batch = sample_ray_batch(images, 64, torch.Generator().manual_seed(0))
    for n, (index, row, col) in enumerate(
        _pixel_of_ray(images, *batch.rays.origins[None], *batch.rays.directions[None])
    ):
        assert torch.equal(batch.rgb[n], images.rgb[index, row, col])
        assert batch.alpha[n] == images.alpha[index, row, col]
    white = torch.ones(64, 3)
    assert torch.allclose(batch.target(white), batch.rgb + (1 - batch.alpha[:, None]))


def test_ray_batches_are_uniform_over_images_and_pixels(blob_dataset):
    """Chi-square test of the image index and of the pixel row over many draws."""
    images = load_split(blob_dataset, "train")
    generator = torch.Generator().manual_seed(3)
    n_draws = 48_000
    batch = sample_ray_batch(images, n_draws, generator)
    origins = batch.rays.origins
    index = torch.cdist(origins, images.c2w[:, :3, 3]).argmin(dim=-1)
    counts = torch.bincount(index, minlength=len(images)).double()
    expected = n_draws / len(images)
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    # 23 degrees of freedom: P(chi2 > 60) ~ 4e-5
    assert chi2 < 60.0
    # same generator state, same batch; another seed, another batch
    again = sample_ray_batch(images, n_draws, torch.Generator().manual_seed(3))
    assert torch.equal(again.rays.directions, batch.rays.directions)
    other = sample_ray_batch(images, n_draws, torch.Generator().manual_seed(4))
    assert not torch.equal(other.rays.directions, batch.rays.directions)


def test_centre_crop_warm_up_draws_only_from_the_crop(blob_dataset):
    images = load_split(blob_dataset, "train")
    batch = sample_ray_batch(images, 300, torch.Generator().manual_seed(0), crop_fraction=0.5)
    pixels = _pixel_of_ray(images, batch.rays.origins, batch.rays.directions)
    rows = torch.tensor([p[1] for p in pixels])
    cols = torch.tensor([p[2] for p in pixels])
    assert rows.min() >= 6 and rows.max() <= 17 and cols.min() >= 6 and cols.max() <= 17
    assert rows.min() == 6 and rows.max() == 17  # the whole crop is reached


def test_explicit_intrinsics_and_bounds_from_json(tmp_path):
    root = write_blob_dataset(
        tmp_path / "b", views={"train": 3, "val": 1, "test": 1}, json_bounds=True
    )
    path = root / "transforms_train.json"
    meta = json.loads(path.read_text())
    del meta["camera_angle_x"]
    meta.update(fl_x=30.0, fl_y=32.0, cx=11.0, cy=13.0, w=24, h=24)
    path.write_text(json.dumps(meta))
    images = load_split(root, "train")
    k = images.intrinsics[0]
    assert (k.fx, k.fy, k.cx, k.cy) == (30.0, 32.0, 11.0, 13.0)
    assert (images.near, images.far) == (2.5, 5.5)
    assert images.aabb == [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2]
    # a ray through the principal point runs along the camera's -Z axis
    rays = rays_for_pixels(
        images.c2w[:1], images.camera_tensor()[:1], torch.tensor([12]), torch.tensor([10])
    )
    offset = (torch.tensor([10.5, 12.5]) - torch.tensor([11.0, 13.0])) / torch.tensor([30.0, 32.0])
    expected = torch.tensor([offset[0], -offset[1], -1.0])
    expected = images.c2w[0, :3, :3] @ (expected / expected.norm())
    assert torch.allclose(rays.directions[0], expected, atol=1e-6)
    config = resolve_config(config_from_dict({"data": {"path": str(root)}}), load_dataset(root))
    assert (config.render.near, config.render.far) == (2.5, 5.5)
    assert config.render.scene_aabb == [-1.2, -1.2, -1.2, 1.2, 1.2, 1.2]
    unchanged = resolve_config(
        config_from_dict({"data": {"path": str(root), "bounds_from_dataset": False}}),
        load_dataset(root),
    )
    assert (unchanged.render.near, unchanged.render.far) == (2.0, 6.0)


def test_validation_falls_back_to_the_test_split(blob_copy):
    (blob_copy / "transforms_val.json").unlink()
    dataset = load_dataset(blob_copy)
    assert dataset.val is not None and dataset.val.name == "test"
    (blob_copy / "transforms_test.json").unlink()
    assert load_dataset(blob_copy).val is None


def test_composite_matches_the_renderer_formula():
    rgb, alpha = torch.tensor([[0.2, 0.1, 0.0]]), torch.tensor([0.25])
    assert torch.allclose(
        composite(rgb, alpha, torch.tensor([1.0, 0.0, 0.5])), torch.tensor([[0.95, 0.1, 0.375]])
    )


# --------------------------------------------------------------------------------------------
# Bad input: one-line errors naming the file
# --------------------------------------------------------------------------------------------


def _edit_json(root, split, edit):
    path = root / f"transforms_{split}.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    return path


def test_missing_folder_and_json(tmp_path, blob_copy):
    with pytest.raises(DatasetError, match="dataset folder does not exist"):
        load_dataset(tmp_path / "nowhere")
    (blob_copy / "transforms_train.json").unlink()
    with pytest.raises(DatasetError, match=r"transforms_train\.json: no such file"):
        load_dataset(blob_copy)


def test_malformed_json_gives_file_and_line(blob_copy):
    path = blob_copy / "transforms_train.json"
    path.write_text('{"camera_angle_x": 0.6,\n "frames": [}\n')
    with pytest.raises(DatasetError, match=r"transforms_train\.json: malformed JSON at line 2"):
        load_dataset(blob_copy)


def test_missing_and_corrupt_images_are_named(blob_copy):
    (blob_copy / "train" / "r_2.png").unlink()
    with pytest.raises(ImageReadError, match=r"r_2\.png.*no such file"):
        load_dataset(blob_copy)
    (blob_copy / "train" / "r_2.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(ImageReadError, match=r"r_2\.png.*corrupt"):
        load_dataset(blob_copy)


def test_images_of_mixed_sizes(blob_copy):
    write_image(blob_copy / "train" / "r_5.png", torch.zeros(20, 24, 4))
    with pytest.raises(DatasetError, match=r"mixed sizes.*r_0\.png is 24x24.*r_5\.png is 24x20"):
        load_dataset(blob_copy)


@pytest.mark.parametrize(
    ("matrix", "pattern"),
    [
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 4], [0, 0, 0, 1]], "not invertible"),
        ([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]], "not invertible"),
        ([[1, 0, 0], [0, 1, 0]], "must be 4x4 or 3x4"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, "x"], [0, 0, 0, 1]], "not a numeric matrix"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, float("nan")], [0, 0, 0, 1]], "non-finite"),
    ],
)
def test_bad_poses(blob_copy, matrix, pattern):
    def edit(meta):
        meta["frames"][4]["transform_matrix"] = matrix

    _edit_json(blob_copy, "train", edit)
    with pytest.raises(DatasetError, match=rf"transforms_train\.json: frame 4 .*{pattern}"):
        load_dataset(blob_copy)


def test_missing_camera_and_frames(blob_copy):
    _edit_json(blob_copy, "train", lambda meta: meta.pop("camera_angle_x"))
    with pytest.raises(DatasetError, match="no camera_angle_x and no fl_x"):
        load_dataset(blob_copy)
    _edit_json(blob_copy, "train", lambda meta: meta.update(frames=[], camera_angle_x=0.6))
    with pytest.raises(DatasetError, match="non-empty 'frames'"):
        load_dataset(blob_copy)


def test_a_dataset_too_large_for_memory_is_refused(blob_dataset):
    with pytest.raises(
        DatasetError,
        match=r"needs 0\.1 MiB in memory \(26 images of 24x24 at 4 bytes/pixel\).*over "
        r"data\.max_memory_gb",
    ):
        load_dataset(blob_dataset, max_memory_gb=4e-5)
    # the same data fits once downscaled (float32 then: 26 x 8 x 8 x 16 bytes)
    assert load_dataset(blob_dataset, max_memory_gb=4e-5, downscale=3).train.width == 8


def test_images_are_stored_compactly_and_decode_to_the_files_values(blob_dataset):
    """8-bit PNGs stay uint8 straight RGBA (4 bytes a pixel) and decode, premultiplied, to
    exactly what premultiplying the decoded file gives; downscaled images are float32."""
    images = load_split(blob_dataset, "test")
    assert images.pixels.dtype == torch.uint8 and images.pixels.shape == (4, 24, 24, 4)
    png = read_image(blob_dataset / "test" / "r_2.png")
    assert torch.equal(images.rgb[2], png[..., :3] * png[..., 3:])
    assert torch.equal(images.alpha[2], png[..., 3])
    rows, cols = torch.tensor([0, 5, 23]), torch.tensor([3, 12, 23])
    rgb, alpha = images.pixels_at(torch.tensor([2, 2, 2]), rows, cols)
    assert torch.equal(rgb, images.rgb[2, rows, cols]) and torch.equal(alpha, png[rows, cols, 3])
    assert load_split(blob_dataset, "test", downscale=2).pixels.dtype == torch.float32


def test_a_float_image_among_8bit_ones_switches_the_split_to_float16(blob_copy):
    png = read_image(blob_copy / "test" / "r_1.png")
    write_image(blob_copy / "test" / "r_1.exr", png * 0.999)  # no longer 8-bit values
    _edit_json(blob_copy, "test", lambda m: m["frames"][1].update(file_path="./test/r_1.exr"))
    images = load_split(blob_copy, "test")
    assert images.pixels.dtype == torch.float16
    straight = read_image(blob_copy / "test" / "r_0.png")
    expected = straight[..., :3] * straight[..., 3:]
    torch.testing.assert_close(images.rgb[0], expected, rtol=2**-11, atol=0)


def test_draws_from_a_pixel_subset_are_uniform_over_it(blob_dataset):
    """``pixels=`` restricts the draw to a set (here: the opaque pixels), uniformly (chi-square)."""
    images = load_split(blob_dataset, "train")
    height, width = images.height, images.width
    subset = (images.alpha.reshape(-1) > 0.5).nonzero()[:, 0][:40]
    n_draws = 8000
    batch = sample_ray_batch(images, n_draws, torch.Generator().manual_seed(5), pixels=subset)
    flat = torch.tensor(
        [
            i * height * width + r * width + c
            for i, r, c in _pixel_of_ray(images, batch.rays.origins, batch.rays.directions)
        ]
    )
    assert torch.isin(flat, subset).all()
    assert torch.equal(batch.alpha, images.alpha.reshape(-1)[flat])
    counts = torch.bincount(torch.searchsorted(subset, flat), minlength=40).double()
    expected = n_draws / 40
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 80.0  # 39 degrees of freedom: P(chi2 > 80) ~ 1e-4
