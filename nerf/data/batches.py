"""Ray batches: training pixels drawn across the images of a split, with their rays."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from nerf.cameras import Rays, rays_for_pixels
from nerf.data.dataset import ImageSet, composite
from nerf.render.shards import RandomSource, randint, uniform

__all__ = ["RayBatch", "sample_ray_batch"]


@dataclass
class RayBatch:
    """Training rays with their ground truth.

    Attributes:
        rays: ``(n_rays,)`` rays.
        rgb: ``(n_rays, 3)`` premultiplied ground-truth colour.
        alpha: ``(n_rays,)`` ground-truth opacity.
    """

    rays: Rays
    rgb: torch.Tensor
    alpha: torch.Tensor

    def target(self, background: torch.Tensor) -> torch.Tensor:
        """Ground truth over ``background`` ``(n_rays, 3)``, e.g. ``RenderOutput.background``."""
        return composite(self.rgb, self.alpha, background)


def sample_ray_batch(
    images: ImageSet,
    n_rays: int,
    generator: RandomSource,
    *,
    crop_fraction: float | None = None,
    cameras: torch.Tensor | None = None,
    pixels: torch.Tensor | None = None,
    jitter: bool = False,
) -> RayBatch:
    """Pixels drawn uniformly (with replacement) across all images, and their rays.

    Args:
        images: the training split.
        n_rays: batch size.
        generator: the source of the draw (the run's training generator).
        crop_fraction: draw only from the central ``crop_fraction`` of each side (warm-up).
        cameras: ``images.camera_tensor()``, precomputed by a caller that draws many batches.
        pixels: draw uniformly from these flat pixel indices ``image * H * W + row * W + col``
            only (e.g. the pixels an occupancy grid can affect); the crop takes precedence.
        jitter: each ray passes through a uniformly random point of its pixel instead of the
            centre (drawn after the pixels from the same generator). A ground-truth pixel is the
            average over its area, so jittered rays train the field on that average; centred
            rays see one point of it.

    Returns:
        A :class:`RayBatch` of ``n_rays`` rays.
    """
    n, height, width = len(images), images.height, images.width
    cameras = images.camera_tensor() if cameras is None else cameras
    if (crop_fraction is None or crop_fraction >= 1.0) and pixels is not None:
        flat = pixels[randint(generator, pixels.numel(), n_rays)]
        index, pixel = flat // (height * width), flat % (height * width)
        rows, cols = pixel // width, pixel % width
    elif crop_fraction is None or crop_fraction >= 1.0:
        flat = randint(generator, n * height * width, n_rays)
        index, pixel = flat // (height * width), flat % (height * width)
        rows, cols = pixel // width, pixel % width
    else:
        crop_h = max(1, round(height * crop_fraction))
        crop_w = max(1, round(width * crop_fraction))
        top, left = (height - crop_h) // 2, (width - crop_w) // 2
        flat = randint(generator, n * crop_h * crop_w, n_rays)
        index, pixel = flat // (crop_h * crop_w), flat % (crop_h * crop_w)
        rows, cols = top + pixel // crop_w, left + pixel % crop_w
    offsets = uniform(generator, n_rays, 2) if jitter else None
    rays = rays_for_pixels(images.c2w[index], cameras[index], rows, cols, offsets)
    rgb, alpha = images.pixels_at(index, rows, cols)
    return RayBatch(rays, rgb, alpha)
