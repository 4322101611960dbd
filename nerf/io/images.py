"""Images on disk through OpenImageIO: PNG/JPEG/EXR and the sRGB transfer curve.

Pixel values in memory are ``float32`` tensors laid out ``(H, W, C)``. Integer files map to
``[0, 1]`` (``v / 255`` or ``v / 65535``); EXR values are kept as stored. Alpha is *straight*
(unassociated) on both read and write: OpenImageIO would otherwise premultiply PNG colour on read
and divide it back on write, which is lossy for small alpha.

Reading never applies a transfer curve: whether PNG values are sRGB-encoded is the caller's
choice, made explicit with :func:`srgb_to_linear` / :func:`linear_to_srgb`.

Every writer goes through :func:`nerf.io.atomic.atomic_write`: a reader sees either the old file
or the complete new one, and a failed write leaves the old file untouched.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import OpenImageIO as oiio
import torch

from nerf.errors import ImageReadError, ImageWriteError
from nerf.io.atomic import atomic_write

__all__ = [
    "ImageReadError",
    "ImageWriteError",
    "linear_to_srgb",
    "read_depth_exr",
    "read_image",
    "read_mask",
    "srgb_to_linear",
    "write_depth_exr",
    "write_image",
]

PathLike = str | os.PathLike


# --------------------------------------------------------------------------------------------
# sRGB transfer curve (IEC 61966-2-1)
# --------------------------------------------------------------------------------------------

_SRGB_LINEAR_KNEE = 0.0031308  # linear value where the curve switches from linear to power
_SRGB_ENCODED_KNEE = 0.04045  # the same point on the encoded side (12.92 * 0.0031308 ~ 0.04045)


def as_float_tensor(x: Any) -> tuple[torch.Tensor, bool]:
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
    v, was_numpy = as_float_tensor(x)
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
    lin, was_numpy = as_float_tensor(x)
    power = 1.055 * lin.clamp_min(_SRGB_LINEAR_KNEE) ** (1.0 / 2.4) - 0.055
    out = torch.where(lin <= _SRGB_LINEAR_KNEE, 12.92 * lin, power)
    return out.numpy() if was_numpy else out


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def one_line(message: str) -> str:
    """Collapses a (possibly multi-line, possibly empty) OpenImageIO message to one line."""
    parts = [p.strip() for p in message.splitlines() if p.strip()]
    return "; ".join(dict.fromkeys(parts)) or "no details from OpenImageIO"


def _straight_alpha_config() -> oiio.ImageSpec:
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    return config


@contextlib.contextmanager
def _library_stderr_silenced() -> Iterator[None]:
    """Sends file descriptor 2 to ``/dev/null`` for the block: libpng prints its own
    ``libpng error: ...`` line there before OpenImageIO reports the same error to us (our
    message carries it). Python's ``sys.stderr`` is flushed first, so nothing of ours is lost."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no real stderr: nothing to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _read_pixels(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Reads subimage 0 of ``path`` as float32 ``(H, W, C)`` plus its channel names."""
    if not path.exists():
        raise ImageReadError(f"cannot read image {str(path)!r}: no such file")
    if not path.is_file():
        raise ImageReadError(f"cannot read image {str(path)!r}: not a regular file")
    with _library_stderr_silenced():
        inp = oiio.ImageInput.open(str(path), _straight_alpha_config())
    if inp is None:
        reason = one_line(oiio.geterror())
        raise ImageReadError(f"cannot read image {str(path)!r}: unreadable or corrupt ({reason})")
    try:
        spec = inp.spec()
        names = tuple(spec.channelnames)
        with _library_stderr_silenced():
            pixels = inp.read_image(format="float")
        if pixels is None:
            reason = one_line(inp.geterror())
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


def read_mask(path: PathLike) -> torch.Tensor:
    """Reads a mask image (any format OpenImageIO decodes) as ``(H, W)`` float32 in ``[0, 1]``:
    its only channel, or the first of several (nerfstudio writes masks as grey images)."""
    pixels, _ = _read_pixels(Path(path))
    return torch.from_numpy(np.ascontiguousarray(pixels[..., 0]))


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


def write_encoded(path: Path, encode: Callable[[Path], None]) -> None:
    """Runs ``encode(temp_path)`` through the atomic writer; failures become
    :class:`ImageWriteError` (``ValueError`` passes through) and leave ``path`` as it was."""
    if not path.parent.is_dir():
        raise ImageWriteError(f"cannot write {str(path)!r}: folder {str(path.parent)!r} missing")
    try:
        atomic_write(path, encode)
    except (ImageWriteError, ValueError):
        raise
    except Exception as error:
        raise ImageWriteError(f"cannot write {str(path)!r}: {error}") from error


def as_hwc_array(image: Any, name: str) -> np.ndarray:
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


def quantise(array: np.ndarray, bits: int, path: Path) -> np.ndarray:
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
        raise ImageWriteError(f"cannot write {str(path)!r}: {one_line(oiio.geterror())}")
    try:
        ok = out.open(str(temp), spec) and out.write_image(np.ascontiguousarray(pixels))
        reason = one_line(out.geterror()) if not ok else ""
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
    array = as_hwc_array(image, "image")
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
        pixels = quantise(array, bits, path)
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

    write_encoded(path, lambda temp: _encode_oiio(temp, pixels, spec, format_name, path))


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
    array = as_hwc_array(depth, "depth")
    if array.shape[-1] != 1:
        raise ValueError(f"depth must be (H, W) or (H, W, 1), got {array.shape}")
    height, width, _ = array.shape
    spec = oiio.ImageSpec(width, height, 1, "float")
    spec.channelnames = (channel,)
    spec.attribute("compression", "zip")
    pixels = array.astype(np.float32)
    write_encoded(path, lambda temp: _encode_oiio(temp, pixels, spec, "openexr", path))
