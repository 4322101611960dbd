"""Geometry: meshes, point clouds and density grids from a trained field, and geometry metrics
against the exact ground truth of the project's generated datasets.

* :mod:`.metrics`: depth, opacity, normal, surface (Chamfer, F-score), media and floater
  metrics, with their conventions;
* :mod:`.truth`: the ground truth a dataset carries (``r_N_distance.exr``, ``surfaces.ply``...);
* :mod:`.mesh`: density on a grid, marching cubes, vertex colours, component removal, files;
* :mod:`.evaluation`: a run's geometry scores (``nerf-eval``, ``nerf-bench``);
* :mod:`.figure`: ground-truth mesh | exported mesh | error-coloured distance.
"""

from nerf.geometry.evaluation import EVAL_MESH_RESOLUTION, default_level, evaluate_geometry
from nerf.geometry.mesh import (
    MESH_SUFFIXES,
    DensityGrid,
    colour_vertices,
    extract_mesh,
    level_from_alpha,
    level_matching_opacity,
    remove_small_components,
    sample_density,
    write_mesh,
    write_point_cloud,
)
from nerf.geometry.metrics import (
    conventions,
    density_errors,
    depth_errors,
    floater_fraction,
    normal_errors,
    opacity_errors,
    surface_distances,
)
from nerf.geometry.truth import load_density_truth, load_surfaces, load_view_truth

__all__ = [
    "EVAL_MESH_RESOLUTION",
    "MESH_SUFFIXES",
    "DensityGrid",
    "colour_vertices",
    "conventions",
    "default_level",
    "density_errors",
    "depth_errors",
    "evaluate_geometry",
    "extract_mesh",
    "floater_fraction",
    "level_from_alpha",
    "level_matching_opacity",
    "load_density_truth",
    "load_surfaces",
    "load_view_truth",
    "normal_errors",
    "opacity_errors",
    "remove_small_components",
    "sample_density",
    "surface_distances",
    "write_mesh",
    "write_point_cloud",
]
