"""Strict loading of scene YAML files, seeds and overrides, and the CLI's user-error contract."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
import torch
import yaml

from nerf.cli import make_scene_main as cli_main
from nerf.scene import build
from nerf.scene.description import (
    GaussiansVolume,
    MeshFile,
    NoiseSpec,
    SceneError,
    SdfShapeSpec,
    SdfVolume,
    ShapeSpec,
    Sphere,
    Surface,
    Torus,
    load_scene_description,
    parse_scene_description,
    resolve,
    scene_to_dict,
    scene_to_yaml,
)
from nerf.scene.shapes import SHAPES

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
            ["unknown key 'camera.radus'", "did you mean 'camera.radius'"],
        ),
        (
            MINIMAL.replace("radius: 0.3", "raduis: 0.3"),
            ["unknown key 'surfaces[0].raduis'", "did you mean 'surfaces[0].radius'"],
        ),
        (
            MINIMAL.replace("count: 4", "count: four"),
            ["key 'volumes[0].count' expects int, got str 'four'"],
        ),
        (
            MINIMAL.replace("type: gaussians", "type: gausians"),
            ["key 'volumes[0].type' has unknown value", "did you mean 'gaussians'"],
        ),
        (
            MINIMAL.replace("integrator: path", "integrator: pathtrace"),
            ["key 'render.integrator' has unknown value 'pathtrace'", "did you mean 'path'"],
        ),
        (
            MINIMAL + "camera: {resolution: 0}\n",
            ["key 'camera.resolution' must be >= 1"],
        ),
        (
            MINIMAL + "bbox: [[0, 0, 0], [1, 1]]\n",
            ["key 'bbox[1]' expects [float, float, float]", "got list [1, 1]"],
        ),
        (MINIMAL + "lights: [{type: point}]\n", ["missing required key 'lights[0].position'"]),
        (MINIMAL + "environment: {type: gradient, top: [1, 1]}\n", ["key 'environment.top'"]),
        (
            MINIMAL.replace("material:", "materal:"),
            ["unknown key 'surfaces[0].materal'", "did you mean 'surfaces[0].material'"],
        ),
        (
            MINIMAL + "  - {radius: 0.2}\n",
            ["key 'surfaces[1]' needs 'shape'", "'sphere', 'box'"],
        ),
        (
            MINIMAL + "  - {shape: sphere, radius: -1}\n",
            ["key 'surfaces[1].radius' must be > 0"],
        ),
        (
            MINIMAL + "  - {shape: sphere, transform: {scale: big}}\n",
            ["key 'surfaces[1].transform.scale' expects float or [float, float, float]"],
        ),
        (
            MINIMAL.replace(
                "count: 4", "count: 4\n  - {type: sdf, shapes: [{shape: mesh, path: a.obj}]}"
            ),
            ["key 'volumes[1].shapes[0].shape' has unknown value 'mesh'", "'cylinder'"],
        ),
        (
            MINIMAL.replace("count: 4", "count: 4\n  - {type: sdf, shapes: [{subdivisions: 4}]}"),
            ["key 'volumes[1].shapes[0]' needs 'shape'"],
        ),
        (
            MINIMAL.replace(
                "count: 4", "count: 4\n  - {type: sdf, shapes: [{shape: sphere, subdivisions: 4}]}"
            ),
            ["invalid value in 'volumes[1]'", "shapes[0]: subdivisions", "mesh"],
        ),
        (
            MINIMAL.replace(
                "count: 4",
                "count: 4\n  - {type: sdf, shapes: [{shape: box, transform: {scale: [1, 2, 1]}}]}",
            ),
            ["invalid value in 'volumes[1]'", "uniform scale"],
        ),
        ("seed: 1\n", ["no volumes and no surfaces"]),
        ("seed: [1\n", ["malformed YAML at line 2, column 1"]),
        ("", ["empty"]),
        ("- 1\n- 2\n", ["the top level must be a mapping"]),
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
    with pytest.raises(SceneError, match=r"key 'surfaces\[0\]\.path' names no such mesh file"):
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
    shape = scene.surfaces[0].shape
    assert isinstance(shape, MeshFile)
    assert Path(shape.path) == (tmp_path / "meshes" / "cube.stl").resolve()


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


def test_one_shape_family_for_surfaces_and_sdf_volumes():
    text = (
        "render: {integrator: path}\n"
        "surfaces: [{shape: torus, major_radius: 0.4, minor_radius: 0.1, major_sections: 12}]\n"
        "volumes: [{type: sdf, shapes: [{shape: torus, major_radius: 0.4, minor_radius: 0.1}]}]\n"
    )
    scene = parse_scene_description(yaml.safe_load(text), "family.yaml")
    mesh_torus = scene.surfaces[0].shape
    (volume,) = scene.volumes
    assert isinstance(volume, SdfVolume)
    sdf_torus = volume.shapes[0]
    assert type(mesh_torus) is type(sdf_torus) is Torus
    assert dataclasses.replace(mesh_torus, major_sections=48) == sdf_torus
    # The mesh and the signed distance describe the same torus: mesh vertices lie on the zero
    # level set (up to the polygonal approximation of the tube, which is exact at the vertices).
    mesh = build.build_mesh(mesh_torus)
    distance = build.shape_distance(sdf_torus, torch.as_tensor(mesh.vertices))
    assert float(distance.abs().max()) < 1e-9


def test_icosphere_is_a_sphere():
    scene = parse_scene_description(
        yaml.safe_load("render: {integrator: path}\nsurfaces: [{shape: icosphere, radius: 0.3}]\n")
    )
    assert scene.surfaces[0] == Surface(shape=Sphere(radius=0.3))
    assert scene_to_dict(scene)["surfaces"][0]["shape"] == "sphere"


def test_shape_flags_match_the_unions_and_the_builders():
    shapes = typing.get_args(ShapeSpec)
    sdf_shapes = typing.get_args(SdfShapeSpec)
    assert set(shapes) == set(SHAPES) and all(cls.MESH for cls in shapes)
    assert set(sdf_shapes) == {cls for cls in SHAPES if cls.SDF}
    points = torch.zeros(1, 3, dtype=torch.float64)
    for cls in sdf_shapes:
        assert build.shape_distance(cls(), points).shape == (1,)
        assert len(build.build_mesh(cls()).faces) > 0


@pytest.mark.parametrize("preset", PRESETS, ids=[p.stem for p in PRESETS])
def test_presets_round_trip_through_yaml(preset):
    scene = load_scene_description(preset)
    for description in (scene, resolve(scene)):
        again = parse_scene_description(yaml.safe_load(scene_to_yaml(description)), "again.yaml")
        assert again == description


def test_overrides_of_a_scene_file_are_checked(tmp_path):
    path = _write(tmp_path, MINIMAL)
    scene = load_scene_description(path, ["render.spp=3", "camera.views.train=2"])
    assert scene.render.spp == 3 and scene.camera.views.train == 2
    with pytest.raises(SceneError, match=r"unknown key 'render\.sp'.*did you mean 'render\.spp'"):
        load_scene_description(path, ["render.sp=3"])
    with pytest.raises(
        SceneError, match=r"with overrides render\.spp=0: invalid value in 'render'"
    ):
        load_scene_description(path, ["render.spp=0"])
