"""The real pipeline on the CI preset: configs/scenes/tiny.yaml through the reference renderer.

tiny.yaml holds a dense emissive Gaussian core at the origin that every camera sees unoccluded,
so the written dataset can be checked against the analytic density of gaussians.json: the core's
centre, projected with the cameras parsed back from the json, lands on opaque pixels of the
core's colour whose depth EXR is the expected termination distance of the analytic density
``int t T(t) sigma(t) dt / (1 - T)`` (integrated here independently, with numpy).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import nerf.reference
from nerf.cameras import Intrinsics, pixel_rays, project_points
from nerf.cli import make_scene_main as cli_main
from nerf.io import linear_to_srgb, read_depth_exr, read_image
from nerf.scene import make_dataset

TINY = Path(__file__).parent.parent / "configs" / "scenes" / "tiny.yaml"
CORE_EMISSION = torch.tensor([0.9, 0.5, 0.2])
SMALL = ["--resolution", "16", "--train-views", "2", "--val-views", "0", "--test-views", "1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "data"
    assert cli_main([str(TINY), str(out), "--quiet"]) == 0
    return out


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _expected_depth(gaussians: dict, origin: np.ndarray, direction: np.ndarray) -> float:
    """Expected termination distance along a ray of the analytic mixture (fine trapezoid rule)."""
    t = np.linspace(0.0, 8.0, 200_001)
    points = origin[None] + t[:, None] * direction[None]
    sigma = np.zeros_like(t)
    for volume in gaussians["volumes"]:
        for c, r, a in zip(
            volume["centers"], volume["radii"], volume["peak_densities"], strict=True
        ):
            sigma += a * np.exp(-((points - np.asarray(c)) ** 2).sum(-1) / (2 * r * r))
    dt = t[1] - t[0]
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (sigma[1:] + sigma[:-1]) * dt)])
    density = np.exp(-tau) * sigma  # the termination pdf, unnormalised
    return float((t * density).sum() / density.sum())


def test_tiny_layout_and_ground_truth(tiny):
    manifest = json.loads((tiny / "dataset.json").read_text())
    assert manifest["views"] == {"train": 6, "val": 1, "test": 3}
    assert set(manifest["ground_truth"]) == {"scene.yaml", "gaussians.json", "density_grid.npz"}
    assert {"torch", "numpy", "nerf", "OpenImageIO"} <= set(manifest["versions"])
    assert manifest["wall_time_s"] > 0 and manifest["seed"] == 0
    assert manifest["settings"]["render"]["integrator"] == "emission_absorption"
    for split, count in manifest["views"].items():
        for i in range(count):
            for suffix in (".png", ".exr", "_depth_z.exr", "_distance.exr", "_alpha.exr"):
                assert (tiny / split / f"r_{i}{suffix}").is_file()
    volumes = json.loads((tiny / "gaussians.json").read_text())["volumes"]
    assert [len(v["centers"]) for v in volumes] == [4]
    assert volumes[0]["centers"][0] == [0.0, 0.0, 0.0] and volumes[0]["peak_densities"][0] == 60.0
    grid = np.load(tiny / "density_grid.npz")
    density, bbox = grid["density"], grid["bbox"]
    assert density.shape == (32, 32, 32) and bbox.tolist() == [[-1.5] * 3, [1.5] * 3]
    # Node (i, j, k) sits at linspace(-1.5, 1.5, 32); the 8 nodes around the origin are at
    # |x| = sqrt(3) * 1.5 / 31 of the core's centre.
    r2 = 3 * (1.5 / 31) ** 2
    assert np.allclose(
        density[15:17, 15:17, 15:17], 60.0 * math.exp(-r2 / (2 * 0.25**2)), rtol=1e-4
    )
    assert density[0, 0, 0] < 1e-6 and density[0, 0, 31] < 1e-6


def test_tiny_cameras_project_the_core_centre_onto_opaque_pixels(tiny):
    centre = torch.zeros(3, dtype=torch.float64)
    gaussians = json.loads((tiny / "gaussians.json").read_text())
    checked = 0
    for split in ("train", "val", "test"):
        meta = json.loads((tiny / f"transforms_{split}.json").read_text())
        k = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], meta["w"], meta["h"])
        for frame in meta["frames"]:
            c2w = torch.tensor(frame["transform_matrix"], dtype=torch.float64)
            uv, z = project_points(centre, k, c2w)
            assert z > 0
            col, row = int(uv[0]), int(uv[1])
            png = read_image(tiny / f"{frame['file_path']}.png")
            assert png[row, col, 3] > 0.99
            assert torch.allclose(png[row, col, :3], linear_to_srgb(CORE_EMISSION), atol=0.02)
            ray = pixel_rays(k, c2w, dtype=torch.float64)[row, col]
            expected = _expected_depth(gaussians, ray.origins.numpy(), ray.directions.numpy())
            stem = tiny / frame["file_path"]
            distance = read_depth_exr(f"{stem}_distance.exr")
            assert abs(distance[row, col].item() - expected) < 1e-3
            depth_z = read_depth_exr(f"{stem}_depth_z.exr")
            cos = float(ray.directions @ -c2w[:3, 2])
            assert math.isclose(
                depth_z[row, col].item(), distance[row, col].item() * cos, rel_tol=1e-5
            )
            # Transparent background: the image corners see nothing.
            alpha = read_depth_exr(f"{stem}_alpha.exr", channel="A")
            assert torch.allclose(alpha, png[..., 3], atol=1 / 255)
            for r, c in ((0, 0), (0, -1), (-1, 0), (-1, -1)):
                assert png[r, c, 3] == 0.0 and (png[r, c, :3] == 0).all()
                assert math.isinf(distance[r, c].item())
            checked += 1
    assert checked == 10


RANDOM_BLOBS = """
volumes:
  - {type: gaussians, count: 3, spread: 0.5}
camera: {resolution: 12, views: {train: 2, val: 0, test: 1}}
ground_truth: {density_resolution: 8}
"""


def _same_dataset(a: Path, b: Path) -> bool:
    """Same files with the same bytes, EXRs compared by pixels (OpenImageIO stamps a DateTime)."""
    da, db = _digest(a), _digest(b)
    if set(da) != set(db):
        return False
    for name in da:
        if name == "dataset.json":  # holds the wall time
            continue
        if name.endswith(".exr"):
            pixels = [oiio.ImageBuf(str(d / name)).get_pixels(oiio.FLOAT) for d in (a, b)]
            if not np.array_equal(*pixels):
                return False
        elif da[name] != db[name]:
            return False
    return True


def test_same_seed_is_bitwise_reproducible_and_seed_changes_content(tmp_path):
    scene = tmp_path / "random.yaml"
    scene.write_text(RANDOM_BLOBS)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, "0"), (b, "0"), (c, "1")):
        assert cli_main([str(scene), str(out), "--quiet", "--seed", seed]) == 0
    assert _same_dataset(a, b)
    assert (a / "gaussians.json").read_text() != (c / "gaussians.json").read_text()
    assert not torch.equal(read_image(a / "train/r_0.exr"), read_image(c / "train/r_0.exr"))
    poses = [json.loads((d / "transforms_train.json").read_text())["frames"] for d in (a, c)]
    assert poses[0] != poses[1]  # the rig's random views follow the seed too


def test_resolved_scene_yaml_renders_the_same_dataset(tmp_path):
    first = tmp_path / "first"
    assert cli_main([str(TINY), str(first), "--quiet", *SMALL]) == 0
    again = tmp_path / "again"
    assert cli_main([str(first / "scene.yaml"), str(again), "--quiet"]) == 0
    assert _same_dataset(first, again)


def test_failing_renderer_leaves_previous_dataset_intact(tmp_path, monkeypatch, capsys):
    out = tmp_path / "data"
    assert cli_main([str(TINY), str(out), "--quiet", *SMALL]) == 0
    before = _digest(out)
    real = nerf.reference.render_emission_absorption
    calls = []

    def dies_midway(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C while the second view renders
        return real(*args, **kwargs)

    monkeypatch.setattr(nerf.reference, "render_emission_absorption", dies_midway)
    status = cli_main([str(TINY), str(out), "--quiet", "--overwrite", "--seed", "7", *SMALL])
    assert status == 130 and "intact" in capsys.readouterr().err
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]

    def raises(*args, **kwargs):
        raise RuntimeError("renderer bug")

    monkeypatch.setattr(nerf.reference, "render_emission_absorption", raises)
    with pytest.raises(RuntimeError, match="renderer bug"):
        make_dataset(TINY, out, overwrite=True, progress=False)
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_existing_dataset_needs_overwrite(tiny, capsys):
    before = _digest(tiny)
    assert cli_main([str(TINY), str(tiny), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1
    assert _digest(tiny) == before


SURFACE_SCENE = """
surfaces:
  - shape: icosphere
    radius: 0.5
    subdivisions: 4
    material: {albedo: [0.5, 0.5, 0.5]}
environment: {type: uniform, color: [0.9, 0.8, 0.7]}
camera: {resolution: 12, views: {train: 1, val: 0, test: 1}}
render: {integrator: path, spp: 2, max_depth: 2, pixel_samples: 1}
"""


def test_path_traced_surface_has_transparent_background_normals_and_depth(tmp_path):
    scene = tmp_path / "sphere.yaml"
    scene.write_text(SURFACE_SCENE)
    out = tmp_path / "data"
    assert cli_main([str(scene), str(out), "--quiet"]) == 0
    assert (out / "surfaces.ply").is_file()
    for split in ("train", "test"):
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        k = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], meta["w"], meta["h"])
        c2w = torch.tensor(meta["frames"][0]["transform_matrix"], dtype=torch.float64)
        uv, _ = project_points(torch.zeros(3, dtype=torch.float64), k, c2w)
        col, row = int(uv[0]), int(uv[1])
        stem = out / meta["frames"][0]["file_path"]
        png = read_image(f"{stem}.png")
        assert png[row, col, 3] == 1.0
        # The bright environment lights the sphere but is not baked into the background.
        assert png[row, col, :3].min() > 0.1
        for r, c in ((0, 0), (0, -1), (-1, 0), (-1, -1)):
            assert png[r, c, 3] == 0.0 and (png[r, c, :3] == 0).all()
        ray = pixel_rays(k, c2w, dtype=torch.float64)[row, col]
        b = float(ray.origins @ ray.directions)
        expected = -b - math.sqrt(b * b - (float(ray.origins @ ray.origins) - 0.25))
        distance = read_depth_exr(f"{stem}_distance.exr")
        assert abs(distance[row, col].item() - expected) < 0.01  # icosphere vs sphere
        stderr = read_image(f"{stem}_stderr.exr")
        assert (stderr >= 0).all() and stderr[0, 0].abs().max() == 0  # no noise where empty
        normal = read_image(f"{stem}_normal.exr")[row, col]
        point = ray.origins + distance[row, col].item() * ray.directions
        assert torch.dot(normal.double(), point / point.norm()) > 0.98
