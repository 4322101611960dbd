"""The Mitsuba 3 backend of the scene datasets (``render.backend: mitsuba``, nerf.scene.mitsuba).

Without Mitsuba: what the backend refuses and why (one-line errors), the description's rules,
and the exactness of the checker translation. With Mitsuba (skipped otherwise, with a reason):
the camera mapping ray by ray, and -- slow-marked -- whole views rendered by both backends
agreeing per pixel within Monte Carlo error on a grid medium beside glossy, checkered and
emissive surfaces under every light type, on a homogeneous sphere, and on the room preset
(a camera inside a medium); and a dataset written end to end.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from nerf import reference as ref
from nerf.cameras import Intrinsics, look_at, pixel_rays
from nerf.cli import make_scene_main
from nerf.errors import SceneError
from nerf.scene import mitsuba as backend
from nerf.scene.build import build_scene
from nerf.scene.description import load_scene_description, parse_scene_description, resolve
from nerf.scene.procedural import CheckerTexture
from nerf.scene.views import RayRender, render_view

needs_mitsuba = pytest.mark.skipif(
    not backend.mitsuba_available(), reason="Mitsuba 3 is not installed (pip install '.[mitsuba]')"
)

LIGHTS = {
    "lights": [
        {"type": "directional", "direction": [-0.4, 0.3, -1.0], "irradiance": [2.0, 1.9, 1.7]},
        {"type": "point", "position": [1.0, -1.2, 1.2], "intensity": [2.0, 2.0, 2.0]},
    ],
    "environment": {"type": "gradient", "top": [0.3, 0.35, 0.5], "bottom": [0.05, 0.05, 0.05]},
}

MIXED = {
    "name": "mixed",
    "bbox": [[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]],
    "volumes": [
        {
            "type": "sdf",
            "shapes": [{"shape": "sphere", "radius": 0.45, "transform": {"translate": [0.5, 0.3, 0.0]}}],
            "density": 4.0,
            "softness": 0.1,
            "albedo": [0.9, 0.7, 0.5],
            "g": 0.5,
            "resolution": 24,
        }
    ],
    "surfaces": [
        {
            "shape": "box",
            "size": [2.4, 2.4, 0.1],
            "transform": {"translate": [0.0, 0.0, -0.6]},
            "material": {"albedo": {"type": "checker", "color_a": [0.8, 0.8, 0.8], "color_b": [0.2, 0.3, 0.5], "scale": 2.5}},
        },
        {
            "shape": "icosphere",
            "radius": 0.35,
            "transform": {"translate": [-0.4, -0.2, -0.2]},
            "material": {"kind": "glossy", "albedo": [0.7, 0.2, 0.1], "specular": 0.5, "roughness": 0.3},
        },
        {
            "shape": "box",
            "size": [0.4, 0.4, 0.05],
            "transform": {"translate": [0.0, 0.0, 1.1]},
            "material": {"albedo": [0.0, 0.0, 0.0], "emission": [3.0, 2.8, 2.5]},
        },
    ],
    **LIGHTS,
    "camera": {"resolution": 24, "views": {"train": 2, "val": 1, "test": 1}},
    "render": {"integrator": "path", "spp": 8, "max_depth": 4, "backend": "mitsuba"},
}  # fmt: skip


def _mixed(**render) -> dict:
    return {**MIXED, "render": {**MIXED["render"], **render}}


# --------------------------------------------------------------------------------------------
# Without Mitsuba
# --------------------------------------------------------------------------------------------


def test_the_presets_it_can_and_cannot_express():
    expressible = {}
    for name in ("cloud", "glossy", "room", "backlit_cloud", "solids"):
        description = resolve(load_scene_description(f"configs/scenes/{name}.yaml"))
        expressible[name] = backend.unsupported(build_scene(description).scene)
    assert not any(expressible[n] for n in ("cloud", "glossy", "room", "backlit_cloud"))
    assert expressible["solids"] == [
        "surface 1 has a NoiseTexture albedo (only constant and checker albedos translate exactly)",
        "surface 3 has a NoiseTexture albedo (only constant and checker albedos translate exactly)",
    ]


def test_what_mitsuba_cannot_render_exactly_is_named():
    box = ((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    emissive = ref.HomogeneousMedium(0.5, 0.5, emission=(1.0, 1.0, 1.0), bbox=box)
    ellipsoid = ref.HomogeneousMedium(0.5, 0.5, bbox=((-1, -1, -1), (1, 1, 2)), shape="ellipsoid")
    overlapping = ref.HomogeneousMedium(0.5, 0.5, bbox=((0, 0, 0), (1, 1, 1)))
    blobs = ref.GaussianMixtureMedium(
        torch.zeros(1, 3), torch.full((1,), 0.2), torch.ones(1), torch.ones(1, 3)
    )
    plane = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    light = ref.Surface(plane, ref.Material(emission=(1.0, 1.0, 1.0)))
    scene = ref.Scene(media=[emissive, ellipsoid, overlapping, blobs], surfaces=[light])
    reasons = backend.unsupported(scene)
    assert "volume 0 is emissive (Mitsuba's volpath has no medium emission)" in reasons
    assert "volume 1 is an ellipsoid that is not a sphere" in reasons
    assert "volumes 0 and 2 overlap (Mitsuba has one medium per point)" in reasons
    assert any(r.startswith("volume 3 is a GaussianMixtureMedium") for r in reasons)
    assert any(r.startswith("surface 0 is emissive but not a closed mesh") for r in reasons)
    with pytest.raises(SceneError, match=r"^the scene: render.backend 'mitsuba' cannot express"):
        backend.check_expressible(scene)
    sphere = ref.HomogeneousMedium(0.5, 0.5, bbox=box, shape="ellipsoid")
    closed = ref.Surface(trimesh.creation.box((0.2, 0.2, 0.2)), ref.Material(emission=(1, 1, 1)))
    assert backend.unsupported(ref.Scene(media=[sphere], surfaces=[closed])) == []


@pytest.mark.parametrize(
    ("render", "message"),
    [
        ({"integrator": "emission_absorption"}, "the Mitsuba backend path traces"),
        ({"tracking": "spectral"}, "tracking must be delta and guiding null"),
        ({"guiding": {}}, "tracking must be delta and guiding null"),
        ({"backend": "pbrt"}, "backend"),
    ],
)
def test_the_description_refuses_settings_that_do_not_apply(render, message):
    data = _mixed(**render)
    if render.get("integrator") == "emission_absorption":
        data = {**data, "surfaces": []}
    with pytest.raises(SceneError, match=message):
        parse_scene_description(data, "mixed.yaml")


def test_an_inexpressible_scene_is_a_one_line_error(tmp_path, capsys):
    code = make_scene_main(["solids", str(tmp_path / "out"), "--backend", "mitsuba", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert "NoiseTexture" in err and "use backend 'reference'" in err
    assert not (tmp_path / "out").exists()


def test_checker_parts_are_exact():
    """Cut along the cell faces, every point of every part has the part's colour (the texture
    is constant on each piece), and the pieces cover the mesh: its area is unchanged."""
    texture = CheckerTexture((0.9, 0.8, 0.7), (0.1, 0.2, 0.3), scale=3.0)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    mesh.apply_translation([0.13, -0.07, 0.21])
    parts = backend._checker_parts(mesh, texture)
    assert len(parts) == 2
    generator = np.random.default_rng(0)
    for part, albedo in parts:
        triangles = part.triangles
        u = generator.random((len(triangles), 2))
        u = np.where(u.sum(1, keepdims=True) > 1.0, 1.0 - u, u)
        weights = np.stack([1.0 - u.sum(1), u[:, 0], u[:, 1]], 1)
        points = torch.as_tensor(np.einsum("fk,fkd->fd", weights, triangles))
        colours = texture(points)
        assert torch.equal(colours, torch.tensor(albedo, dtype=torch.float64).expand_as(colours))
    area = sum(part.area for part, _ in parts)
    assert area == pytest.approx(mesh.area, rel=1e-12)


# --------------------------------------------------------------------------------------------
# With Mitsuba
# --------------------------------------------------------------------------------------------


@needs_mitsuba
def test_the_sensor_sends_our_pixel_rays():
    import mitsuba as mi

    mi.set_variant(backend.VARIANT)
    intrinsics = Intrinsics(31.0, 31.0, 21.5, 13.0, 40, 30)  # off-centre principal point
    c2w = look_at(
        torch.tensor([1.0, -3.0, 1.5]), torch.tensor([0.1, 0.2, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    )
    sensor = mi.load_dict(backend.sensor_dict(mi, intrinsics, c2w, 1))
    ours = pixel_rays(intrinsics, c2w, dtype=torch.float64)
    for i, j in [(0, 0), (0, 39), (29, 0), (29, 39), (11, 23)]:
        ray, _ = sensor.sample_ray(0.0, 0.5, [(j + 0.5) / 40, (i + 0.5) / 30], [0.5, 0.5])
        np.testing.assert_allclose(np.array(ray.d), ours.directions[i, j].numpy(), atol=2e-6)
        offset = np.array(ray.o) - ours.origins[i, j].numpy()
        assert np.linalg.norm(np.cross(offset, np.array(ray.d))) < 1e-5  # on the same line
    with pytest.raises(SceneError, match="non-square pixels"):
        backend.sensor_dict(mi, Intrinsics(30.0, 31.0, 20.0, 15.0, 40, 30), c2w, 1)  # fmt: skip


def _both(scene, intrinsics, pose, spp: int, max_depth: int, tolerance: float = 1e-4):
    """The radiance of one view, environment included and unclamped (each pixel's estimate
    as it is, so noise cannot bias a clamped mean), by both renderers: ``path_trace``, every
    path through its own point of the pixel, and :meth:`MitsubaViews.radiance`."""

    def render(rays, seed):
        out = ref.path_trace(
            scene, rays, spp=1, max_depth=max_depth, seed=seed, progress=False,
            primary_tol=tolerance,
        )  # fmt: skip
        opaque = torch.ones_like(out.alpha)  # render_view blanks empty pixels; keep them all
        return RayRender(out.rgb, opaque, out.depth_distance, None, out.rgb_error)

    ours = render_view(render, intrinsics, pose, 3, 131072, spp)
    views = backend.MitsubaViews(scene, spp=spp, max_depth=max_depth, passes=32)
    theirs = views.radiance(intrinsics, pose, 4)
    return (ours.rgb.double(), ours.rgb_error.double()), theirs


def _preset_view(description, split: str = "test", view: int = 0):
    from nerf.scene.rig import make_rig

    views = make_rig(description.camera, description.bbox, description.seed).splits[split]
    return views.intrinsics, views.poses[view]


def _media_and_surfaces():
    """A chromatic-albedo grid medium beside checkered, glossy and emissive surfaces."""
    description = resolve(parse_scene_description(_mixed(backend="reference"), "mixed.yaml"))
    return build_scene(description).scene, *_preset_view(description), 4


def _camera_inside_a_medium():
    """The room preset: the camera's paths start inside the haze."""
    description = resolve(load_scene_description("configs/scenes/room.yaml"), resolution=24)
    return build_scene(description).scene, *_preset_view(description), 8


def _homogeneous_sphere():
    """A chromatic homogeneous sphere (Mitsuba's ``sphere`` shape) under a sun and a sky."""
    medium = ref.HomogeneousMedium(
        (0.2, 0.4, 0.6), (2.0, 1.5, 1.0), g=0.7, bbox=((-0.6,) * 3, (0.6,) * 3), shape="ellipsoid"
    )
    scene = ref.Scene(
        media=[medium],
        lights=[ref.DirectionalLight((-0.4, 0.3, -1.0), (2.0, 1.9, 1.7))],
        environment=ref.EnvironmentLight("gradient", top=(0.3, 0.35, 0.5), bottom=(0.05,) * 3),
    )
    intrinsics = Intrinsics.from_camera_angle_x(math.radians(40.0), 24, 24)
    pose = look_at(torch.tensor([0.0, -3.0, 0.8]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    return scene, intrinsics, pose, 16


AGREEMENT_CASES = {
    "media and surfaces": _media_and_surfaces,
    "camera inside a medium": _camera_inside_a_medium,
    "homogeneous sphere": _homogeneous_sphere,
}


@needs_mitsuba
@pytest.mark.slow
@pytest.mark.parametrize("case", list(AGREEMENT_CASES))
def test_views_agree_with_the_reference_per_pixel(case):
    """Both renderers' radiance of one view, 24x24 at 256 spp, per pixel within Monte Carlo
    error (the criteria of tests/test_reference_mitsuba.py)."""
    scene, intrinsics, pose, max_depth = AGREEMENT_CASES[case]()
    (ours, ours_error), (theirs, theirs_error) = _both(
        scene, intrinsics, pose, spp=256, max_depth=max_depth
    )
    scale = (ours_error**2 + theirs_error**2).sqrt()
    noisy = scale > 1e-6
    z = (ours - theirs)[noisy] / scale[noisy]
    assert z.numel() > 300  # the scene covers most of the image
    image_z = (ours - theirs).sum((0, 1)) / (scale**2).sum((0, 1)).sqrt()
    assert bool((image_z.abs() < 4.0).all()), image_z  # no bias per channel over the image
    assert float((z.abs() > 3.0).double().mean()) < 0.02
    assert 0.8 < float(z.std()) < 1.25  # the standard errors are right on both sides


@needs_mitsuba
@pytest.mark.slow
def test_a_dataset_written_by_mitsuba(tmp_path):
    from nerf.scene import make_dataset

    description = parse_scene_description(MIXED, "mixed.yaml")
    out = make_dataset(description, tmp_path / "data", progress=False, workers=1)
    manifest = json.loads((out / "dataset.json").read_text())
    assert manifest["renderer"] == "mitsuba" and manifest["mitsuba"]
    assert manifest["settings"]["render"]["backend"] == "mitsuba"
    assert (out / "test" / "r_0.png").exists() and (out / "test" / "r_0_normal.exr").exists()
    reference = make_dataset(
        description, tmp_path / "ref", progress=False, workers=1, backend="reference"
    )
    from nerf.io import read_depth_exr

    for name in ("r_0_alpha.exr", "r_0_depth_z.exr"):
        channel = "A" if "alpha" in name else None
        ours = read_depth_exr(reference / "test" / name, channel=channel)
        theirs = read_depth_exr(out / "test" / name, channel=channel)
        assert torch.equal(ours, theirs), name  # one primary pass, the same area samples
