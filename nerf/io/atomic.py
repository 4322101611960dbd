"""The one atomic writer: every file the project writes goes through :func:`atomic_write`.

The content is written to a hidden temporary sibling of the destination (same folder, same
extension, so format-sniffing encoders see the right one) and moved over the destination with
:func:`os.replace`: a reader sees either the old file or the complete new one, and a failed write
leaves the old file untouched and no temporary behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_folder",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "temporary_name",
]


def temporary_name(stem: str, suffix: str = "") -> str:
    """``.<stem>.<12 hex digits>.tmp<suffix>``: the hidden name of every temporary file and
    folder written here (run folders remove stale ones by this pattern)."""
    return f".{stem}.{uuid.uuid4().hex[:12]}.tmp{suffix}"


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
    temp = path.with_name(temporary_name(path.stem, path.suffix))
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


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a hidden sibling folder to fill; when the block succeeds it replaces ``path``
    (the old folder is moved aside, the new one renamed in, the old one deleted), and when it
    fails the sibling is removed and ``path`` left as it was.

    A reader sees the old folder or the complete new one (or, for the instant between the two
    renames, none); the parent folder must exist.
    """
    path = Path(path)
    temp = path.with_name(temporary_name(path.name))
    backup = path.with_name(temporary_name(path.name + ".old"))
    temp.mkdir()
    try:
        yield temp
        if path.exists():
            os.rename(path, backup)
            try:
                os.rename(temp, path)
            except BaseException:
                os.rename(backup, path)
                raise
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.rename(temp, path)
    finally:
        if temp.exists():
            shutil.rmtree(temp, ignore_errors=True)
