"""The console scripts (``[project.scripts]`` in pyproject.toml): each runs its
:mod:`nerf.cli` entry point and ends the process by :func:`exit_without_teardown`.

Call the :mod:`nerf.cli` functions (``make_scene_main(argv)`` ...) from Python: they return
the exit status and leave the interpreter running.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import sys
import threading
from collections.abc import Callable
from typing import NoReturn

from nerf import cli


def exit_without_teardown(status: int) -> NoReturn:
    """``sys.exit(status)`` for a command that has finished, less Python's teardown.

    Does what an interpreter exit does before its teardown: stops the thread pools and waits for
    the threads that are not daemons (``threading._shutdown``), runs the ``atexit`` handlers
    (the worker pools', logging's, coverage's), flushes the standard streams and C's stdio
    buffers (output of native code); then ends the process at once. The teardown it skips
    frees, one by one, the ~220,000 objects that importing torch, trimesh and the rest creates:
    0.5-0.8 s at the end of every command on a 2-core machine, for memory the OS reclaims whole.
    Every file a command writes is closed (and renamed into place) before it returns.
    """
    threading._shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # None: no console (pythonw, a closed descriptor)
                stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing left to flush into
            pass
    _flush_c_stdio()
    os._exit(status)


def _flush_c_stdio() -> None:
    """``fflush(NULL)``: what C's ``exit`` would write of native code's buffered output."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library by that name (Windows)
        pass


def _command(main: Callable[[], int]) -> Callable[[], NoReturn]:
    def run() -> NoReturn:
        exit_without_teardown(main())

    run.__name__ = run.__qualname__ = main.__name__.removesuffix("_main")
    run.__wrapped__ = main
    run.__doc__ = f"The console script of :func:`{main.__name__}` (:func:`exit_without_teardown`)."
    return run


make_scene = _command(cli.make_scene_main)
train = _command(cli.train_main)
evaluate = _command(cli.eval_main)
bench = _command(cli.bench_main)
quickstart = _command(cli.quickstart_main)
export = _command(cli.export_main)
gallery = _command(cli.gallery_main)
