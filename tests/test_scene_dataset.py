"""The dataset writer: Blender layout, cameras that load back, transparency, atomic replacement.

These tests drive the writer with an analytic renderer (an opaque emissive sphere), so the
expected pixel values, depths and alphas are closed forms; the real presets are rendered in
``test_scene_presets.py``.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest
import torch

from nerf.cameras import Intrinsics, Rays, pixel_rays, project_points
from nerf.errors import DatasetError
from nerf.io import linear_to_srgb, read_depth_exr, read_image
from nerf.scene.dataset import RayRender, write_dataset
from nerf.scene.rig import RigConfig, ViewCounts, make_rig

CENTER = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
RADIUS = 0.5
COLOR = torch.tensor([0.8, 0.4, 0.2])
BBOX = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))


def sphere_hit(rays: Rays) -> torch.Tensor:
    """Distance to the sphere along each unit ray, inf on a miss: ``(N,)`` float64."""
    o, d = rays.origins.to(torch.float64), rays.directions.to(torch.float64)
    oc = o - CENTER
    b = (oc * d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - RADIUS**2)
    t = -b - disc.clamp_min(0).sqrt()
    return torch.where((disc > 0) & (t > 0), t, torch.full_like(t, math.inf))


def sphere_renderer(rays: Rays, seed: int) -> RayRender:
    t = sphere_hit(rays)
    hit = torch.isfinite(t)
    alpha = hit.to(torch.float32)
    points = rays.origins.double() + torch.where(hit, t, 0.0)[:, None] * rays.directions.double()
    normals = torch.where(hit[:, None], (points - CENTER) / RADIUS, 0.0).float()
    return RayRender(alpha[:, None] * COLOR, alpha, t.float(), normals)


def _rig(n_train=3, n_val=1, n_test=2, resolution=24):
    config = RigConfig(
        resolution=resolution, views=ViewCounts(train=n_train, val=n_val, test=n_test)
    )
    return make_rig(config, BBOX, seed=0)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_written_dataset_loads_back_with_cameras_intact(tmp_path):
    out = write_dataset(tmp_path / "ds", _rig(), sphere_renderer, aabb=BBOX, seed=1, progress=False)
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["views"] == {"train": 3, "val": 1, "test": 2}
    for split in ("train", "val", "test"):
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        assert {
            "camera_angle_x",
            "fl_x",
            "fl_y",
            "cx",
            "cy",
            "w",
            "h",
            "near",
            "far",
            "aabb",
        } <= set(meta)
        k = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], meta["w"], meta["h"])
        assert math.isclose(k.fx, meta["fl_x"]) and math.isclose(k.cx, meta["cx"])
        for i, frame in enumerate(meta["frames"]):
            assert frame["file_path"] == f"./{split}/r_{i}"
            c2w = torch.tensor(frame["transform_matrix"], dtype=torch.float64)
            assert c2w.shape == (4, 4)
            # The camera looks at the origin from radius 4 (OpenGL: -Z is forward).
            assert torch.allclose(c2w[:3, 3].norm(), torch.tensor(4.0, dtype=torch.float64))
            uv, _ = project_points(CENTER, k, c2w)
            col, row = int(uv[0]), int(uv[1])
            png = read_image(out / f"{frame['file_path']}.png")
            assert png.shape == (meta["h"], meta["w"], 4)
            assert png[row, col, 3] == 1.0
            srgb = linear_to_srgb(COLOR)
            assert torch.allclose(png[row, col, :3], srgb, atol=1 / 255)
            # Depth at that pixel: the analytic distance along the pixel's ray.
            ray = pixel_rays(k, c2w, dtype=torch.float64)[row, col]
            expected = sphere_hit(Rays(ray.origins[None], ray.directions[None]))[0].item()
            distance = read_depth_exr(out / f"{split}/r_{i}_distance.exr")
            assert math.isclose(distance[row, col].item(), expected, rel_tol=1e-5)
            z = read_depth_exr(out / f"{split}/r_{i}_depth_z.exr")
            cos = (ray.directions * -c2w[:3, 2]).sum().item()
            assert math.isclose(z[row, col].item(), expected * cos, rel_tol=1e-5)
            # Where rays miss: alpha 0, colour 0, infinite depth.
            miss = png[..., 3] == 0
            assert miss[0, 0] and miss.any()
            assert (png[miss][:, :3] == 0).all()
            assert torch.isinf(distance[miss]).all()
            exr = read_image(out / f"{split}/r_{i}.exr")
            assert torch.allclose(exr[row, col], torch.cat([COLOR, torch.ones(1)]))
            normal = read_image(out / f"{split}/r_{i}_normal.exr")
            assert torch.allclose(normal[row, col].norm(), torch.tensor(1.0), atol=1e-4)


def test_straight_alpha_divides_premultiplied_colour(tmp_path):
    def half_transparent(rays: Rays, seed: int) -> RayRender:
        n = len(rays)
        alpha = torch.full((n,), 0.5)
        return RayRender(alpha[:, None] * COLOR, alpha, torch.full((n,), 3.0))

    out = write_dataset(
        tmp_path / "ds", _rig(1, 0, 0, 8), half_transparent, aabb=BBOX, seed=0, progress=False
    )
    png = read_image(out / "train/r_0.png")
    assert torch.allclose(png[..., 3], torch.tensor(128 / 255))
    assert torch.allclose(png[0, 0, :3], linear_to_srgb(COLOR), atol=1 / 255)
    alpha = read_depth_exr(out / "train/r_0_alpha.exr", channel="A")
    assert torch.allclose(alpha, torch.tensor(0.5))
    assert not (out / "train/r_0_normal.exr").exists()


class Boom(RuntimeError):
    pass


@pytest.mark.parametrize("error", [Boom, KeyboardInterrupt])
def test_failed_render_leaves_previous_dataset_byte_identical(tmp_path, error):
    out = write_dataset(tmp_path / "ds", _rig(), sphere_renderer, aabb=BBOX, seed=0, progress=False)
    before = _digest(out)
    calls = []

    def failing(rays: Rays, seed: int) -> RayRender:
        calls.append(1)
        if len(calls) == 3:  # midway: after two views were written to the temporary folder
            raise error("renderer died")
        return sphere_renderer(rays, seed)

    with pytest.raises(error):
        write_dataset(out, _rig(), failing, aabb=BBOX, seed=5, overwrite=True, progress=False)
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_overwrite_replaces_and_refuses_without_flag_or_foreign_folder(tmp_path):
    out = write_dataset(tmp_path / "ds", _rig(), sphere_renderer, aabb=BBOX, seed=0, progress=False)
    with pytest.raises(DatasetError, match="--overwrite"):
        write_dataset(out, _rig(), sphere_renderer, aabb=BBOX, seed=0, progress=False)
    (out / "stale.txt").write_text("old")
    write_dataset(
        out, _rig(2, 0, 0), sphere_renderer, aabb=BBOX, seed=0, overwrite=True, progress=False
    )
    assert not (out / "stale.txt").exists()
    assert json.loads((out / "dataset.json").read_text())["views"]["train"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not a dataset"):
        write_dataset(
            foreign, _rig(), sphere_renderer, aabb=BBOX, seed=0, overwrite=True, progress=False
        )
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_rig_is_seeded_and_near_far_hold_the_box():
    a, b = _rig(), _rig()
    assert torch.equal(a.splits["train"].poses, b.splits["train"].poses)
    other = make_rig(RigConfig(views=ViewCounts(train=3, val=1, test=2)), BBOX, seed=1)
    assert not torch.equal(a.splits["train"].poses, other.splits["train"].poses)
    assert not torch.equal(a.splits["train"].poses[:1], a.splits["val"].poses)
    # Train/val cameras on the upper hemisphere at the radius; near/far bracket the box corners.
    for split in ("train", "val", "test"):
        eyes = a.splits[split].poses[:, :3, 3]
        assert torch.allclose(eyes.norm(dim=-1), torch.tensor(4.0, dtype=torch.float64))
        assert (eyes[:, 2] > 0).all()
        corners = torch.tensor(
            [[x, y, z] for x in (-1.5, 1.5) for y in (-1.5, 1.5) for z in (-1.5, 1.5)]
        )
        dist = (corners[None].double() - eyes[:, None]).norm(dim=-1)
        assert (dist >= a.near).all() and (dist <= a.far).all()


def test_pixel_samples_give_the_box_filtered_pixel_and_its_standard_error():
    """A vertical edge at u = 8.3: pixel column 8 is 70 % covered. Area sampling estimates the
    coverage (and the colour's spread) without bias; the centre ray sees a point sample."""
    from nerf.scene.views import render_view

    intrinsics = Intrinsics(fx=16.0, fy=16.0, cx=8.3, cy=8.0, width=16, height=16)
    c2w = torch.eye(4)  # looking down -z; image u grows with +x

    def edge(rays: Rays, seed: int) -> RayRender:
        inside = (rays.directions[:, 0] > 0).double()
        n = len(rays)
        return RayRender(inside[:, None].expand(n, 3), inside, torch.full((n,), 2.0))

    point = render_view(edge, intrinsics, c2w, seed=0, pixel_samples=1)
    assert point.alpha[:, 8].eq(1.0).all() and point.alpha[:, 7].eq(0.0).all()
    samples = 256
    area = render_view(edge, intrinsics, c2w, seed=0, pixel_samples=samples)
    column = area.alpha[:, 8]
    sigma = math.sqrt(0.7 * 0.3 / samples / 16)  # of the column mean
    assert abs(float(column.mean()) - 0.7) < 4 * sigma
    assert area.alpha[:, 9:].eq(1.0).all() and area.alpha[:, :8].eq(0.0).all()
    # The standard error is the spread of the passes: sqrt(p (1 - p) / S) on the edge column.
    expected = math.sqrt(0.7 * 0.3 / samples)
    assert float(area.rgb_error[:, 8, 0].mean()) == pytest.approx(expected, rel=0.1)
    assert area.rgb_error[:, 9:].eq(0.0).all()
    # Depth where something was hit, the same seed the same image.
    assert torch.allclose(area.distance[:, 9:], torch.tensor(2.0))
    again = render_view(edge, intrinsics, c2w, seed=0, pixel_samples=samples)
    assert torch.equal(again.alpha, area.alpha)


def test_depth_samples_average_the_first_passes_distances_and_nothing_else():
    """With ``depth_samples`` D of S passes, the renderer is told which rays' distances are
    wanted (those of passes 0..D-1, whatever the grouping of passes into calls); the pixel's
    distance is their mean, while alpha and colour still average every pass."""
    from nerf.scene.views import render_view

    intrinsics = Intrinsics(fx=8.0, fy=8.0, cx=4.0, cy=4.0, width=8, height=8)
    c2w = torch.eye(4)
    n, samples, wanted_passes = 64, 10, 4
    masks = []

    def ramp(rays: Rays, seed: int, depth: torch.Tensor | None = None) -> RayRender:
        """Distance = 1 + x-offset of the ray (varies over the pixel); NaN where not wanted."""
        k = len(rays)
        distance = 1.0 + rays.directions[:, 0].double()
        if depth is not None:
            masks.append(depth.clone())
            distance = torch.where(depth, distance, math.nan)
        alpha = torch.full((k,), 0.5, dtype=torch.float64)
        return RayRender(alpha[:, None].expand(k, 3), alpha, distance)

    # Chunks of 3 passes' rays: the mask crosses the calls' boundaries.
    some = render_view(ramp, intrinsics, c2w, 0, 3 * n, samples, depth_samples=wanted_passes)
    expected = (torch.arange(samples) < wanted_passes).repeat_interleave(n)
    assert torch.equal(torch.cat(masks), expected[3 * n :])  # the first call needs every depth
    first = render_view(ramp, intrinsics, c2w, 0, 3 * n, wanted_passes)
    torch.testing.assert_close(some.distance, first.distance, rtol=1e-6, atol=0)
    every = render_view(ramp, intrinsics, c2w, 0, 3 * n, samples)
    assert float((every.distance - some.distance).abs().max()) > 1e-3  # other points, other mean
    assert torch.equal(some.alpha, every.alpha) and torch.equal(some.rgb, every.rgb)
    # A renderer without the keyword is never given it when every depth is wanted.
    masks.clear()
    render_view(ramp, intrinsics, c2w, 0, 3 * n, samples, depth_samples=samples)
    assert masks == []
    with pytest.raises(ValueError, match="depth_samples"):
        render_view(ramp, intrinsics, c2w, 0, 3 * n, samples, depth_samples=0)


def test_a_pixel_that_its_first_depth_passes_miss_takes_its_depth_from_later_ones():
    """An edge covering a tenth of a column of pixels: most of those pixels' first D passes
    miss it. Their later passes' distances are wanted until one hits, so every pixel with
    alpha has the edge's distance; pixels hit early keep their first D passes alone."""
    from nerf.scene.views import ALPHA_EPSILON, render_view

    intrinsics = Intrinsics(fx=8.0, fy=8.0, cx=4.0, cy=4.0, width=8, height=8)
    c2w = torch.eye(4)
    n, samples, depth_samples = 64, 32, 4
    masks = []

    def edge(rays: Rays, seed: int, depth: torch.Tensor | None = None) -> RayRender:
        """Opaque at distance 2 right of image column u = 5.9; NaN distance where not wanted."""
        d = rays.directions.double()
        u = intrinsics.cx + intrinsics.fx * d[:, 0] / -d[:, 2]
        hit = u > 5.9
        distance = torch.where(hit, 2.0, math.inf)
        if depth is not None:
            masks.append(depth.clone())
            distance = torch.where(depth, distance, math.nan)
        alpha = hit.double()
        return RayRender(alpha[:, None].expand(-1, 3), alpha, distance)

    view = render_view(edge, intrinsics, c2w, 3, 2 * n, samples, depth_samples=depth_samples)
    every = render_view(edge, intrinsics, c2w, 3, 2 * n, samples)
    assert torch.equal(view.alpha, every.alpha) and torch.equal(view.rgb, every.rgb)
    seen = view.alpha > ALPHA_EPSILON
    assert bool(seen[:, 6:].all()) and not bool(seen[:, :5].any())
    assert float(view.alpha[:, 5].max()) < 0.5  # the column the edge crosses: partly covered
    assert torch.equal(view.distance[seen], torch.full_like(view.distance[seen], 2.0))
    assert bool(torch.isinf(view.distance[~seen]).all())
    # Beyond the first D passes, distances were asked for in the edge's column and the empty
    # columns (no hit yet), and never in the columns the first passes hit.
    later = torch.cat(masks).reshape(-1, 8, 8)  # groups of 2 passes: the first 2 ask all
    assert later.shape[0] == samples - depth_samples
    assert bool(later[:, :, 5].any()) and not bool(later[:, :, 6:].any())
    assert bool(later[:, :, :5].all())
