"""Images on disk through OpenImageIO: PNG/JPEG/EXR, the sRGB transfer curve, and viewing aids.

Pixel values in memory are ``float32`` tensors laid out ``(H, W, C)``. Integer files map to
``[0, 1]`` (``v / 255`` or ``v / 65535``); EXR values are kept as stored. Alpha is *straight*
(unassociated) on both read and write: OpenImageIO would otherwise premultiply PNG colour on read
and divide it back on write, which is lossy for small alpha.

Reading never applies a transfer curve: whether PNG values are sRGB-encoded is the caller's
choice, made explicit with :func:`srgb_to_linear` / :func:`linear_to_srgb`.

Every writer is atomic: the file is encoded to a hidden temporary file in the destination folder
and moved over the destination with :func:`os.replace`, so a reader sees either the old file or
the complete new one, and a failed write leaves the old file untouched and no temporary behind.
"""

from __future__ import annotations

import math
import os
import uuid
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import OpenImageIO as oiio
import torch

__all__ = [
    "ImageReadError",
    "ImageWriteError",
    "apply_colormap",
    "image_grid",
    "linear_to_srgb",
    "read_depth_exr",
    "read_image",
    "save_video_or_gif",
    "srgb_to_linear",
    "write_depth_exr",
    "write_image",
]

PathLike = str | os.PathLike


class ImageReadError(ValueError):
    """An image file is missing, unreadable, corrupt or has an unsupported layout."""


class ImageWriteError(OSError):
    """An image could not be encoded or moved into place."""


# --------------------------------------------------------------------------------------------
# sRGB transfer curve (IEC 61966-2-1)
# --------------------------------------------------------------------------------------------

_SRGB_LINEAR_KNEE = 0.0031308  # linear value where the curve switches from linear to power
_SRGB_ENCODED_KNEE = 0.04045  # the same point on the encoded side (12.92 * 0.0031308 ~ 0.04045)


def _as_float_tensor(x: Any) -> tuple[torch.Tensor, bool]:
    """Returns ``(tensor, was_numpy)``; integer or bool input becomes float32."""
    was_numpy = isinstance(x, np.ndarray)
    t = torch.from_numpy(np.ascontiguousarray(x)) if was_numpy else torch.as_tensor(x)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    return t, was_numpy


def srgb_to_linear(x: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Decodes sRGB-encoded values to linear light (IEC 61966-2-1).

    ``L = V / 12.92`` for ``V <= 0.04045``, else ``L = ((V + 0.055) / 1.055) ** 2.4``.
    Values outside ``[0, 1]`` follow the same two pieces (negatives stay on the linear piece), and
    gradients are finite everywhere.

    Args:
        x: ``(...)`` encoded values, a tensor or a numpy array.

    Returns:
        ``(...)`` linear values, of the same kind (tensor or array) and float dtype as ``x``.
    """
    v, was_numpy = _as_float_tensor(x)
    # Clamp the power branch's base so that its unused half never produces NaN (or NaN gradients).
    power = ((v.clamp_min(_SRGB_ENCODED_KNEE) + 0.055) / 1.055) ** 2.4
    out = torch.where(v <= _SRGB_ENCODED_KNEE, v / 12.92, power)
    return out.numpy() if was_numpy else out


def linear_to_srgb(x: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Encodes linear light with the sRGB transfer curve (IEC 61966-2-1).

    ``V = 12.92 L`` for ``L <= 0.0031308``, else ``V = 1.055 L ** (1 / 2.4) - 0.055``.

    Args:
        x: ``(...)`` linear values, a tensor or a numpy array.

    Returns:
        ``(...)`` encoded values, of the same kind (tensor or array) and float dtype as ``x``.
    """
    lin, was_numpy = _as_float_tensor(x)
    power = 1.055 * lin.clamp_min(_SRGB_LINEAR_KNEE) ** (1.0 / 2.4) - 0.055
    out = torch.where(lin <= _SRGB_LINEAR_KNEE, 12.92 * lin, power)
    return out.numpy() if was_numpy else out


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def _one_line(message: str) -> str:
    """Collapses a (possibly multi-line, possibly empty) OpenImageIO message to one line."""
    parts = [p.strip() for p in message.splitlines() if p.strip()]
    return "; ".join(dict.fromkeys(parts)) or "no details from OpenImageIO"


def _straight_alpha_config() -> oiio.ImageSpec:
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    return config


def _read_pixels(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Reads subimage 0 of ``path`` as float32 ``(H, W, C)`` plus its channel names."""
    if not path.exists():
        raise ImageReadError(f"cannot read image {str(path)!r}: no such file")
    if not path.is_file():
        raise ImageReadError(f"cannot read image {str(path)!r}: not a regular file")
    inp = oiio.ImageInput.open(str(path), _straight_alpha_config())
    if inp is None:
        reason = _one_line(oiio.geterror())
        raise ImageReadError(f"cannot read image {str(path)!r}: unreadable or corrupt ({reason})")
    try:
        spec = inp.spec()
        names = tuple(spec.channelnames)
        pixels = inp.read_image(format="float")
        if pixels is None:
            reason = _one_line(inp.geterror())
            raise ImageReadError(
                f"cannot read image {str(path)!r}: unreadable or corrupt ({reason})"
            )
    finally:
        inp.close()
        oiio.geterror()  # never leave OpenImageIO's global error state set for the next caller
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    return pixels, names


def read_image(path: PathLike) -> torch.Tensor:
    """Reads an RGB or RGBA image (PNG, JPEG, EXR, anything OpenImageIO decodes).

    Integer formats (8- or 16-bit) map to ``[0, 1]`` as ``v / (2**bits - 1)``; float formats
    (EXR) keep their stored values. No transfer curve is applied, and alpha stays straight.

    Args:
        path: the image file.

    Returns:
        ``(H, W, C)`` float32 tensor, ``C`` = 3 (RGB) or 4 (RGBA).

    Raises:
        ImageReadError: the file is missing, unreadable or corrupt, or has a channel count other
            than 3 or 4. The one-line message names the file.
    """
    path = Path(path)
    pixels, names = _read_pixels(path)
    if pixels.shape[-1] not in (3, 4):
        raise ImageReadError(
            f"cannot read image {str(path)!r}: it has {pixels.shape[-1]} channels "
            f"{'/'.join(names)}; expected 3 (RGB) or 4 (RGBA)"
        )
    return torch.from_numpy(np.ascontiguousarray(pixels))


def read_depth_exr(path: PathLike, *, channel: str | None = None) -> torch.Tensor:
    """Reads one channel of a float image, e.g. a depth map written by :func:`write_depth_exr`.

    Args:
        path: the image file (normally EXR).
        channel: the channel name to read; ``None`` requires a single-channel file.

    Returns:
        ``(H, W)`` float32 tensor of the stored values.

    Raises:
        ImageReadError: the file is missing or corrupt, the channel does not exist, or
            ``channel`` is ``None`` and the file has several channels.
    """
    path = Path(path)
    pixels, names = _read_pixels(path)
    if channel is None:
        if len(names) != 1:
            raise ImageReadError(
                f"cannot read depth {str(path)!r}: it has channels {'/'.join(names)}; "
                "pass channel= to choose one"
            )
        index = 0
    elif channel in names:
        index = names.index(channel)
    else:
        raise ImageReadError(
            f"cannot read depth {str(path)!r}: no channel {channel!r} among {'/'.join(names)}"
        )
    return torch.from_numpy(np.ascontiguousarray(pixels[..., index]))


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

_OIIO_FORMATS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".exr": "openexr"}
_DEFAULT_BIT_DEPTH = {"png": 8, "jpeg": 8, "openexr": 32}
_ALLOWED_BIT_DEPTHS = {"png": (8, 16), "jpeg": (8,), "openexr": (16, 32)}
_CHANNEL_NAMES = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def _atomic_write(path: Path, encode: Callable[[Path], None]) -> None:
    """Runs ``encode(temp_path)`` into a hidden sibling of ``path``, then moves it over ``path``.

    The temporary keeps ``path``'s extension so that format-sniffing encoders see the right one.
    On any failure the temporary is removed and ``path`` is left as it was.
    """
    if not path.parent.is_dir():
        raise ImageWriteError(f"cannot write {str(path)!r}: folder {str(path.parent)!r} missing")
    temp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        encode(temp)
        os.replace(temp, path)
    except BaseException as error:
        temp.unlink(missing_ok=True)
        if isinstance(error, ImageWriteError | ValueError) or not isinstance(error, Exception):
            raise
        raise ImageWriteError(f"cannot write {str(path)!r}: {error}") from error


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` to ``path`` through a hidden sibling temporary file and a rename, so that
    readers see the old file or the new one, never half of one; the temporary is removed on
    failure."""
    path = Path(path)
    temp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        temp.write_text(text, encoding="utf-8")
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)


def _to_numpy_hwc(image: Any, name: str) -> np.ndarray:
    """Converts a tensor/array ``(H, W)`` or ``(H, W, C)`` to float numpy ``(H, W, C)``."""
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu()
        if not image.is_floating_point():
            raise ValueError(f"{name} must be a float tensor in [0, 1], got dtype {image.dtype}")
        array = image.to(torch.float32 if image.dtype != torch.float64 else torch.float64).numpy()
    else:
        array = np.asarray(image)
        if not np.issubdtype(array.dtype, np.floating):
            raise ValueError(f"{name} must be a float array in [0, 1], got dtype {array.dtype}")
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{name} must be (H, W) or (H, W, C) with H, W > 0, got {array.shape}")
    return array


def _quantise(array: np.ndarray, bits: int, path: Path) -> np.ndarray:
    """Rounds ``[0, 1]`` floats to unsigned integers of ``bits`` bits, clipping out-of-range."""
    if not np.all(np.isfinite(array)):
        raise ValueError(
            f"cannot write {str(path)!r}: image has NaN/inf values, which {bits}-bit "
            "integer formats cannot store"
        )
    top = float(2**bits - 1)
    dtype = np.uint8 if bits == 8 else np.uint16
    return np.clip(np.rint(array.astype(np.float64) * top), 0.0, top).astype(dtype)


def _encode_oiio(
    temp: Path, pixels: np.ndarray, spec: oiio.ImageSpec, format_name: str, path: Path
) -> None:
    """Encodes one ``(H, W, C)`` array with OpenImageIO, raising on any reported failure."""
    out = oiio.ImageOutput.create(format_name)
    if out is None:
        raise ImageWriteError(f"cannot write {str(path)!r}: {_one_line(oiio.geterror())}")
    try:
        ok = out.open(str(temp), spec) and out.write_image(np.ascontiguousarray(pixels))
        reason = _one_line(out.geterror()) if not ok else ""
    finally:
        closed = out.close()
        oiio.geterror()
    if not ok or not closed:
        raise ImageWriteError(f"cannot write {str(path)!r}: encoder failed ({reason})")


def write_image(
    path: PathLike, image: torch.Tensor | np.ndarray, *, bit_depth: int | None = None
) -> None:
    """Writes an image atomically; the format comes from the extension.

    ==========  ==================  ===================================================
    extension   ``bit_depth``        storage
    ==========  ==================  ===================================================
    ``.png``    8 (default) or 16   ``round(clip(x, 0, 1) * (2**bits - 1))``, 1/3/4 ch.
    ``.jpg``    8                   as PNG, quality 95, 1 or 3 channels
    ``.exr``    32 (default) or 16  float32 or half, ZIP-compressed (lossless), 1/3/4 ch.
    ==========  ==================  ===================================================

    Channels are written as Y, RGB or RGBA; alpha is straight (not premultiplied).

    Args:
        path: destination file; its folder must exist. An existing file is replaced.
        image: ``(H, W)`` or ``(H, W, C)`` float tensor/array, ``C`` in {1, 3, 4}; values in
            ``[0, 1]`` for PNG/JPEG (clipped), any finite or non-finite floats for EXR.
        bit_depth: bits per channel (see the table); ``None`` takes the format's default.

    Raises:
        ValueError: unknown extension, bad shape, dtype, channel count or bit depth, or NaN/inf
            values for an integer format. Nothing is written.
        ImageWriteError: the encoder or the final move failed. ``path`` keeps its old content
            and no temporary file is left behind.
    """
    path = Path(path)
    format_name = _OIIO_FORMATS.get(path.suffix.lower())
    if format_name is None:
        raise ValueError(
            f"cannot write {str(path)!r}: unsupported extension {path.suffix!r}; "
            f"expected one of {sorted(_OIIO_FORMATS)}"
        )
    bits = _DEFAULT_BIT_DEPTH[format_name] if bit_depth is None else bit_depth
    if bits not in _ALLOWED_BIT_DEPTHS[format_name]:
        raise ValueError(
            f"cannot write {str(path)!r}: bit_depth={bit_depth} is not one of "
            f"{_ALLOWED_BIT_DEPTHS[format_name]} for {path.suffix}"
        )
    array = _to_numpy_hwc(image, "image")
    height, width, n_channels = array.shape
    allowed_channels = (1, 3) if format_name == "jpeg" else (1, 3, 4)
    if n_channels not in allowed_channels:
        raise ValueError(
            f"cannot write {str(path)!r}: image {array.shape} has {n_channels} channels; "
            f"{path.suffix} takes {allowed_channels}"
        )

    if format_name == "openexr":
        pixels = array.astype(np.float16 if bits == 16 else np.float32)
        type_name = "half" if bits == 16 else "float"
    else:
        pixels = _quantise(array, bits, path)
        type_name = "uint8" if bits == 8 else "uint16"
    spec = oiio.ImageSpec(width, height, n_channels, type_name)
    spec.channelnames = _CHANNEL_NAMES[n_channels]
    if n_channels == 4:
        spec.alpha_channel = 3
        spec.attribute("oiio:UnassociatedAlpha", 1)
    if format_name == "openexr":
        spec.attribute("compression", "zip")
    elif format_name == "jpeg":
        spec.attribute("Compression", "jpeg:95")

    _atomic_write(path, lambda temp: _encode_oiio(temp, pixels, spec, format_name, path))


def write_depth_exr(
    path: PathLike, depth: torch.Tensor | np.ndarray, *, channel: str = "Z"
) -> None:
    """Writes a single-channel float32 EXR (lossless ZIP), atomically, e.g. a depth map.

    Args:
        path: destination ``.exr`` file; its folder must exist.
        depth: ``(H, W)`` or ``(H, W, 1)`` float values (scene units; inf/NaN are kept).
        channel: the EXR channel name, ``"Z"`` by default (the OpenEXR depth convention).

    Raises:
        ValueError: not an ``.exr`` path, a bad shape or dtype, or an empty channel name.
        ImageWriteError: the encoder or the final move failed (``path`` is left untouched).
    """
    path = Path(path)
    if path.suffix.lower() != ".exr":
        raise ValueError(f"cannot write depth {str(path)!r}: expected a .exr path")
    if not channel:
        raise ValueError("channel name must be a non-empty string")
    array = _to_numpy_hwc(depth, "depth")
    if array.shape[-1] != 1:
        raise ValueError(f"depth must be (H, W) or (H, W, 1), got {array.shape}")
    height, width, _ = array.shape
    spec = oiio.ImageSpec(width, height, 1, "float")
    spec.channelnames = (channel,)
    spec.attribute("compression", "zip")
    pixels = array.astype(np.float32)
    _atomic_write(path, lambda temp: _encode_oiio(temp, pixels, spec, "openexr", path))


# --------------------------------------------------------------------------------------------
# Animations
# --------------------------------------------------------------------------------------------


def _pillow_image() -> Any:
    """Returns the ``PIL.Image`` module, or ``None`` when Pillow is not installed."""
    try:
        from PIL import Image
    except ImportError:
        return None
    return Image


def _mp4_available() -> bool:
    """True when imageio can reach an ffmpeg binary (through the imageio-ffmpeg package)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        return False
    return True


def _write_gif_pillow(temp: Path, frames: np.ndarray, fps: float) -> None:
    image_module = _pillow_image()
    images = [image_module.fromarray(frame) for frame in frames]
    images[0].save(
        temp,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(1, round(1000.0 / fps)),
        loop=0,
    )


def _write_gif_oiio(temp: Path, frames: np.ndarray, fps: float, path: Path) -> None:
    n_frames, height, width, _ = frames.shape
    specs = []
    for _ in range(n_frames):
        spec = oiio.ImageSpec(width, height, 3, "uint8")
        # GIF stores delays in centiseconds; a rational fps with denominator 100 keeps that exact.
        spec.attribute("FramesPerSecond", oiio.TypeRational, (max(1, round(fps * 100)), 100))
        spec.attribute("oiio:LoopCount", 0)
        specs.append(spec)
    out = oiio.ImageOutput.create("gif")
    if out is None or not out.supports("multiimage"):
        oiio.geterror()
        raise ImageWriteError(f"cannot write {str(path)!r}: no animated GIF writer available")
    try:
        ok = out.open(str(temp), specs)
        for index, frame in enumerate(frames):
            if not ok:
                break
            if index > 0:
                ok = out.open(str(temp), specs[index], "AppendSubimage")
            ok = ok and out.write_image(np.ascontiguousarray(frame))
        reason = _one_line(out.geterror()) if not ok else ""
    finally:
        closed = out.close()
        oiio.geterror()
    if not ok or not closed:
        raise ImageWriteError(f"cannot write {str(path)!r}: GIF encoder failed ({reason})")


def _write_mp4(temp: Path, frames: np.ndarray, fps: float) -> None:
    import imageio.v2 as imageio

    # yuv420p needs even sizes; macro_block_size=2 pads by at most one pixel instead of sixteen.
    with imageio.get_writer(temp, format="FFMPEG", fps=fps, macro_block_size=2) as writer:
        for frame in frames:
            writer.append_data(frame)


def save_video_or_gif(
    path: PathLike, frames: torch.Tensor | np.ndarray | Sequence[Any], *, fps: float = 10.0
) -> Path:
    """Writes an animation atomically: an animated GIF, or an MP4 when an encoder exists.

    A ``.gif`` path is written with Pillow if it is installed, else with OpenImageIO's GIF writer
    (256-colour palette either way). A ``.mp4`` path is written with imageio + ffmpeg when the
    ``imageio-ffmpeg`` package is installed; otherwise a GIF is written next to it (same name,
    ``.gif`` suffix) with a warning. GIF delays are whole centiseconds and most viewers slow down
    delays under 2 cs, so keep ``fps <= 50``.

    Args:
        path: destination ``.gif`` or ``.mp4``; its folder must exist.
        frames: ``(N, H, W, 3)`` floats in ``[0, 1]`` (clipped, rounded to 8 bits), or a sequence
            of ``(H, W, 3)`` frames.
        fps: frames per second, > 0.

    Returns:
        The path actually written (differs from ``path`` only on the MP4-to-GIF fallback).

    Raises:
        ValueError: unknown extension, bad shape, no frames, non-finite values, or ``fps <= 0``.
        ImageWriteError: the encoder or the final move failed (``path`` is left untouched).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"cannot write {str(path)!r}: expected a .gif or .mp4 path")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be finite and > 0, got {fps}")
    if isinstance(frames, Sequence) and not isinstance(frames, np.ndarray):
        if len(frames) == 0:
            raise ValueError("frames is empty")
        frames = np.stack([_to_numpy_hwc(frame, "frame") for frame in frames])
    elif isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().to(torch.float32).numpy()
    array = np.asarray(frames)
    if array.ndim != 4 or array.shape[-1] != 3 or 0 in array.shape:
        raise ValueError(f"frames must be (N, H, W, 3) with N, H, W > 0, got {array.shape}")
    pixels = _quantise(array, 8, path)

    if suffix == ".mp4":
        if _mp4_available():
            _atomic_write(path, lambda temp: _write_mp4(temp, pixels, fps))
            return path
        path = path.with_suffix(".gif")
        warnings.warn(f"no MP4 encoder (imageio-ffmpeg) installed; writing {path}", stacklevel=2)
    if _pillow_image() is not None:
        _atomic_write(path, lambda temp: _write_gif_pillow(temp, pixels, fps))
    else:
        _atomic_write(path, lambda temp: _write_gif_oiio(temp, pixels, fps, path))
    return path


# --------------------------------------------------------------------------------------------
# Viewing aids: colour maps and image grids
# --------------------------------------------------------------------------------------------

# 17 evenly spaced knots per map, interpolated linearly. The knots are a least-squares fit of a
# piecewise-linear curve to the published colour maps (Google's Turbo; matplotlib's inferno),
# within 0.023 (turbo) and 0.015 (inferno) of them everywhere: enough for a visual aid.
_COLORMAP_KNOTS = {
    "turbo": (
        (0.191, 0.067, 0.231),
        (0.253, 0.248, 0.636),
        (0.279, 0.417, 0.898),
        (0.268, 0.575, 1.000),
        (0.160, 0.733, 0.934),
        (0.077, 0.866, 0.768),
        (0.178, 0.950, 0.606),
        (0.423, 0.998, 0.387),
        (0.644, 0.996, 0.225),
        (0.801, 0.932, 0.199),
        (0.936, 0.818, 0.231),
        (0.999, 0.683, 0.211),
        (0.989, 0.499, 0.131),
        (0.927, 0.316, 0.054),
        (0.824, 0.186, 0.017),
        (0.674, 0.085, 0.003),
        (0.477, 0.012, 0.009),
    ),
    "inferno": (
        (0.000, 0.000, 0.005),
        (0.036, 0.028, 0.134),
        (0.125, 0.050, 0.291),
        (0.236, 0.033, 0.402),
        (0.339, 0.060, 0.431),
        (0.438, 0.099, 0.433),
        (0.538, 0.134, 0.417),
        (0.637, 0.170, 0.384),
        (0.734, 0.213, 0.333),
        (0.821, 0.271, 0.269),
        (0.894, 0.349, 0.196),
        (0.947, 0.445, 0.121),
        (0.980, 0.554, 0.027),
        (0.990, 0.671, 0.050),
        (0.978, 0.794, 0.197),
        (0.942, 0.917, 0.398),
        (0.978, 1.000, 0.659),
    ),
}


def apply_colormap(
    x: torch.Tensor | np.ndarray,
    name: str = "turbo",
    *,
    normalize: bool = True,
    vmin: float | None = None,
    vmax: float | None = None,
) -> torch.Tensor:
    """Maps scalars (depth, error) to colours with ``"turbo"`` or ``"inferno"``.

    With ``normalize``, ``u = (x - vmin) / (vmax - vmin)``, where a missing bound is the min/max
    of the finite values of ``x``; without it ``u = x``. Then ``u`` is clipped to ``[0, 1]``.
    Non-finite values (e.g. depth at empty pixels) are drawn black and ignored by the range.

    Args:
        x: ``(...)`` scalars, e.g. ``(H, W)``.
        name: ``"turbo"`` (rainbow-like, for depth) or ``"inferno"`` (luminance increases
            monotonically: for errors).
        normalize: rescale ``[vmin, vmax]`` to ``[0, 1]``; if False, ``x`` is already in
            ``[0, 1]`` and ``vmin``/``vmax`` must be None.
        vmin, vmax: explicit range (only with ``normalize``), e.g. ``0`` and a fixed maximum
            error to make heat maps of several images comparable.

    Returns:
        ``(..., 3)`` float32 RGB in ``[0, 1]`` (display-referred; not to be linearised).

    Raises:
        ValueError: unknown map name, or ``vmin``/``vmax`` given with ``normalize=False``, or
            ``vmax < vmin``.
    """
    if name not in _COLORMAP_KNOTS:
        raise ValueError(f"unknown colormap {name!r}; expected one of {sorted(_COLORMAP_KNOTS)}")
    if not normalize and (vmin is not None or vmax is not None):
        raise ValueError("vmin/vmax need normalize=True")
    values, _ = _as_float_tensor(x)
    values = values.detach().to(torch.float64)
    finite = torch.isfinite(values)
    if normalize:
        lo = vmin if vmin is not None else (values[finite].min().item() if finite.any() else 0.0)
        hi = vmax if vmax is not None else (values[finite].max().item() if finite.any() else 1.0)
        if hi < lo:
            raise ValueError(f"vmax={hi} is below vmin={lo}")
        # A constant field (hi == lo) maps to the low end rather than dividing by zero.
        u = (values - lo) / (hi - lo) if hi > lo else torch.zeros_like(values)
    else:
        u = values
    u = torch.where(finite, u, torch.zeros_like(u)).clamp(0.0, 1.0)

    knots = torch.tensor(_COLORMAP_KNOTS[name], dtype=torch.float64)  # (K, 3)
    position = u * (knots.shape[0] - 1)
    left = position.floor().long().clamp(max=knots.shape[0] - 2)
    frac = (position - left).unsqueeze(-1)  # (..., 1)
    rgb = knots[left] * (1.0 - frac) + knots[left + 1] * frac  # (..., 3)
    rgb = torch.where(finite.unsqueeze(-1), rgb, torch.zeros_like(rgb))
    return rgb.clamp(0.0, 1.0).to(torch.float32)


def image_grid(
    images: Sequence[torch.Tensor] | torch.Tensor,
    ncols: int,
    pad: int = 2,
    pad_value: float = 1.0,
) -> torch.Tensor:
    """Tiles equally sized images row by row into one image, with ``pad`` pixels between cells.

    Image ``i`` goes to row ``i // ncols`` and column ``i % ncols``; its top-left pixel lands at
    ``(pad + row * (H + pad), pad + col * (W + pad))``. The border is padded too, and cells after
    the last image are filled with ``pad_value``. ``ncols`` larger than the number of images is
    reduced to it.

    Args:
        images: ``N`` tensors ``(H, W, C)`` (or one ``(N, H, W, C)`` tensor), same shape each.
        ncols: number of columns, >= 1.
        pad: padding in pixels, >= 0.
        pad_value: value of the padding (1.0 is white).

    Returns:
        ``(pad + rows * (H + pad), pad + cols * (W + pad), C)`` tensor, ``rows = ceil(N / cols)``,
        with the dtype of the images.

    Raises:
        ValueError: no images, differing shapes, images not ``(H, W, C)``, ``ncols < 1`` or
            ``pad < 0``.
    """
    tiles = [torch.as_tensor(image) for image in images]
    if not tiles:
        raise ValueError("image_grid needs at least one image")
    if ncols < 1 or pad < 0:
        raise ValueError(f"need ncols >= 1 and pad >= 0, got ncols={ncols}, pad={pad}")
    shape = tiles[0].shape
    for index, tile in enumerate(tiles):
        if tile.ndim != 3 or tile.shape != shape:
            raise ValueError(
                f"images must all be (H, W, C) of one shape: image 0 is {tuple(shape)}, "
                f"image {index} is {tuple(tile.shape)}"
            )
    height, width, n_channels = shape
    cols = min(ncols, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    grid = torch.full(
        (pad + rows * (height + pad), pad + cols * (width + pad), n_channels),
        pad_value,
        dtype=tiles[0].dtype,
        device=tiles[0].device,
    )
    for index, tile in enumerate(tiles):
        top = pad + (index // cols) * (height + pad)
        left = pad + (index % cols) * (width + pad)
        grid[top : top + height, left : left + width] = tile
    return grid
