"""Datasets held in memory: the images and cameras of a split, in either layout on disk.

:mod:`nerf.data.layouts` says which frames, cameras and bounds a split has (the Blender
``transforms_{split}.json`` files, or one nerfstudio ``transforms.json``); this module reads the
images. They are kept as *premultiplied* colour ``rgb = alpha * colour`` plus ``alpha``.
Compositing on a background ``b`` is then ``rgb + (1 - alpha) b`` -- the same formula the
renderer uses -- and downscaling by area averaging commutes with compositing, so it is exact for
any background. PNG values are used as stored (sRGB-encoded, as NeRF does), EXR values as stored
(linear).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from nerf.cameras import Intrinsics, Rays, pixel_rays
from nerf.data.layouts import (
    camera_bounds,
    detect_layout,
    frame_intrinsics,
    frame_pose,
    has_split,
    image_file,
    json_bounds,
    split_source,
)
from nerf.errors import DatasetError
from nerf.io import read_image, read_mask
from nerf.metrics import masked_psnr, masked_ssim, psnr, ssim
from nerf.render.dense import composite_background
from nerf.runtime import available_memory_bytes, format_bytes

__all__ = [
    "BYTES_PER_PIXEL",
    "MIN_IMAGE_SIDE",
    "Dataset",
    "ImageSet",
    "composite",
    "load_dataset",
    "load_split",
]

BYTES_PER_PIXEL = 16
"""In-memory cost of one pixel: float32 premultiplied RGB plus float32 alpha."""


MIN_IMAGE_SIDE = 8
"""Fewest pixels a side of a (downscaled) image: below it a view holds no structure to learn."""


@dataclass
class ImageSet:
    """The images and cameras of one split, all of one size.

    Attributes:
        name: split name (``train``, ``val``, ``test``).
        rgb: ``(n_images, H, W, 3)`` premultiplied colour, float32.
        alpha: ``(n_images, H, W)`` opacity in ``[0, 1]`` (ones for RGB images).
        c2w: ``(n_images, 4, 4)`` camera-to-world poses, float32.
        intrinsics: one :class:`Intrinsics` per image, all ``W x H``.
        files: the image files, for messages and reports.
        near, far: bounds from the json (``None`` when absent).
        aabb: ``[xmin, ymin, zmin, xmax, ymax, zmax]`` from the json, or ``None``.
        layout: ``blender`` or ``nerfstudio`` (:mod:`nerf.data.layouts`).
        notes: what the layout reader decided (split rule, origin of the bounds).
        valid: ``(n_images, H, W)`` bool, the pixels a capture's masks keep (training draws and
            scores use only these), or ``None``: every pixel counts.
    """

    name: str
    rgb: torch.Tensor
    alpha: torch.Tensor
    c2w: torch.Tensor
    intrinsics: list[Intrinsics]
    files: list[str]
    near: float | None = None
    far: float | None = None
    aabb: list[float] | None = None
    layout: str = "blender"
    notes: dict[str, Any] = field(default_factory=dict)
    valid: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.rgb.shape[0]

    @property
    def height(self) -> int:
        return self.rgb.shape[1]

    @property
    def width(self) -> int:
        return self.rgb.shape[2]

    @property
    def has_alpha(self) -> bool:
        return bool((self.alpha < 1).any())

    def image(self, index: int, background: torch.Tensor) -> torch.Tensor:
        """Image ``index`` composited over ``background`` ``(3,)``: ``(H, W, 3)``."""
        return composite(self.rgb[index], self.alpha[index], background)

    def psnr(self, index: int, pred: torch.Tensor, background: torch.Tensor) -> float:
        """PSNR (dB) of ``pred`` ``(H, W, 3)`` against image ``index`` over ``background``,
        over the pixels its mask keeps (all without masks)."""
        truth = self.image(index, background)
        if self.valid is None:
            return float(psnr(pred, truth))
        return float(masked_psnr(pred, truth, self.valid[index]))

    def ssim(self, index: int, pred: torch.Tensor, background: torch.Tensor) -> float:
        """SSIM of ``pred`` against image ``index`` (float64), over the windows centred on the
        pixels its mask keeps (all without masks)."""
        truth = self.image(index, background).double()
        if self.valid is None:
            return float(ssim(pred.double(), truth))
        return float(masked_ssim(pred.double(), truth, self.valid[index]))

    def rays(self, index: int) -> Rays:
        """Rays through the pixel centres of image ``index``, shape ``(H, W)``."""
        return pixel_rays(self.intrinsics[index], self.c2w[index])

    def camera_tensor(self) -> torch.Tensor:
        """``(n_images, 4)`` ``fx, fy, cx, cy`` in pixels, float32; ``(n_images, 9)`` with the
        distortion ``k1, k2, p1, p2, k3`` when a camera has one (see
        :func:`nerf.cameras.rays_for_pixels`)."""
        if all(k.distortion is None for k in self.intrinsics):
            return torch.tensor([[k.fx, k.fy, k.cx, k.cy] for k in self.intrinsics])
        zero = (0.0,) * 5
        return torch.tensor(
            [[k.fx, k.fy, k.cx, k.cy, *(k.distortion or zero)] for k in self.intrinsics],
            dtype=torch.float64,
        )


@dataclass
class Dataset:
    """The splits a run uses; ``val`` may be the test split or ``None`` (see ``DataConfig``)."""

    root: Path
    train: ImageSet
    val: ImageSet | None


def composite(rgb: torch.Tensor, alpha: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """Premultiplied colour over a background, ``rgb + (1 - alpha) background``.

    Args:
        rgb: ``(..., 3)`` premultiplied colour.
        alpha: ``(...)`` opacity.
        background: ``(..., 3)`` or ``(3,)``.
    """
    return composite_background(rgb, alpha, background)


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _downscaled(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Area average of ``(H, W, C)`` to ``(height, width, C)``."""
    if image.shape[:2] == (height, width):
        return image
    planes = image.permute(2, 0, 1)[None]
    return F.interpolate(planes, size=(height, width), mode="area")[0].permute(1, 2, 0)


def _check_memory(n_images: int, height: int, width: int, max_gb: float, root: Path) -> None:
    need = n_images * height * width * BYTES_PER_PIXEL
    limit = max_gb * 2**30
    available = available_memory_bytes()
    what = f"{n_images} images of {width}x{height} at {BYTES_PER_PIXEL} bytes/pixel"
    if need > limit:
        raise DatasetError(
            f"{root}: the dataset needs {format_bytes(need)} in memory ({what}), over "
            f"data.max_memory_gb={max_gb:g}; set data.downscale (e.g. 2) or raise the limit"
        )
    if available is not None and need > 0.8 * available:
        raise DatasetError(
            f"{root}: the dataset needs {format_bytes(need)} in memory ({what}) but only "
            f"{format_bytes(available)} is available; set data.downscale (e.g. 2)"
        )


def load_split(
    root: str | os.PathLike,
    split: str,
    *,
    downscale: float = 1.0,
    max_memory_gb: float = 8.0,
    extra_images: int = 0,
    split_every: int = 8,
) -> ImageSet:
    """Loads one split and its images, in either layout (:mod:`nerf.data.layouts`).

    Args:
        root: the dataset folder.
        split: split name.
        downscale: divide the image size by this factor (area averaging).
        max_memory_gb: refuse datasets whose tensors exceed this.
        extra_images: images of other splits to be loaded too, counted in the memory check.
        split_every: the hold-out rule of a nerfstudio file without split lists.

    Raises:
        DatasetError: a missing folder or json, malformed json, missing keys, an unsupported
            camera model, a bad or non-invertible pose, images of mixed sizes, or too little
            memory.
        nerf.io.ImageReadError: a missing or corrupt image (the message names it).
    """
    root = Path(root)
    source = split_source(root, split, split_every=split_every)
    path, meta, frames = source.json_path, source.meta, source.frames
    poses = [frame_pose(frame, i, path) for i, frame in enumerate(frames)]
    near, far, aabb = json_bounds(meta, path)
    notes = dict(source.notes)
    if source.layout == "nerfstudio" and near is None and far is None and aabb is None:
        bounds = camera_bounds(torch.stack(poses))
        if bounds is None:
            raise DatasetError(
                f"{path}: no near, far or aabb, and the cameras do not look in at a common "
                "centre to take bounds from; add them to the file"
            )
        near, far, aabb = bounds
        notes["bounds"] = "from the camera positions (no near, far or aabb in the file)"
        if meta.get("aabb_scale") is not None:
            notes["aabb_scale"] = meta["aabb_scale"]
            notes["aabb_scale_note"] = (
                "instant-ngp's scale of its own normalised unit cube; not a box in these poses' "
                "units, so the bounds come from the cameras"
            )

    rgb = alpha = valid = None
    intrinsics: list[Intrinsics] = []
    files: list[str] = []
    first_size = None
    for i, frame in enumerate(frames):
        file = image_file(root, frame.get("file_path"), path, i)
        image = read_image(file)  # (H, W, 3 or 4)
        size = tuple(image.shape[:2])
        if not bool(image.isfinite().all()):
            bad = (~image.isfinite()).any(-1).nonzero()
            raise DatasetError(
                f"{file}: {len(bad)} pixels are NaN or inf (the first at row {int(bad[0, 0])}, "
                f"column {int(bad[0, 1])}); a model cannot be fitted to them"
            )
        k = frame_intrinsics(meta, frame, size[1], size[0], path).scaled(1.0 / downscale)
        if first_size is None:
            first_size, channels = size, image.shape[-1]
            height, width = k.height, k.width
            if min(height, width) < MIN_IMAGE_SIDE:
                raise DatasetError(
                    f"{path}: data.downscale={downscale:g} makes the {size[1]}x{size[0]} images "
                    f"{width}x{height}; at least {MIN_IMAGE_SIDE} pixels a side are needed"
                )
            _check_memory(len(frames) + extra_images, height, width, max_memory_gb, root)
            rgb = torch.empty(len(frames), height, width, 3)
            alpha = torch.empty(len(frames), height, width)
        elif size != first_size:
            raise DatasetError(
                f"{path}: images of mixed sizes: {files[0]} is {first_size[1]}x{first_size[0]}, "
                f"{os.path.relpath(file, root)} is {size[1]}x{size[0]}"
            )
        elif image.shape[-1] != channels:
            names = {3: "RGB", 4: "RGBA"}
            raise DatasetError(
                f"{path}: images of mixed channels: {files[0]} is {names[channels]}, "
                f"{os.path.relpath(file, root)} is {names[image.shape[-1]]}"
            )
        if image.shape[-1] == 4:
            a = image[..., 3:].clamp(0.0, 1.0)
            premultiplied = torch.cat([image[..., :3] * a, a], dim=-1)
        else:
            premultiplied = torch.cat([image, torch.ones_like(image[..., :1])], dim=-1)
        small = _downscaled(premultiplied, height, width)
        rgb[i], alpha[i] = small[..., :3], small[..., 3]
        if frame.get("mask_path"):
            mask = read_mask(image_file(root, frame["mask_path"], path, i))
            if tuple(mask.shape) != size:
                raise DatasetError(
                    f"{path}: mask {frame['mask_path']!r} is {mask.shape[1]}x{mask.shape[0]}, its "
                    f"image {size[1]}x{size[0]}"
                )
            valid = (
                torch.ones(len(frames), height, width, dtype=torch.bool) if valid is None else valid
            )
            # A pixel counts only where its whole area is kept.
            valid[i] = _downscaled(mask[..., None], height, width)[..., 0] > 0.999
        intrinsics.append(k)
        files.append(os.path.relpath(file, root))
    c2w = torch.stack(poses).to(torch.float32)
    return ImageSet(
        split, rgb, alpha, c2w, intrinsics, files, near, far, aabb, source.layout, notes, valid
    )


def load_dataset(
    root: str | os.PathLike,
    *,
    train_split: str = "train",
    val_split: str | None = "val",
    fallback_val_split: str | None = "test",
    downscale: float = 1.0,
    max_memory_gb: float = 8.0,
    split_every: int = 8,
) -> Dataset:
    """The training split and a validation split (``val_split``, else ``fallback_val_split``
    when the dataset has it, else none). Errors as :func:`load_split`."""
    root = Path(root)
    detect_layout(root)  # a missing folder or layout is reported as such
    val_name = None
    for name in (val_split, fallback_val_split):
        if name and has_split(root, name, split_every=split_every):
            val_name = name
            break
    n_val = 0
    if val_name is not None:
        n_val = len(split_source(root, val_name, split_every=split_every).frames)
    options = {"downscale": downscale, "max_memory_gb": max_memory_gb, "split_every": split_every}
    train = load_split(root, train_split, extra_images=n_val, **options)
    val = None
    if val_name is not None:
        val = load_split(root, val_name, extra_images=len(train), **options)
        if (val.height, val.width) != (train.height, train.width):
            raise DatasetError(
                f"{root}: the {val_name} images are {val.width}x{val.height} but the "
                f"training images are {train.width}x{train.height}"
            )
    return Dataset(root, train, val)
