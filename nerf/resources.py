"""The presets shipped with the package: training configs and scene descriptions.

In a checkout they are the top-level ``configs/`` folder; an installed package carries the same
files as ``nerf.presets`` (pyproject.toml maps one onto the other), so a preset name means the
same file either way::

    find_preset("fast", "train")   -> .../train/fast.yaml
    find_preset("blob", "scenes")  -> .../scenes/blob.yaml
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PRESET_KINDS", "find_preset", "missing_file_message", "preset_names", "presets_root"]

PRESET_KINDS = ("train", "scenes")
"""The preset folders: training configs and scene descriptions."""


def presets_root() -> Path:
    """The folder holding ``train/`` and ``scenes/``: ``nerf/presets`` in an installed package,
    the top-level ``configs/`` in a checkout (editable installs included)."""
    package = Path(__file__).resolve().parent
    installed = package / "presets"
    if (installed / "train").is_dir():
        return installed
    return package.parent / "configs"


def preset_names(kind: str) -> list[str]:
    """The names of the presets of ``kind`` (``train`` or ``scenes``), sorted."""
    if kind not in PRESET_KINDS:
        raise ValueError(f"preset kind must be one of {PRESET_KINDS}, got {kind!r}")
    folder = presets_root() / kind
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def find_preset(name_or_path: str | os.PathLike, kind: str) -> Path:
    """``name_or_path`` as a file: an existing path as it is, else the preset of that name.

    A bare name (``fast``, ``fast.yaml``) that is not a file in the current folder names a preset
    of ``kind``; anything else is returned unchanged, so the loader reports the missing file.
    """
    path = Path(name_or_path)
    if path.exists() or len(path.parts) != 1 or path.suffix not in ("", ".yaml"):
        return path
    candidate = presets_root() / kind / f"{path.stem}.yaml"
    return candidate if candidate.is_file() else path


def missing_file_message(path: str | os.PathLike, kind: str, what: str) -> str | None:
    """The one-line complaint about a ``what`` file (``config``, ``scene``) that does not exist,
    naming the presets when ``path`` looks like a preset name; ``None`` when it exists."""
    path = Path(path)
    if path.exists():
        return None
    if len(path.parts) == 1 and path.suffix in ("", ".yaml"):
        names = ", ".join(preset_names(kind))
        return f"{path}: no such {what} file or {what} preset (presets: {names})"
    return f"{path}: no such {what} file"
