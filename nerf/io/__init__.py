"""Files: images (OpenImageIO, sRGB), animations, the one atomic writer, viewing aids."""

from nerf.io.atomic import atomic_folder, atomic_write, atomic_write_json, atomic_write_text
from nerf.io.images import (
    ImageReadError,
    ImageWriteError,
    linear_to_srgb,
    read_depth_exr,
    read_image,
    read_mask,
    srgb_to_linear,
    write_depth_exr,
    write_image,
)
from nerf.io.video import save_video_or_gif
from nerf.io.visualize import COLORMAPS, apply_colormap, finite_for_display, image_grid

__all__ = [
    "COLORMAPS",
    "ImageReadError",
    "ImageWriteError",
    "apply_colormap",
    "atomic_folder",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "finite_for_display",
    "image_grid",
    "linear_to_srgb",
    "read_depth_exr",
    "read_image",
    "read_mask",
    "save_video_or_gif",
    "srgb_to_linear",
    "write_depth_exr",
    "write_image",
]
