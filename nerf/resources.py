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
from typing import Any

from nerf import schema
from nerf.errors import UserError

__all__ = ["PRESET_KINDS", "find_preset", "preset_names", "presets_root", "read_preset_yaml"]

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


def read_preset_yaml(
    name_or_path: str | os.PathLike, kind: str, what: str, error: type[UserError]
) -> tuple[Path, Any]:
    """The file a preset name or path means (:func:`find_preset`) and its parsed YAML.

    Args:
        name_or_path: a preset name of ``kind`` or a path.
        kind: ``train`` or ``scenes``.
        what: what the file is, for messages (``config``, ``scene``).
        error: the :class:`~nerf.errors.UserError` subclass to raise.

    Raises:
        error: no such file (naming the presets when it looks like a preset name), a folder, an
            unreadable file or malformed YAML.
    """
    path = find_preset(name_or_path, kind)
    if not path.exists():
        message = f"{path}: no such {what} file"
        if len(path.parts) == 1 and path.suffix in ("", ".yaml"):
            names = ", ".join(preset_names(kind))
            message += f" or {what} preset (presets: {names})"
        raise error(message)
    return path, schema.read_yaml(path, what=what, error=error)
