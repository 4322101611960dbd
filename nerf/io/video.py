"""Animations (orbit videos): animated GIF through Pillow, MP4 through imageio + ffmpeg."""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from nerf.io.images import as_hwc_array, quantise, write_encoded

__all__ = ["save_video_or_gif"]


def _mp4_available() -> bool:
    """True when imageio can reach an ffmpeg binary (through the imageio-ffmpeg package)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        return False
    return True


def _write_gif(temp: Path, frames: np.ndarray, fps: float) -> None:
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(
        temp,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(1, round(1000.0 / fps)),
        loop=0,
    )


def _write_mp4(temp: Path, frames: np.ndarray, fps: float) -> None:
    import imageio.v2 as imageio

    # yuv420p needs even sizes; macro_block_size=2 pads by at most one pixel instead of sixteen.
    with imageio.get_writer(temp, format="FFMPEG", fps=fps, macro_block_size=2) as writer:
        for frame in frames:
            writer.append_data(frame)


def save_video_or_gif(
    path: str | os.PathLike, frames: torch.Tensor | np.ndarray | Sequence[Any], *, fps: float = 10.0
) -> Path:
    """Writes an animation atomically: an animated GIF, or an MP4 when an encoder exists.

    A ``.gif`` path is written with Pillow (a 256-colour palette). A ``.mp4`` path is written
    with imageio + ffmpeg when the ``imageio-ffmpeg`` package is installed; otherwise a GIF is written next to it (same name,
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
        frames = np.stack([as_hwc_array(frame, "frame") for frame in frames])
    elif isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().to(torch.float32).numpy()
    array = np.asarray(frames)
    if array.ndim != 4 or array.shape[-1] != 3 or 0 in array.shape:
        raise ValueError(f"frames must be (N, H, W, 3) with N, H, W > 0, got {array.shape}")
    pixels = quantise(array, 8, path)

    if suffix == ".mp4":
        if _mp4_available():
            write_encoded(path, lambda temp: _write_mp4(temp, pixels, fps))
            return path
        path = path.with_suffix(".gif")
        warnings.warn(f"no MP4 encoder (imageio-ffmpeg) installed; writing {path}", stacklevel=2)
    write_encoded(path, lambda temp: _write_gif(temp, pixels, fps))
    return path
