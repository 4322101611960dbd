"""nerf-export end to end on the smoke run's model, and its refusals of bad arguments."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from nerf.cli import export_main
from nerf.config import load_config
from nerf.export import export_run
from nerf.render.image import density_fn
from nerf.train.checkpoint import load_trained
from nerf.train.state import scene_aabb

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def exported(smoke_run, tmp_path_factory):
    _, run_dir = smoke_run
    out = tmp_path_factory.mktemp("export")
    result = export_run(
        run_dir,
        mesh=out / "mesh.ply",
        points=out / "points.ply",
        density=out / "density.npz",
        resolution=32,
        progress=False,
        echo=lambda message: None,
    )
    return run_dir, out, result


def test_mesh_is_the_level_set_of_the_field_with_its_colours(exported):
    run_dir, out, result = exported
    mesh = trimesh.load(out / "mesh.ply", force="mesh", process=False)
    assert len(mesh.faces) == result["mesh"]["faces"] > 100
    config = load_config(run_dir / "config.yaml")
    coarse, fine, _, _ = load_trained(run_dir, config)
    sigma = density_fn(fine if fine is not None else coarse, False)
    with torch.inference_mode():
        values = sigma(torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32))
    # Vertices sit on the iso-surface: the field's density there is near the level (linear
    # interpolation along grid edges of a smooth field), far from the grid's range.
    level = result["mesh"]["level"]
    assert np.median(np.abs(values.numpy() - level)) < 0.5 * level
    box = np.asarray(scene_aabb(config)).reshape(2, 3)
    assert (mesh.vertices >= box[0] - 0.1).all() and (mesh.vertices <= box[1] + 0.1).all()
    colours = np.asarray(mesh.visual.vertex_colors)
    assert colours.shape == (len(mesh.vertices), 4) and colours[:, :3].std() > 0


def test_density_grid_holds_the_field_at_the_grid_points(exported):
    run_dir, out, result = exported
    with np.load(out / "density.npz") as data:
        grid, bbox, level = data["density"], data["bbox"], float(data["level"])
    assert grid.shape == (32, 32, 32) and level == pytest.approx(result["mesh"]["level"])
    config = load_config(run_dir / "config.yaml")
    coarse, fine, _, _ = load_trained(run_dir, config)
    i, j, k = 16, 10, 20
    point = bbox[0] + np.array([i, j, k]) * (bbox[1] - bbox[0]) / 31
    with torch.inference_mode():
        value = density_fn(fine or coarse, False)(torch.tensor(point[None], dtype=torch.float32))
    assert float(value) == pytest.approx(float(grid[i, j, k]), rel=1e-4, abs=1e-5)


def test_point_cloud_lies_on_the_blob(exported):
    _, out, result = exported
    cloud = trimesh.load(out / "points.ply")
    assert len(cloud.vertices) == result["points"]["points"] > 100
    # The blob's density is negligible beyond |x| = 1.5: rendered depths land inside.
    assert np.linalg.norm(cloud.vertices, axis=1).max() < 1.5


def test_obj_and_glb_and_component_removal(smoke_run, tmp_path):
    _, run_dir = smoke_run
    for suffix in (".obj", ".glb"):
        status = export_main(
            [str(run_dir), "--mesh", str(tmp_path / f"m{suffix}"), "--resolution", "24", "--quiet"]
        )
        assert status == 0
        assert len(trimesh.load(tmp_path / f"m{suffix}", force="mesh").faces) > 0
    everything = export_run(
        run_dir, mesh=tmp_path / "all.ply", resolution=24, progress=False, echo=lambda m: None
    )
    export_run(
        run_dir,
        mesh=tmp_path / "big.ply",
        resolution=24,
        min_component=50,
        progress=False,
        echo=lambda m: None,
    )
    whole = trimesh.load(tmp_path / "all.ply", force="mesh", process=False)
    big = trimesh.load(tmp_path / "big.ply", force="mesh", process=False)
    sizes = [len(part.faces) for part in whole.split(only_watertight=False)]
    assert (
        len(big.faces)
        == sum(n for n in sizes if n >= 50)
        == everything["mesh"]["faces"] - sum(n for n in sizes if n < 50)
    )
    assert all(len(part.faces) >= 50 for part in big.split(only_watertight=False))
    # Removing every component leaves nothing to write: refused, nothing written.
    argv = [str(run_dir), "--mesh", str(tmp_path / "none.ply"), "--resolution", "24"]
    status = export_main([*argv, "--min-component", "1000000000", "--quiet"])
    assert status == 2 and not (tmp_path / "none.ply").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "nothing to export"),
        (["--mesh", "{out}/m.stl"], "must end in"),
        (["--mesh", "{out}/missing/m.ply"], "does not exist"),
        (["--points", "{out}/p.obj"], "must end in"),
        (["--density", "{out}/d.npz", "--resolution", "1"], "resolution"),
        (["--mesh", "{out}/m.ply", "--level", "dense"], "level"),
        (["--mesh", "{out}/m.ply", "--level", "-3"], "level"),
        (["--mesh", "{out}/m.ply", "--crop"], "occupancy grid"),
        (["--points", "{out}/p.ply", "--split", "everything"], "split"),
        (["--mesh", "{out}/m.ply", "--points", "{out}/m.ply"], "different files"),
    ],
)
def test_bad_arguments_exit_2_with_one_line_and_write_nothing(
    smoke_run, tmp_path, capsys, args, message
):
    _, run_dir = smoke_run
    argv = [str(run_dir), *(a.format(out=tmp_path) for a in args), "--quiet"]
    assert export_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nerf-export: error:") and message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_a_folder_that_is_no_run_is_refused(tmp_path, capsys):
    assert export_main([str(tmp_path), "--mesh", str(tmp_path / "m.ply")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert not (tmp_path / "m.ply").exists()
