"""The one atomic writer: every file the project writes goes through :func:`atomic_write`.

The content is written to a hidden temporary sibling of the destination (same folder, same
extension, so format-sniffing encoders see the right one) and moved over the destination with
:func:`os.replace`: a reader sees either the old file or the complete new one, and a failed write
leaves the old file untouched and no temporary behind.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "atomic_write_json", "atomic_write_text"]


def atomic_write(
    path: str | os.PathLike, write: Callable[[Path], None], *, fsync: bool = False
) -> Path:
    """Runs ``write(temp)`` into a hidden sibling of ``path``, then renames it over ``path``.

    Args:
        path: the destination; its folder must exist.
        write: writes the whole content to the temporary path it is given.
        fsync: flush the temporary to the disk before the rename (checkpoints: the rename must
            not reach the disk before the data).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        Whatever ``write`` raises (the temporary is removed and ``path`` left as it was).
    """
    path = Path(path)
    temp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        write(temp)
        if fsync:
            with open(temp, "rb") as handle:
                os.fsync(handle.fileno())
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda temp: temp.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | os.PathLike, data: Any) -> Path:
    """Writes ``data`` as indented JSON (plus a newline) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2) + "\n")
