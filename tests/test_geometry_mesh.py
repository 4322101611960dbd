"""Meshes from analytic fields: a sphere as a density step and a Gaussian blob, whose level sets
are spheres of known radius, area and volume."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from nerf.cameras import Intrinsics, orbit_poses, pixel_rays
from nerf.geometry.mesh import (
    colour_vertices,
    extract_mesh,
    level_from_alpha,
    level_matching_opacity,
    remove_small_components,
    sample_density,
    write_mesh,
    write_point_cloud,
)
from nerf.geometry.metrics import surface_distances

pytestmark = pytest.mark.usefixtures("one_thread")

BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
RESOLUTION = 64
VOXEL = 2.0 / (RESOLUTION - 1)
RADIUS = 0.6


def step_sphere(positions: torch.Tensor) -> torch.Tensor:
    """Density 50 inside the sphere of radius 0.6, 0 outside."""
    return 50.0 * (positions.norm(dim=-1) < RADIUS).float()


BLOB_PEAK, BLOB_WIDTH, BLOB_LEVEL = 100.0, 0.3, 10.0
BLOB_RADIUS = BLOB_WIDTH * math.sqrt(2.0 * math.log(BLOB_PEAK / BLOB_LEVEL))
"""The level set sigma = 10 of the blob is the sphere of this radius (0.644)."""


def gaussian_blob(positions: torch.Tensor) -> torch.Tensor:
    return BLOB_PEAK * torch.exp(-positions.square().sum(-1) / (2 * BLOB_WIDTH**2))


@pytest.fixture(scope="module")
def step_mesh():
    return extract_mesh(sample_density(step_sphere, BOX, RESOLUTION), 25.0)


@pytest.fixture(scope="module")
def blob_mesh():
    return extract_mesh(sample_density(gaussian_blob, BOX, RESOLUTION), BLOB_LEVEL)


def test_step_sphere_vertices_lie_within_half_a_voxel_of_the_radius(step_mesh):
    radii = np.linalg.norm(step_mesh.vertices, axis=1)
    assert np.abs(radii - RADIUS).max() <= 0.5 * VOXEL
    assert step_mesh.is_watertight


def test_step_sphere_chamfer_area_and_volume(step_mesh):
    icosphere = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    scores = surface_distances(step_mesh, icosphere, tau=VOXEL, n_samples=50_000)
    assert scores["chamfer"] < VOXEL
    # Outward normals: positive volume. Marching cubes on a binary field puts every vertex at an
    # edge midpoint, a terraced surface: its volume is close (2 %), its area larger (by <= 12 %).
    assert step_mesh.volume == pytest.approx(4 / 3 * math.pi * RADIUS**3, rel=0.02)
    area = 4 * math.pi * RADIUS**2
    assert area < step_mesh.area < 1.12 * area


def test_gaussian_blob_level_set_is_the_analytic_sphere(blob_mesh):
    radii = np.linalg.norm(blob_mesh.vertices, axis=1)
    assert np.abs(radii - BLOB_RADIUS).max() <= 0.5 * VOXEL
    icosphere = trimesh.creation.icosphere(subdivisions=5, radius=BLOB_RADIUS)
    assert surface_distances(blob_mesh, icosphere, tau=VOXEL, n_samples=50_000)["chamfer"] < VOXEL
    # A smooth field: linear interpolation along the edges makes area and volume accurate (1 %).
    assert blob_mesh.area == pytest.approx(4 * math.pi * BLOB_RADIUS**2, rel=0.01)
    assert blob_mesh.volume == pytest.approx(4 / 3 * math.pi * BLOB_RADIUS**3, rel=0.01)


def test_default_level_is_the_density_of_one_step_of_the_alpha_threshold():
    level = level_from_alpha(0.01, 0.02)
    assert 1.0 - math.exp(-level * 0.02) == pytest.approx(0.01)
    with pytest.raises(ValueError):
        level_from_alpha(1.0, 0.02)


def test_a_level_outside_the_density_range_is_refused():
    grid = sample_density(step_sphere, BOX, 16)
    with pytest.raises(ValueError, match="outside the density's range"):
        extract_mesh(grid, 60.0)


def test_crop_zeroes_the_density_outside_the_kept_region():
    grid = sample_density(step_sphere, BOX, 32, keep=lambda p: p[:, 0] < 0.0)
    mesh = extract_mesh(grid, 25.0)
    assert mesh.vertices[:, 0].max() < VOXEL  # only the half sphere x < 0 (closed at x = 0)
    assert mesh.volume == pytest.approx(0.5 * 4 / 3 * math.pi * RADIUS**3, rel=0.05)


def test_small_components_are_removed():
    big = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    small = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    small.apply_translation([2.0, 0.0, 0.0])
    both = trimesh.util.concatenate([big, small])
    kept = remove_small_components(both, min_faces=len(small.faces) + 1)
    assert len(kept.faces) == len(big.faces)
    assert np.linalg.norm(kept.vertices, axis=1).max() == pytest.approx(0.5)
    assert len(remove_small_components(both, 0).faces) == len(both.faces)


def test_level_matching_opacity_finds_the_silhouette_level():
    """The largest density of the blob along a ray at distance b from its centre is
    A exp(-b^2 / (2 w^2)); ground-truth silhouettes of radius b0 call for that level."""
    grid = sample_density(gaussian_blob, BOX, RESOLUTION)
    intrinsics = Intrinsics.from_camera_angle_x(0.7, 48, 48)
    rays, alphas = [], []
    silhouette = 0.55
    for c2w in orbit_poses(3, radius=3.0, elevation_deg=30.0):
        view = pixel_rays(intrinsics, c2w)
        # Distance of each ray's line to the origin.
        closest = torch.linalg.cross(view.origins, view.directions).norm(dim=-1)
        rays.append(view)
        alphas.append((closest < silhouette).float())
    level, iou = level_matching_opacity(grid, rays, alphas)
    expected = BLOB_PEAK * math.exp(-(silhouette**2) / (2 * BLOB_WIDTH**2))
    assert level == pytest.approx(expected, rel=0.15)
    assert iou > 0.95


def test_vertex_colours_see_the_surface_along_the_negative_normal(blob_mesh):
    """A colour that encodes the view direction, rgb = 0.5 - 0.5 d: on the sphere, with
    d = -n, the vertex colour is 0.5 + 0.5 n (n the outward radial direction)."""

    def field(positions, directions):
        return 0.5 - 0.5 * directions, gaussian_blob(positions)

    mesh = colour_vertices(blob_mesh.copy(), field)
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
    radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    assert np.abs(colours - (0.5 + 0.5 * radial)).mean() < 0.02


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_meshes_are_written_atomically_in_every_format(tmp_path, blob_mesh, suffix):
    mesh = colour_vertices(blob_mesh.copy(), lambda p, d: (torch.full_like(p, 0.25), p[:, 0]))
    path = write_mesh(mesh, tmp_path / f"blob{suffix}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"blob{suffix}"]  # no temporary left
    back = trimesh.load(path, force="mesh", process=False)
    assert len(back.faces) == len(mesh.faces)
    assert back.area == pytest.approx(mesh.area, rel=1e-5)
    if suffix == ".ply":
        assert np.all(np.asarray(back.visual.vertex_colors)[:, :3] == 64)
    with pytest.raises(ValueError, match="unsupported format"):
        write_mesh(mesh, tmp_path / "blob.stl")


def test_point_cloud_round_trip(tmp_path):
    points = np.random.default_rng(0).normal(size=(100, 3))
    colours = np.tile([[1.0, 0.5, 0.0]], (100, 1))
    path = write_point_cloud(points, colours, tmp_path / "cloud.ply")
    back = trimesh.load(path)
    assert np.allclose(back.vertices, points)
    assert np.all(np.asarray(back.colors)[:, :3] == [255, 128, 0])
