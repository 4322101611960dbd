"""Strict loading of scene YAML files, seeds and overrides, and the CLI's user-error contract."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from nerf.cli import make_scene_main as cli_main
from nerf.scene.description import (
    GaussiansVolume,
    MeshSurface,
    NoiseSpec,
    SceneError,
    load_scene_description,
    parse_scene_description,
    resolve,
    scene_to_yaml,
)

PRESETS = sorted((Path(__file__).parent.parent / "configs" / "scenes").glob("*.yaml"))

MINIMAL = """
render: {integrator: path}
seed: 3
volumes:
  - type: gaussians
    count: 4
surfaces:
  - shape: icosphere
    radius: 0.3
    material: {albedo: {type: noise}}
"""


def _write(tmp_path: Path, text: str, name: str = "scene.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        (
            MINIMAL + "camera: {radus: 4}\n",
            ["camera.radus", "unknown key 'radus'", "did you mean 'radius'"],
        ),
        (
            MINIMAL.replace("radius: 0.3", "raduis: 0.3"),
            ["surfaces[0].raduis", "did you mean 'radius'"],
        ),
        (
            MINIMAL.replace("count: 4", "count: four"),
            ["volumes[0].count", "expected an integer", "'four'"],
        ),
        (
            MINIMAL.replace("type: gaussians", "type: gausians"),
            ["volumes[0].type", "did you mean 'gaussians'"],
        ),
        (
            MINIMAL.replace("integrator: path", "integrator: pathtrace"),
            ["render.integrator", "'pathtrace'", "did you mean 'path'"],
        ),
        (MINIMAL + "camera: {resolution: 0}\n", ["camera", "resolution must be >= 1"]),
        (MINIMAL + "bbox: [[0, 0, 0], [1, 1]]\n", ["bbox[1]", "3 values"]),
        (MINIMAL + "lights: [{type: point}]\n", ["lights[0]", "missing required key 'position'"]),
        (MINIMAL + "environment: {type: gradient, top: [1, 1]}\n", ["environment.top"]),
        ("seed: 1\n", ["no volumes and no surfaces"]),
        ("seed: [1\n", ["invalid YAML", "line"]),
        ("", ["empty"]),
        ("- 1\n- 2\n", ["expected a mapping"]),
    ],
)
def test_user_errors_name_the_file_and_the_key(tmp_path, text, fragments):
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        load_scene_description(path)
    message = str(info.value)
    assert str(path) in message
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message


def test_missing_file_and_missing_mesh(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene_description(tmp_path / "nope.yaml")
    path = _write(
        tmp_path, "render: {integrator: path}\nsurfaces: [{shape: mesh, path: bunny.obj}]\n"
    )
    with pytest.raises(SceneError, match=r"surfaces\[0\]\.path: no such mesh file"):
        load_scene_description(path)


def test_mesh_path_is_relative_to_the_yaml(tmp_path):
    import trimesh

    (tmp_path / "meshes").mkdir()
    trimesh.creation.box().export(tmp_path / "meshes" / "cube.stl")
    path = _write(
        tmp_path,
        "render: {integrator: path}\nsurfaces: [{shape: mesh, path: meshes/cube.stl, fit: 1.0}]\n",
    )
    scene = load_scene_description(path)
    surface = scene.surfaces[0]
    assert isinstance(surface, MeshSurface)
    assert Path(surface.path) == (tmp_path / "meshes" / "cube.stl").resolve()


def test_resolved_description_round_trips_and_is_seeded():
    scene = parse_scene_description(yaml.safe_load(MINIMAL), "minimal.yaml")
    a, b = resolve(scene), resolve(scene)
    assert a == b
    assert scene.volumes[0].seed is None  # resolve() copies, never edits its input
    volume = a.volumes[0]
    assert isinstance(volume, GaussiansVolume) and volume.seed is not None
    albedo = a.surfaces[0].material.albedo
    assert isinstance(albedo, NoiseSpec) and albedo.seed is not None
    assert a.render.seed is not None
    other = resolve(scene, seed=4)
    assert other.volumes[0].seed != volume.seed and other.render.seed != a.render.seed
    again = parse_scene_description(yaml.safe_load(scene_to_yaml(a)), "resolved.yaml")
    assert again == a
    assert resolve(again) == a


def test_overrides_apply_and_are_validated():
    scene = parse_scene_description(yaml.safe_load(MINIMAL), "minimal.yaml")
    out = resolve(scene, resolution=48, spp=3, views={"train": 2})
    assert out.camera.size == (48, 48) and out.render.spp == 3 and out.camera.views.train == 2
    assert dataclasses.replace(scene.camera) == scene.camera
    with pytest.raises(SceneError, match="resolution"):
        resolve(scene, resolution=0)


@pytest.mark.parametrize("preset", PRESETS, ids=[p.stem for p in PRESETS])
def test_presets_load_and_are_documented(preset):
    text = preset.read_text()
    assert text.startswith("#"), "each preset starts with a comment that documents it"
    scene = load_scene_description(preset)
    assert scene.name == preset.stem
    resolve(scene)


def test_presets_exist():
    names = {p.stem for p in PRESETS}
    assert {"tiny", "blob", "solids", "cloud", "glossy"} <= names


def test_cli_user_error_is_one_line_exit_2(tmp_path, capsys):
    bad = _write(tmp_path, MINIMAL + "camera: {radus: 4}\n")
    assert cli_main([str(bad), str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert str(bad) in err and "radus" in err
    assert cli_main([str(tmp_path / "missing.yaml"), str(tmp_path / "out")]) == 2
    assert "no such scene file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
