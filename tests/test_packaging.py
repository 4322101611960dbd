"""The package as users install it: the wheel carries the presets and the C source, and an
installed copy, run from an empty folder outside the checkout, finds its presets by name."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from conftest import REPO

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel . --no-deps`` of the checkout (no build isolation: setuptools is installed,
    and the build needs no download)."""
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(REPO),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
        ],
        check=True,
        capture_output=True,
        cwd=out,
    )
    (found,) = out.glob("nerf-*.whl")
    return found


def test_wheel_carries_every_preset_the_c_source_and_every_module(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for kind in ("train", "scenes"):
        presets = sorted(p.name for p in (REPO / "configs" / kind).glob("*.yaml"))
        assert presets, kind
        for name in presets:
            assert f"nerf/presets/{kind}/{name}" in names
    assert "nerf/fields/kernels/csrc/mlp_kernels.c" in names
    assert "nerf/bench/csrc/peaks.c" in names  # the benchmark's ceiling kernels
    assert "nerf/reference/csrc/volume_kernels.c" in names  # the renderer's volume walks
    assert "nerf/reference/csrc/surface_kernels.c" in names  # and its surface paths
    assert "nerf/reference/csrc/splitmix.h" in names  # their shared random numbers
    modules = {str(p.relative_to(REPO)) for p in (REPO / "nerf").rglob("*.py")}
    assert modules <= names, sorted(modules - names)


def test_pyproject_lists_every_package_folder():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    listed = set(
        tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    on_disk = {
        ".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "nerf").rglob("__init__.py")
    }
    assert on_disk | {"nerf.presets"} == listed


def test_an_installed_copy_runs_from_an_empty_folder(wheel, tmp_path, blob_dataset):
    """The wheel unpacked into a folder of its own (what ``pip install`` puts in site-packages)
    and run with ``python -S`` -- no .pth files, so the checkout's editable install cannot
    answer -- from an empty folder: presets by name, training, evaluation, the bench's help."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    script = f"""
import sys
import nerf
from nerf.cli import bench_main, eval_main, train_main
from nerf.resources import find_preset
assert nerf.__file__.startswith({str(site)!r}), nerf.__file__
assert find_preset("fast", "train").is_file() and find_preset("blob", "scenes").is_file()
status = train_main(["smoke", "--out", "run", "data.path={blob_dataset}", "train.max_steps=2",
                     "logging.progress_bar=false", "logging.val_views=0"])
assert status == 0, status
assert eval_main(["run", "--quiet", "--max-views", "1", "--video-frames", "0"]) == 0
try:
    bench_main(["--help"])
except SystemExit as exit:
    assert exit.code == 0
print("ok")
"""
    environment = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), sysconfig.get_paths()["purelib"]]),
    }
    result = subprocess.run(
        [sys.executable, "-S", "-c", script],
        cwd=work,
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("ok")
    assert (work / "run" / "metrics.json").is_file()
    assert not (REPO / "run").exists()
