"""Cameras: projection round trips and the Blender/OpenGL pose convention."""

import math

import pytest
import torch

from nerf import (
    Intrinsics,
    hemisphere_poses,
    look_at,
    orbit_poses,
    pixel_rays,
    project_points,
    spiral_poses,
)
from nerf.cameras import Rays, ray_aabb_intersect


def test_focal_from_camera_angle_x():
    # The NeRF synthetic "lego" scene: camera_angle_x = 0.6911112070083618 at 800 px.
    k = Intrinsics.from_camera_angle_x(0.6911112070083618, 800, 800)
    assert k.fx == pytest.approx(0.5 * 800 / math.tan(0.5 * 0.6911112070083618))
    assert k.fx == pytest.approx(1111.1110311937682, rel=1e-12)
    assert (k.cx, k.cy) == (400.0, 400.0)
    assert k.camera_angle_x == pytest.approx(0.6911112070083618)


def test_scaling_intrinsics_keeps_the_field_of_view():
    k = Intrinsics(fx=500.0, fy=480.0, cx=400.0, cy=300.0, width=800, height=600)
    half = k.scaled(0.5)
    assert (half.width, half.height) == (400, 300)
    assert half.camera_angle_x == pytest.approx(k.camera_angle_x)
    assert (half.fx, half.fy, half.cx, half.cy) == (250.0, 240.0, 200.0, 150.0)


def _blender_rotation(rx: float, rz: float) -> torch.Tensor:
    """Rotation of a Blender camera with XYZ Euler angles (rx, 0, rz): R = Rz Rx."""
    cx, sx, cz, sz = math.cos(rx), math.sin(rx), math.cos(rz), math.sin(rz)
    r_x = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    r_z = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return r_z @ r_x


@pytest.mark.parametrize("rx, rz", [(math.pi / 2, 0.0), (1.1, 0.7), (0.3, -2.5), (1.4, 3.0)])
def test_look_at_matches_blender_camera(rx, rz):
    """A Blender camera rotated by (rx, 0, rz) looks down its local -Z with +Y up; placed at
    R (0, 0, d) it looks at the origin, so look_at must reproduce R exactly."""
    rotation = _blender_rotation(rx, rz)
    eye = rotation @ torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)
    c2w = look_at(eye, (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    torch.testing.assert_close(c2w[:3, :3], rotation, atol=1e-12, rtol=0)
    torch.testing.assert_close(c2w[:3, 3], eye)


def test_points_along_pixel_rays_project_back_to_their_pixel():
    k = Intrinsics(fx=70.0, fy=65.0, cx=31.0, cy=22.5, width=64, height=48)
    c2w = look_at((2.0, -3.0, 1.5), (0.1, 0.2, 0.0))
    rays = pixel_rays(k, c2w, dtype=torch.float64)
    assert torch.allclose(rays.directions.norm(dim=-1), torch.ones(48, 64, dtype=torch.float64))
    for t in (0.5, 3.0, 10.0):
        points = rays.origins + t * rays.directions
        uv, z = project_points(points, k, c2w)
        v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
        torch.testing.assert_close(
            uv, torch.stack([u + 0.5, v + 0.5], -1).double(), atol=1e-9, rtol=0
        )
        # t is distance along a unit direction; z-depth is its projection on the optical axis.
        forward = -c2w[:3, 2]
        torch.testing.assert_close(z, t * (rays.directions @ forward), atol=1e-9, rtol=0)


def test_pixel_corner_convention_is_half_a_pixel_off():
    k = Intrinsics.from_camera_angle_x(0.8, 20, 10)
    c2w = look_at((0.0, -4.0, 0.0))
    uv, _ = project_points(
        pixel_rays(k, c2w, pixel_center=False, dtype=torch.float64).directions * 2 + c2w[:3, 3],
        k,
        c2w,
    )
    assert torch.allclose(uv[3, 5], torch.tensor([5.0, 3.0], dtype=torch.float64))


def test_offset_rays_pass_through_their_points_and_batch_without_changing():
    """Rays through points inside the pixels project back to those points; a stack of offsets
    gives, bit for bit, the rays of each set alone (the dataset writer's passes, in one call)."""
    k = Intrinsics(fx=70.0, fy=65.0, cx=31.0, cy=22.5, width=64, height=48)
    c2w = look_at((2.0, -3.0, 1.5), (0.1, 0.2, 0.0))
    offsets = torch.rand(
        5, 48, 64, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64
    )
    batched = pixel_rays(k, c2w, offsets=offsets)
    assert batched.shape == (5, 48, 64)
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
    for s in range(5):
        alone = pixel_rays(k, c2w, offsets=offsets[s])
        assert torch.equal(batched.origins[s], alone.origins)
        assert torch.equal(batched.directions[s], alone.directions)
        uv, _ = project_points(alone.origins.double() + 2.0 * alone.directions.double(), k, c2w)
        torch.testing.assert_close(
            uv, torch.stack([u, v], -1).double() + offsets[s], atol=1e-5, rtol=0
        )
    with pytest.raises(ValueError, match="offsets must be"):
        pixel_rays(k, c2w, offsets=offsets[..., :1])
    distorted = Intrinsics(
        70.0, 65.0, 31.0, 22.5, 64, 48, distortion=(-0.1, 0.02, 1e-3, -5e-4, 0.0)
    )
    batched = pixel_rays(distorted, c2w, offsets=offsets, dtype=torch.float64)
    for s in range(5):
        alone = pixel_rays(distorted, c2w, offsets=offsets[s], dtype=torch.float64)
        assert torch.equal(batched.directions[s], alone.directions)


def test_image_orientation_plus_y_is_up():
    """World +Z is up for a level camera: the top image row sees higher points."""
    k = Intrinsics.from_camera_angle_x(0.8, 20, 20)
    rays = pixel_rays(k, look_at((0.0, -4.0, 0.0)))
    assert rays.directions[0, 10, 2] > 0 > rays.directions[-1, 10, 2]  # top row points up
    assert rays.directions[10, -1, 0] > 0 > rays.directions[10, 0, 0]  # right column points +X


@pytest.mark.parametrize(
    "maker",
    [
        lambda: orbit_poses(12, radius=4.0, elevation_deg=30.0),
        lambda: spiral_poses(20, radius=4.0),
        lambda: hemisphere_poses(50, radius=4.0),
        lambda: hemisphere_poses(50, radius=4.0, generator=torch.Generator().manual_seed(0)),
    ],
)
def test_pose_generators_look_at_the_target_from_the_radius(maker):
    poses = maker()
    eyes = poses[:, :3, 3]
    torch.testing.assert_close(
        eyes.norm(dim=-1), torch.full((len(poses),), 4.0, dtype=torch.float64)
    )
    forward = -poses[:, :3, 2]
    torch.testing.assert_close(forward, -eyes / 4.0, atol=1e-12, rtol=0)
    rotation = poses[:, :3, :3]
    torch.testing.assert_close(
        rotation.transpose(1, 2) @ rotation, torch.eye(3, dtype=torch.float64).expand_as(rotation)
    )
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(len(poses), dtype=torch.float64))
    assert (eyes[:, 2] >= -1e-12).all()  # upper hemisphere


def test_ray_box_slab_test_against_chord_length():
    gen = torch.Generator().manual_seed(0)
    directions = torch.nn.functional.normalize(
        torch.randn(1000, 3, generator=gen, dtype=torch.float64), dim=-1
    )
    origins = torch.zeros(1000, 3, dtype=torch.float64)
    t_near, t_far, hit = ray_aabb_intersect(
        Rays(origins, directions), -torch.ones(3), torch.ones(3)
    )
    # From the centre of the cube the exit distance is 1 / max |d_i|.
    assert hit.all() and (t_near == 0).all()
    torch.testing.assert_close(t_far, 1.0 / directions.abs().amax(-1))
