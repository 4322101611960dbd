"""nerf: a CPU-first NeRF framework.

The public API: cameras and rays, interval samplers, the discrete volume renderer, encodings and
radiance fields. Import from here (``from nerf import render_rays``) rather than from submodules.
"""

from .cameras import (
    Intrinsics,
    Rays,
    hemisphere_poses,
    look_at,
    orbit_poses,
    pixel_rays,
    project_points,
    ray_aabb_intersect,
    spiral_poses,
)
from .encoding import PositionalEncoding
from .fields import PAPER_NERF_PARAMETERS, NeRFField, NeRFFieldOptions
from .render import (
    RenderOptions,
    RenderOutput,
    accumulate_along_rays,
    alpha_from_density,
    background_color,
    composite_background,
    optical_depth,
    render_from_samples,
    render_rays,
    render_rays_chunked,
    transmittance_from_density,
    weights_from_alpha,
    weights_from_density,
)
from .sampling import (
    hierarchical_samples,
    interval_midpoints,
    sample_pdf,
    stratified_samples,
    uniform_edges,
)

__version__ = "0.1.0"

__all__ = [
    "PAPER_NERF_PARAMETERS",
    "Intrinsics",
    "NeRFField",
    "NeRFFieldOptions",
    "PositionalEncoding",
    "Rays",
    "RenderOptions",
    "RenderOutput",
    "__version__",
    "accumulate_along_rays",
    "alpha_from_density",
    "background_color",
    "composite_background",
    "hemisphere_poses",
    "hierarchical_samples",
    "interval_midpoints",
    "look_at",
    "optical_depth",
    "orbit_poses",
    "pixel_rays",
    "project_points",
    "ray_aabb_intersect",
    "render_from_samples",
    "render_rays",
    "render_rays_chunked",
    "sample_pdf",
    "spiral_poses",
    "stratified_samples",
    "transmittance_from_density",
    "uniform_edges",
    "weights_from_alpha",
    "weights_from_density",
]
