"""Datasets in the Blender ``transforms_{split}.json`` layout, held in memory, and ray batches.

The layout is the one of the NeRF synthetic scenes, read unchanged::

    scene/transforms_train.json   {"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0",
    scene/train/r_0.png             "transform_matrix": [[...4x4 camera-to-world...]]}, ...]}

* Intrinsics come from ``camera_angle_x`` (optionally ``camera_angle_y``), or from explicit
  ``fl_x``/``fl_y``/``cx``/``cy`` (pixels, optionally ``w``/``h``), at the top level or per frame.
* ``file_path`` is relative to the folder; without an extension ``.png`` is tried first.
* Optional ``near``, ``far`` (distances along unit rays) and ``aabb`` (``[[x0, y0, z0], [x1, y1,
  z1]]`` or six numbers) bound the scene.
* Poses are camera-to-world in the OpenGL/Blender convention (see :mod:`nerf.cameras`).

Images are kept as *premultiplied* colour ``rgb = alpha * colour`` plus ``alpha``. Compositing on
a background ``b`` is then ``rgb + (1 - alpha) b`` -- the same formula the renderer uses -- and
downscaling by area averaging commutes with compositing, so it is exact for any background. PNG
values are used as stored (sRGB-encoded, as NeRF does), EXR values as stored (linear).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from nerf.cameras import Intrinsics, Rays, pixel_rays, rays_for_pixels
from nerf.errors import DatasetError
from nerf.io import read_image
from nerf.render.dense import composite_background

__all__ = [
    "BYTES_PER_PIXEL",
    "Dataset",
    "DatasetError",
    "ImageSet",
    "RayBatch",
    "composite",
    "load_dataset",
    "load_split",
    "sample_ray_batch",
]

BYTES_PER_PIXEL = 16
"""In-memory cost of one pixel: float32 premultiplied RGB plus float32 alpha."""

_IMAGE_SUFFIXES = (".png", ".exr", ".jpg", ".jpeg")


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

    def rays(self, index: int) -> Rays:
        """Rays through the pixel centres of image ``index``, shape ``(H, W)``."""
        return pixel_rays(self.intrinsics[index], self.c2w[index])

    def camera_tensor(self) -> torch.Tensor:
        """``(n_images, 4)`` ``fx, fy, cx, cy`` in pixels, float32."""
        return torch.tensor([[k.fx, k.fy, k.cx, k.cy] for k in self.intrinsics])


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


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: cannot read ({error})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise DatasetError(
            f"{path}: malformed JSON at line {error.lineno}, column {error.colno}: {error.msg}"
        ) from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level")
    return data


def _number(value, what: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DatasetError(f"{path}: {what} must be a finite number, got {value!r}")
    return float(value)


def _pose(frame: dict, index: int, path: Path) -> torch.Tensor:
    where = f"frame {index} ({frame.get('file_path', '?')})"
    matrix = frame.get("transform_matrix")
    if matrix is None:
        raise DatasetError(f"{path}: {where} has no transform_matrix")
    try:
        c2w = torch.tensor(matrix, dtype=torch.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: {where}: transform_matrix is not a numeric matrix") from None
    if c2w.shape not in ((4, 4), (3, 4)):
        raise DatasetError(
            f"{path}: {where}: transform_matrix must be 4x4 or 3x4, got {tuple(c2w.shape)}"
        )
    if not bool(torch.isfinite(c2w).all()):
        raise DatasetError(f"{path}: {where}: transform_matrix has non-finite values")
    if c2w.shape == (3, 4):
        c2w = torch.cat([c2w, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    rotation = c2w[:3, :3]
    # Relative to the axes' lengths, so a uniformly scaled pose is fine but a rank-deficient one
    # (two equal axes, a zero axis) is caught.
    scale = rotation.norm(dim=0).prod()
    if float(scale) == 0.0 or abs(float(torch.linalg.det(rotation) / scale)) < 1e-6:
        raise DatasetError(f"{path}: {where}: transform_matrix is not invertible")
    if not torch.allclose(c2w[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise DatasetError(f"{path}: {where}: transform_matrix's last row must be 0 0 0 1")
    return c2w


def _intrinsics(meta: dict, frame: dict, width: int, height: int, path: Path) -> Intrinsics:
    """Per-frame keys override the top-level ones (nerfstudio style)."""

    def get(key):
        return frame.get(key, meta.get(key))

    if get("fl_x") is not None:
        fx = _number(get("fl_x"), "fl_x", path)
        fy = _number(get("fl_y"), "fl_y", path) if get("fl_y") is not None else fx
        cx = _number(get("cx"), "cx", path) if get("cx") is not None else 0.5 * width
        cy = _number(get("cy"), "cy", path) if get("cy") is not None else 0.5 * height
        for key, size in (("w", width), ("h", height)):
            if get(key) is not None and int(get(key)) != size:
                raise DatasetError(
                    f"{path}: {key}={get(key)} does not match the image size {width}x{height}"
                )
        try:
            return Intrinsics(fx, fy, cx, cy, width, height)
        except ValueError as error:
            raise DatasetError(f"{path}: {error}") from None
    if get("camera_angle_x") is None:
        raise DatasetError(f"{path}: no camera_angle_x and no fl_x: cannot tell the focal length")
    angle_x = _number(get("camera_angle_x"), "camera_angle_x", path)
    angle_y = get("camera_angle_y")
    angle_y = None if angle_y is None else _number(angle_y, "camera_angle_y", path)
    try:
        return Intrinsics.from_camera_angle_x(angle_x, width, height, angle_y)
    except ValueError as error:
        raise DatasetError(f"{path}: {error}") from None


def _image_file(root: Path, file_path: str, json_path: Path, index: int) -> Path:
    if not isinstance(file_path, str) or not file_path:
        raise DatasetError(f"{json_path}: frame {index} has no file_path")
    base = root / file_path
    if base.suffix.lower() in _IMAGE_SUFFIXES:
        return base
    for suffix in _IMAGE_SUFFIXES:
        candidate = base.with_name(base.name + suffix)
        if candidate.exists():
            return candidate
    return base.with_name(base.name + ".png")  # missing: read_image names it in its error


def _bounds(meta: dict, path: Path) -> tuple[float | None, float | None, list[float] | None]:
    near = _number(meta["near"], "near", path) if meta.get("near") is not None else None
    far = _number(meta["far"], "far", path) if meta.get("far") is not None else None
    if near is not None and far is not None and not 0 <= near < far:
        raise DatasetError(f"{path}: need 0 <= near < far, got near={near}, far={far}")
    aabb = meta.get("aabb")
    if aabb is not None:
        flat = aabb
        if isinstance(aabb, list) and len(aabb) == 2 and all(isinstance(c, list) for c in aabb):
            flat = [*aabb[0], *aabb[1]]
        if not isinstance(flat, list) or len(flat) != 6:
            raise DatasetError(f"{path}: aabb must be [[x0, y0, z0], [x1, y1, z1]], got {aabb!r}")
        flat = [_number(v, "aabb", path) for v in flat]
        if not all(flat[i] < flat[i + 3] for i in range(3)):
            raise DatasetError(f"{path}: aabb minimum must be below its maximum, got {aabb!r}")
        aabb = flat
    return near, far, aabb


def _downscaled(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Area average of ``(H, W, C)`` to ``(height, width, C)``."""
    if image.shape[:2] == (height, width):
        return image
    planes = image.permute(2, 0, 1)[None]
    return F.interpolate(planes, size=(height, width), mode="area")[0].permute(1, 2, 0)


def _available_memory_bytes() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _human(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.2f} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:.1f} MiB"


def _check_memory(n_images: int, height: int, width: int, max_gb: float, root: Path) -> None:
    need = n_images * height * width * BYTES_PER_PIXEL
    limit = max_gb * 2**30
    available = _available_memory_bytes()
    what = f"{n_images} images of {width}x{height} at {BYTES_PER_PIXEL} bytes/pixel"
    if need > limit:
        raise DatasetError(
            f"{root}: the dataset needs {_human(need)} in memory ({what}), over "
            f"data.max_memory_gb={max_gb:g}; set data.downscale (e.g. 2) or raise the limit"
        )
    if available is not None and need > 0.8 * available:
        raise DatasetError(
            f"{root}: the dataset needs {_human(need)} in memory ({what}) but only "
            f"{_human(available)} is available; set data.downscale (e.g. 2)"
        )


def _split_json(root: Path, split: str) -> Path:
    return root / f"transforms_{split}.json"


def load_split(
    root: str | os.PathLike,
    split: str,
    *,
    downscale: float = 1.0,
    max_memory_gb: float = 8.0,
    extra_images: int = 0,
) -> ImageSet:
    """Loads ``root/transforms_{split}.json`` and its images.

    Args:
        root: the dataset folder.
        split: split name.
        downscale: divide the image size by this factor (area averaging).
        max_memory_gb: refuse datasets whose tensors exceed this.
        extra_images: images of other splits to be loaded too, counted in the memory check.

    Raises:
        DatasetError: a missing folder or json, malformed json, missing keys, a bad or
            non-invertible pose, images of mixed sizes, or too little memory.
        nerf.io.ImageReadError: a missing or corrupt image (the message names it).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    path = _split_json(root, split)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file (expected the Blender transforms_*.json layout)")
    meta = _read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{path}: needs a non-empty 'frames' list")
    if not all(isinstance(f, dict) for f in frames):
        raise DatasetError(f"{path}: every entry of 'frames' must be an object")
    poses = [_pose(frame, i, path) for i, frame in enumerate(frames)]
    near, far, aabb = _bounds(meta, path)

    rgb = alpha = None
    intrinsics: list[Intrinsics] = []
    files: list[str] = []
    first_size = None
    for i, frame in enumerate(frames):
        file = _image_file(root, frame.get("file_path"), path, i)
        image = read_image(file)  # (H, W, 3 or 4)
        size = tuple(image.shape[:2])
        if first_size is None:
            first_size = size
            full = _intrinsics(meta, frame, size[1], size[0], path)
            scaled = full.scaled(1.0 / downscale)
            height, width = scaled.height, scaled.width
            _check_memory(len(frames) + extra_images, height, width, max_memory_gb, root)
            rgb = torch.empty(len(frames), height, width, 3)
            alpha = torch.empty(len(frames), height, width)
        elif size != first_size:
            raise DatasetError(
                f"{path}: images of mixed sizes: {files[0]} is {first_size[1]}x{first_size[0]}, "
                f"{file.relative_to(root)} is {size[1]}x{size[0]}"
            )
        k = _intrinsics(meta, frame, size[1], size[0], path).scaled(1.0 / downscale)
        if image.shape[-1] == 4:
            a = image[..., 3:].clamp(0.0, 1.0)
            premultiplied = torch.cat([image[..., :3] * a, a], dim=-1)
        else:
            premultiplied = torch.cat([image, torch.ones_like(image[..., :1])], dim=-1)
        small = _downscaled(premultiplied, height, width)
        rgb[i], alpha[i] = small[..., :3], small[..., 3]
        intrinsics.append(k)
        files.append(str(file.relative_to(root)))
    c2w = torch.stack(poses).to(torch.float32)
    return ImageSet(split, rgb, alpha, c2w, intrinsics, files, near, far, aabb)


def load_dataset(
    root: str | os.PathLike,
    *,
    train_split: str = "train",
    val_split: str | None = "val",
    fallback_val_split: str | None = "test",
    downscale: float = 1.0,
    max_memory_gb: float = 8.0,
) -> Dataset:
    """The training split and a validation split (``val_split``, else ``fallback_val_split``
    when that json exists, else none). Errors as :func:`load_split`."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    val_name = None
    for name in (val_split, fallback_val_split):
        if name and _split_json(root, name).is_file():
            val_name = name
            break
    n_val = 0
    if val_name is not None:
        n_val = len(_read_json(_split_json(root, val_name)).get("frames") or [])
    train = load_split(
        root, train_split, downscale=downscale, max_memory_gb=max_memory_gb, extra_images=n_val
    )
    val = None
    if val_name is not None:
        val = load_split(
            root,
            val_name,
            downscale=downscale,
            max_memory_gb=max_memory_gb,
            extra_images=len(train),
        )
        if (val.height, val.width) != (train.height, train.width):
            raise DatasetError(
                f"{_split_json(root, val_name)}: images are {val.width}x{val.height} but the "
                f"training images are {train.width}x{train.height}"
            )
    return Dataset(root, train, val)


# --------------------------------------------------------------------------------------------
# Ray batches
# --------------------------------------------------------------------------------------------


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
    generator: torch.Generator,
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
        flat = pixels[torch.randint(pixels.numel(), (n_rays,), generator=generator)]
        index, pixel = flat // (height * width), flat % (height * width)
        rows, cols = pixel // width, pixel % width
    elif crop_fraction is None or crop_fraction >= 1.0:
        flat = torch.randint(n * height * width, (n_rays,), generator=generator)
        index, pixel = flat // (height * width), flat % (height * width)
        rows, cols = pixel // width, pixel % width
    else:
        crop_h = max(1, round(height * crop_fraction))
        crop_w = max(1, round(width * crop_fraction))
        top, left = (height - crop_h) // 2, (width - crop_w) // 2
        flat = torch.randint(n * crop_h * crop_w, (n_rays,), generator=generator)
        index, pixel = flat // (crop_h * crop_w), flat % (crop_h * crop_w)
        rows, cols = top + pixel // crop_w, left + pixel % crop_w
    offsets = torch.rand(n_rays, 2, generator=generator) if jitter else None
    rays = rays_for_pixels(images.c2w[index], cameras[index], rows, cols, offsets)
    return RayBatch(rays, images.rgb[index, rows, cols], images.alpha[index, rows, cols])
