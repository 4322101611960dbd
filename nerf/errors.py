"""The errors that mean bad input: each one's message is one line naming the file and the problem.

The command-line tools catch :class:`UserError` and print ``error: <message>`` with exit status
2 instead of a traceback (:class:`RunAborted`: exit status 3); anything else is a bug and keeps
its traceback.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DatasetError",
    "ExportError",
    "ImageReadError",
    "ImageWriteError",
    "RunAborted",
    "RunFolderError",
    "SceneError",
    "UserError",
]


class UserError(ValueError):
    """Bad input from the user: a file, a folder, a config key or a command-line value."""


class ConfigError(UserError):
    """A config file or override is malformed: the message names the source and the key."""


class SceneError(UserError):
    """A scene file is missing, malformed, or holds an unknown key or an invalid value."""


class DatasetError(UserError):
    """A dataset folder is missing, malformed, inconsistent, or may not be (over)written."""


class ImageReadError(UserError):
    """An image file is missing, unreadable, corrupt or has an unsupported layout."""


class RunFolderError(UserError):
    """A run folder cannot be used as asked (occupied, nothing to resume, bad checkpoint)."""


class ExportError(UserError):
    """An export was asked for with bad arguments (format, folder, resolution, level)."""


class ImageWriteError(OSError):
    """An image could not be encoded or moved into place (a disk or encoder failure)."""


class RunAborted(Exception):
    """A run that started had to stop part-way for a reason outside its input -- the disk filled
    up, an output became unwritable -- with its last checkpoint intact. The command-line tools
    print the one-line message and exit with status 3."""
