"""nerf: a CPU-first NeRF framework.

The public API: cameras and rays, interval samplers, the discrete volume renderer, encodings and
radiance fields. Import from here (``from nerf import render_rays``) rather than from submodules.
"""

from nerf.cameras import (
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
from nerf.errors import (
    ConfigError,
    DatasetError,
    RunFolderError,
    SceneError,
    UserError,
)
from nerf.fields.encoding import PositionalEncoding
from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.hash import HashField, HashFieldOptions
from nerf.fields.mlp import PAPER_NERF_PARAMETERS, NeRFField, NeRFFieldOptions
from nerf.fields.protocol import FieldBase, RadianceField
from nerf.fields.tensorf import TensorfField, TensorfFieldOptions
from nerf.io import (
    ImageReadError,
    ImageWriteError,
    apply_colormap,
    atomic_write_text,
    image_grid,
    linear_to_srgb,
    read_depth_exr,
    read_image,
    save_video_or_gif,
    srgb_to_linear,
    write_depth_exr,
    write_image,
)
from nerf.metrics import kornia_ssim, mse_to_psnr, psnr, ssim
from nerf.render.dense import (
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
from nerf.render.sampling import (
    hierarchical_samples,
    interval_midpoints,
    sample_pdf,
    stratified_samples,
    uniform_edges,
)
from nerf.runtime import package_version

__version__ = package_version()

__all__ = [
    "PAPER_NERF_PARAMETERS",
    "ConfigError",
    "DatasetError",
    "FieldBase",
    "GridField",
    "GridFieldOptions",
    "HashField",
    "HashFieldOptions",
    "ImageReadError",
    "ImageWriteError",
    "Intrinsics",
    "NeRFField",
    "NeRFFieldOptions",
    "PositionalEncoding",
    "RadianceField",
    "Rays",
    "RenderOptions",
    "RenderOutput",
    "RunFolderError",
    "SceneError",
    "TensorfField",
    "TensorfFieldOptions",
    "UserError",
    "__version__",
    "accumulate_along_rays",
    "alpha_from_density",
    "apply_colormap",
    "atomic_write_text",
    "background_color",
    "composite_background",
    "hemisphere_poses",
    "hierarchical_samples",
    "image_grid",
    "interval_midpoints",
    "kornia_ssim",
    "linear_to_srgb",
    "look_at",
    "mse_to_psnr",
    "optical_depth",
    "orbit_poses",
    "pixel_rays",
    "project_points",
    "psnr",
    "ray_aabb_intersect",
    "read_depth_exr",
    "read_image",
    "render_from_samples",
    "render_rays",
    "render_rays_chunked",
    "sample_pdf",
    "save_video_or_gif",
    "spiral_poses",
    "srgb_to_linear",
    "ssim",
    "stratified_samples",
    "transmittance_from_density",
    "uniform_edges",
    "weights_from_alpha",
    "weights_from_density",
    "write_depth_exr",
    "write_image",
]
