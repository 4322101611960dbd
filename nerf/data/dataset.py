"""Datasets held in memory: the images and cameras of a split, in either layout on disk.

:mod:`nerf.data.layouts` says which frames, cameras and bounds a split has (the Blender
``transforms_{split}.json`` files, or one nerfstudio ``transforms.json``); this module reads the
images. Their values are *premultiplied* colour ``rgb = alpha * colour`` plus ``alpha``.
Compositing on a background ``b`` is then ``rgb + (1 - alpha) b`` -- the same formula the
renderer uses -- and downscaling by area averaging commutes with compositing, so it is exact for
any background. PNG values are used as stored (sRGB-encoded, as NeRF does), EXR values as stored
(linear).

In memory the images stay compact (100 views at 800x800 are 64 M pixels): 8-bit images at
their own size as the file stores them, straight RGBA ``uint8`` (4 bytes a pixel, premultiplied
when a batch is drawn: the same float32 values as premultiplying the decoded file); float or
16-bit sources at their own size as premultiplied RGBA ``float16`` (8 bytes a pixel, a relative
rounding of at most ``2^-11``); downscaled images as premultiplied RGBA ``float32``, so the area
average stays exact (16 bytes a pixel of the smaller image, at most 4 a pixel of the file's at
``data.downscale >= 2``). Batches convert only the pixels they draw (:meth:`ImageSet.pixels_at`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tqdm import tqdm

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
    "decode_pixels",
    "load_dataset",
    "load_split",
]

BYTES_PER_PIXEL = {torch.uint8: 4, torch.float16: 8, torch.float32: 16}
"""In-memory cost of one pixel by storage dtype: straight RGBA uint8 (8-bit sources at their
size), premultiplied RGBA float16 (other sources at their size) or float32 (downscaled)."""

_UINT8_VALUES = torch.arange(256, dtype=torch.float32) * (1.0 / 255.0)
"""The float32 values an 8-bit file decodes to (``k * (1 / 255)``, OpenImageIO's conversion)."""


MIN_IMAGE_SIDE = 8
"""Fewest pixels a side of a (downscaled) image: below it a view holds no structure to learn."""


@dataclass
class ImageSet:
    """The images and cameras of one split, all of one size.

    Attributes:
        name: split name (``train``, ``val``, ``test``).
        pixels: ``(n_images, H, W, 4)``: straight RGBA ``uint8`` or premultiplied RGBA
            ``float16`` / ``float32`` (see the module); :attr:`rgb`, :attr:`alpha`, :meth:`pixels_at` and
            :meth:`image` decode it to premultiplied float32.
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
    pixels: torch.Tensor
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
        return self.pixels.shape[0]

    @property
    def height(self) -> int:
        return self.pixels.shape[1]

    @property
    def width(self) -> int:
        return self.pixels.shape[2]

    @property
    def has_alpha(self) -> bool:
        opaque = 255 if self.pixels.dtype == torch.uint8 else 1.0
        return bool((self.pixels[..., 3] < opaque).any())

    @property
    def rgb(self) -> torch.Tensor:
        """``(n_images, H, W, 3)`` premultiplied colour, float32 (decoded in full: batches use
        :meth:`pixels_at`)."""
        return decode_pixels(self.pixels)[0]

    @property
    def alpha(self) -> torch.Tensor:
        """``(n_images, H, W)`` opacity in ``[0, 1]``, float32 (ones for RGB images)."""
        return decode_pixels(self.pixels[..., 3:])[1]

    def pixels_at(
        self, index: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Premultiplied ``rgb (n, 3)`` and ``alpha (n,)`` (float32) of the pixels
        ``(index, rows, cols)`` (each ``(n,)``), converted from the compact storage."""
        flat = (index.long() * self.height + rows) * self.width + cols
        # One gather of whole 4-channel rows (faster than indexing three dimensions at once).
        return decode_pixels(self.pixels.view(-1, 4).index_select(0, flat))

    def image(self, index: int, background: torch.Tensor) -> torch.Tensor:
        """Image ``index`` composited over ``background`` ``(3,)``: ``(H, W, 3)``."""
        rgb, alpha = decode_pixels(self.pixels[index])
        return composite(rgb, alpha, background)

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


def decode_pixels(pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Premultiplied float32 ``rgb (..., 3)`` and ``alpha (...)`` of stored pixels ``(..., 4)``
    (:attr:`ImageSet.pixels`); ``(..., 1)``: the alpha alone (``rgb`` is then empty)."""
    if pixels.dtype == torch.uint8:
        values = _UINT8_VALUES[pixels.long()]
        alpha = values[..., -1]
        return values[..., :-1] * alpha[..., None], alpha
    values = pixels.float()
    return values[..., :-1], values[..., -1]


def _encode_pixels(image: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A decoded ``(H, W, 4)`` image (straight alpha for uint8, premultiplied otherwise) in the
    storage dtype."""
    if dtype == torch.uint8:
        return (image * 255.0).round_().to(torch.uint8)
    return image.to(dtype)


def _is_8bit(image: torch.Tensor) -> bool:
    """Whether every value of a decoded image is one an 8-bit file decodes to."""
    codes = (image * 255.0).round().clamp(0, 255).long()
    return bool(torch.equal(_UINT8_VALUES[codes], image))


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


def _check_memory(
    n_images: int, height: int, width: int, dtype: torch.dtype, max_gb: float, root: Path
) -> None:
    need = n_images * height * width * BYTES_PER_PIXEL[dtype]
    limit = max_gb * 2**30
    available = available_memory_bytes()
    what = f"{n_images} images of {width}x{height} at {BYTES_PER_PIXEL[dtype]} bytes/pixel"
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
    progress: bool = False,
) -> ImageSet:
    """Loads one split and its images, in either layout (:mod:`nerf.data.layouts`).

    Args:
        root: the dataset folder.
        split: split name.
        downscale: divide the image size by this factor (area averaging).
        max_memory_gb: refuse datasets whose tensors exceed this.
        extra_images: images of other splits to be loaded too, counted in the memory check.
        split_every: the hold-out rule of a nerfstudio file without split lists.
        progress: show a progress bar (tqdm, on stderr) while the images load.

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

    pixels = valid = None
    intrinsics: list[Intrinsics] = []
    files: list[str] = []
    first_size = None
    n_images = len(frames) + extra_images
    bar = tqdm(frames, desc=f"loading {split}", unit="image", disable=not progress, leave=False)
    for i, frame in enumerate(bar):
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
            # 8-bit files at their own size are kept as stored, other files at their size as
            # float16, downscaled images as float32 (their area average kept exact).
            full_size = (height, width) == size
            dtype = torch.float32
            if full_size:
                dtype = torch.uint8 if _is_8bit(image) else torch.float16
            _check_memory(n_images, height, width, dtype, max_memory_gb, root)
            pixels = torch.empty(len(frames), height, width, 4, dtype=dtype)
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
            straight = torch.cat([image[..., :3], image[..., 3:].clamp(0.0, 1.0)], dim=-1)
        else:
            straight = torch.cat([image, torch.ones_like(image[..., :1])], dim=-1)
        if pixels.dtype == torch.uint8 and not _is_8bit(straight):
            # A file of another depth among 8-bit ones: the split is float16 from here on.
            _check_memory(n_images, height, width, torch.float16, max_memory_gb, root)
            rgb, alpha = decode_pixels(pixels)
            pixels = torch.cat([rgb, alpha[..., None]], dim=-1).to(torch.float16)
        if pixels.dtype == torch.uint8:
            pixels[i] = _encode_pixels(straight, torch.uint8)
        else:
            a = straight[..., 3:]
            premultiplied = torch.cat([straight[..., :3] * a, a], dim=-1)
            pixels[i] = _downscaled(premultiplied, height, width).to(pixels.dtype)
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
        split, pixels, c2w, intrinsics, files, near, far, aabb, source.layout, notes, valid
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
    progress: bool = False,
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
    options = {
        "downscale": downscale,
        "max_memory_gb": max_memory_gb,
        "split_every": split_every,
        "progress": progress,
    }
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
