"""The console scripts: each runs its ``nerf.cli`` entry point and exits without Python's
teardown, having done what an interpreter exit does before it: thread pools stopped, threads
joined, ``atexit`` handlers run, Python's and C's output buffers flushed."""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO

from nerf import cli, console

_PROGRAM = """
import atexit, concurrent.futures, ctypes, sys, threading, time
from pathlib import Path

out = Path(sys.argv[1])

class Teardown:
    def __del__(self):
        print("torn down", file=sys.stderr)

held = Teardown()  # a module global: freed by the interpreter's teardown, if it runs
atexit.register(lambda: (out / "atexit").write_text("ran"))

def late():
    time.sleep(0.3)
    (out / "thread").write_text("done")

threading.Thread(target=late).start()
pool = concurrent.futures.ThreadPoolExecutor(1)  # left open: the exit must stop it
pool.submit(time.sleep, 0.1)
print("buffered line", end="")  # a pipe: block-buffered, lost unless flushed
ctypes.CDLL(None).printf(b" and C's")  # C's stdio buffer, flushed by exit() alone
if sys.argv[2] == "fast":
    from nerf.console import exit_without_teardown
    exit_without_teardown(3)
sys.exit(3)
"""


def _run(tmp_path, mode: str) -> subprocess.CompletedProcess:
    (tmp_path / mode).mkdir()
    return subprocess.run(
        [sys.executable, "-c", _PROGRAM, str(tmp_path / mode), mode],
        capture_output=True,
        text=True,
        timeout=30,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )


def test_exit_without_teardown_keeps_what_an_exit_does_and_skips_the_teardown(tmp_path):
    fast, normal = _run(tmp_path, "fast"), _run(tmp_path, "normal")
    for mode, result in (("fast", fast), ("normal", normal)):
        assert result.returncode == 3, result.stderr
        # Both buffers flushed, in an order that depends on the interpreter's exit.
        assert result.stdout in ("buffered line and C's", " and C'sbuffered line")
        assert (tmp_path / mode / "atexit").read_text() == "ran"
        assert (tmp_path / mode / "thread").read_text() == "done"  # joined, not cut off
    # The control shows the teardown frees module globals; the fast exit does not run it.
    assert "torn down" in normal.stderr
    assert "torn down" not in fast.stderr


def test_every_console_script_runs_its_cli_entry_point():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert len(scripts) == 7
    for name, target in scripts.items():
        module, _, attribute = target.partition(":")
        assert module == "nerf.console", name
        command = getattr(console, attribute)
        assert command.__name__ == name.removeprefix("nerf-").replace("-", "_"), name
        assert command.__wrapped__ is getattr(cli, f"{command.__name__}_main"), name


def test_a_console_script_keeps_the_exit_status_and_the_one_line_error(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "make_scene.py"),
            "no-such-scene",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.startswith("nerf-make-scene: error: no-such-scene: ")
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
