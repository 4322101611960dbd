"""Reliability: every bad value a one-line error, non-finite training caught, run folders locked
and restartable, outputs never half-written (exit statuses: 0 ok, 2 bad input, 3 diverged or an
I/O failure mid-run)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
import typing
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO

from nerf.cli import eval_main, train_main
from nerf.config import Config
from nerf.io import write_image

pytestmark = pytest.mark.usefixtures("one_thread")

SMOKE = str(REPO / "configs" / "train" / "smoke.yaml")
QUIET = ["logging.progress_bar=false", "eval.video_frames=0"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _train(capsys, data, out, *overrides, resume=False):
    capsys.readouterr()
    argv = [SMOKE, "--out", str(out), f"data.path={data}", *QUIET, *overrides]
    status = train_main(argv + (["--resume"] if resume else []))
    return status, capsys.readouterr().err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, blob_dataset):
    run_dir = tmp_path_factory.mktemp("reliability") / "run"
    argv = [SMOKE, "--out", str(run_dir), f"data.path={blob_dataset}", *QUIET]
    assert train_main([*argv, "train.max_steps=4", "logging.val_views=0"]) == 0
    return run_dir


# ---- every numeric config value ------------------------------------------------------------


def _numeric_keys(cls=Config, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _numeric_keys(tp, prefix + f.name + ".")
        elif bool not in (typing.get_args(tp) or (tp,)) and {int, float} & set(
            typing.get_args(tp) or (tp,)
        ):
            yield prefix + f.name


NUMERIC_KEYS = list(_numeric_keys())
SWEEP_VALUES = ["nan", ".inf", "-.inf", "-1", "0", "1000000000000"]


def test_the_sweep_covers_the_config():
    assert len(NUMERIC_KEYS) > 50
    assert {"seed", "optimiser.eps", "render.n_coarse", "field.grid.resolution"} <= set(
        NUMERIC_KEYS
    )


def test_every_numeric_value_is_accepted_or_refused_naming_the_key():
    """nan, inf, -inf, -1, 0 and 10^12 for each numeric key, checked as ``nerf-train`` checks a
    config before it reads the dataset: accepted, or one ConfigError line naming the key."""
    from nerf.config import load_config
    from nerf.errors import ConfigError
    from nerf.train.budget import check_training_memory

    accepted = 0
    for key in NUMERIC_KEYS:
        for value in SWEEP_VALUES:
            try:
                check_training_memory(load_config(SMOKE, [f"{key}={value}"]))
                accepted += 1
            except ConfigError as error:
                message = str(error)
                assert "\n" not in message and key in message, (key, value, message)
    assert 0 < accepted < len(NUMERIC_KEYS) * len(SWEEP_VALUES)


def _sweep(key, value, data, finished_run, tmp_path, capsys) -> int:
    """A short run with ``key=value`` trains (exit 0; 3 if it diverges) or is refused with one
    ``error:`` line naming the key -- and then an existing run folder given the same value with
    --resume is left byte for byte as it was."""
    limits = ["train.max_steps=2", "logging.val_views=1"]
    if key == "train.max_steps":
        limits = ["train.max_seconds=2"]
    before = _snapshot(finished_run)
    out = tmp_path / f"run{value}"
    status, err = _train(capsys, data, out, *limits, f"{key}={value}")
    lines = err.strip().splitlines()
    assert "Traceback" not in err, (key, value, err)
    if status == 2:
        assert len(lines) == 1 and lines[0].startswith("nerf-train: error: "), err
        assert key in lines[0], (key, value, err)
        assert not out.exists(), "a refused run left a folder behind"
        status, err = _train(capsys, data, finished_run, f"{key}={value}", resume=True)
        assert status == 2 and err.count("\n") == 1, (key, value, err)
        assert _snapshot(finished_run) == before, (key, value)
    else:
        assert status in (0, 3), (key, value, status, err)
    shutil.rmtree(out, ignore_errors=True)
    return status


ISSUE_CASES = [
    ("optimiser.lr", ".inf"),
    ("schedule.lr_final", ".inf"),
    ("render.far", ".inf"),
    ("render.background", "bogus"),
    ("sampling.rays_per_batch", "1000000000000"),
    ("render.n_coarse", "100000000"),
    ("optimiser.eps", "-1"),
    ("optimiser.weight_decay", "-1"),
    ("seed", "100000000000000000000000"),
    ("train.threads", "1000000000000"),
    ("field.mlp.depth", "1000000000000"),
]


@pytest.mark.parametrize(("key", "value"), ISSUE_CASES, ids=[f"{k}={v}" for k, v in ISSUE_CASES])
def test_values_that_used_to_crash_are_one_line(
    key, value, blob_dataset, finished_run, tmp_path, capsys
):
    assert _sweep(key, value, blob_dataset, finished_run, tmp_path, capsys) == 2


@pytest.mark.slow
@pytest.mark.parametrize("key", NUMERIC_KEYS)
def test_every_numeric_value_runs_or_is_one_line_naming_the_key(
    key, blob_dataset, finished_run, tmp_path, capsys
):
    """The whole sweep through ``nerf-train`` itself, training where a value is accepted."""
    statuses = [_sweep(key, v, blob_dataset, finished_run, tmp_path, capsys) for v in SWEEP_VALUES]
    assert set(statuses) <= {0, 2, 3}


# ---- files that are accepted silently although wrong ---------------------------------------


def _break_nan_pixel(data):
    path = data / "train" / "r_2.png"
    path.unlink()
    image = torch.rand(24, 24, 4)
    image[5, 7, 1] = float("nan")
    write_image(data / "train" / "r_2.exr", image)
    return [], "r_2.exr: 1 pixels are NaN or inf (the first at row 5, column 7)"


def _break_dangling_link(data):
    path = data / "train" / "r_1.png"
    write_image(data / "train" / "r_1.exr", torch.rand(24, 24, 4))
    path.unlink()
    path.symlink_to(data / "nowhere.png")
    return [], "r_1.png: a symbolic link to"


def _break_mixed_channels(data):
    write_image(data / "train" / "r_4.png", torch.rand(24, 24, 3))
    return [], "images of mixed channels"


def _break_downscale(data):
    return ["data.downscale=1000"], "at least 8 pixels a side are needed"


def _break_duplicate_key(data):
    config = data / "dup.yaml"
    config.write_text("optimiser:\n  lr: 1.0e-3\n  eps: 1.0e-7\n  lr: 2.0e-3\n")
    return config, "key 'lr' appears twice in one mapping (first at line 2)"


def _break_empty_file(data):
    config = data / "empty.yaml"
    config.write_text("# nothing here yet\n\n")
    return config, "empty.yaml: the config file is empty"


@pytest.mark.parametrize(
    "breaker",
    [
        _break_nan_pixel,
        _break_dangling_link,
        _break_mixed_channels,
        _break_downscale,
        _break_duplicate_key,
        _break_empty_file,
    ],
    ids=lambda f: f.__name__.removeprefix("_break_"),
)
def test_wrong_inputs_are_refused_before_anything_is_written(
    breaker, blob_dataset, tmp_path, capsys
):
    data = shutil.copytree(blob_dataset, tmp_path / "data")
    broken, expected = breaker(data)
    out = tmp_path / "run"
    capsys.readouterr()
    if isinstance(broken, Path):  # a config file
        status = train_main([str(broken), "--out", str(out), f"data.path={data}"])
    else:
        status = train_main([SMOKE, "--out", str(out), f"data.path={data}", *QUIET, *broken])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and expected in err, err
    assert not out.exists()


def test_an_output_path_that_cannot_be_a_folder_is_one_line(blob_dataset, tmp_path, capsys):
    file = tmp_path / "a-file"
    file.write_text("not a folder")
    for out, expected in ((file, "exists and is not a folder"), (file / "run", "is a file")):
        status, err = _train(capsys, blob_dataset, out, "train.max_steps=1")
        assert status == 2 and err.count("\n") == 1 and expected in err, err
    assert file.read_text() == "not a folder"


def test_nerf_eval_checks_its_arguments_before_touching_the_run(finished_run, capsys):
    before = _snapshot(finished_run)
    for argv in (["--max-views", "-1"], ["--video-frames", "-5"], ["--video-frames", "99999"]):
        capsys.readouterr()
        status = eval_main([str(finished_run), *argv, "--quiet"])
        err = capsys.readouterr().err
        assert status == 2 and err.count("\n") == 1 and argv[0] in err, err
        assert _snapshot(finished_run) == before
    assert not (finished_run / "eval").exists()


def test_eval_output_folder_is_replaced_whole(finished_run, tmp_path, capsys):
    """A second evaluation replaces ``eval/test`` as a whole (no stale files of the first), and
    no temporary folder is left beside it."""
    run = shutil.copytree(finished_run, tmp_path / "run")
    assert eval_main([str(run), "--quiet", "--video-frames", "0"]) == 0
    stale = run / "eval" / "test" / "stale.txt"
    stale.write_text("from an older evaluation")
    assert eval_main([str(run), "--quiet", "--video-frames", "0", "--max-views", "1"]) == 0
    assert not stale.exists()
    assert sorted(p.name for p in (run / "eval").iterdir()) == ["test"]
    report = json.loads((run / "metrics.json").read_text())
    assert report["n_views"] == 1 and (run / report["files"]["grid"]).is_file()


# ---- run folder life cycle ------------------------------------------------------------------


def test_a_run_stopped_before_its_first_checkpoint_can_be_rerun_or_resumed(
    blob_dataset, tmp_path, capsys
):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.yaml").write_text("seed: 0\n")  # what a run killed while loading leaves
    (out / "metrics.jsonl").write_text('{"kind": "train", "step": 99}\n')
    status, err = _train(capsys, blob_dataset, out, "train.max_steps=3", "logging.val_views=0")
    assert status == 0 and "stopped before its first checkpoint" in err, err
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert 99 not in steps
    (out / "checkpoint.pt").unlink()
    status, err = _train(
        capsys, blob_dataset, out, "train.max_steps=3", "logging.val_views=0", resume=True
    )
    assert status == 0 and "starting it again" in err, err
    assert (out / "checkpoint.pt").is_file()


def test_stale_temporaries_of_killed_writers_are_removed(finished_run, tmp_path, capsys):
    run = shutil.copytree(finished_run, tmp_path / "run")
    stale = [run / ".checkpoint.0123456789ab.tmp.pt", run / ".run.abcdefabcdef.tmp.json"]
    for path in stale:
        path.write_bytes(b"")
    keep = run / ".notes.txt"
    keep.write_text("mine")
    status, _ = _train(capsys, tmp_path / "missing", run, resume=True)
    assert status == 2  # a command refused for a missing dataset...
    assert all(p.exists() for p in stale)  # ...touches nothing
    assert train_main([str(run), "--resume", *QUIET]) == 0  # the run's own dataset
    assert not any(p.exists() for p in stale) and keep.read_text() == "mine"


def _train_process(data: Path, out: Path, *overrides: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from nerf.cli import train_main; sys.exit(train_main(sys.argv[1:]))",
            SMOKE,
            "--out",
            str(out),
            f"data.path={data}",
            *QUIET,
            *overrides,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def test_two_trainings_in_one_folder_one_runs_the_other_is_refused(blob_dataset, tmp_path):
    out = tmp_path / "run"
    first = _train_process(blob_dataset, out, "train.max_steps=100000", "train.max_seconds=30")
    deadline = time.monotonic() + 60
    while not (out / "run.json").exists():  # the first one holds the lock and trains
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.05)
    for resume in ([], ["--resume"]):
        started = time.monotonic()
        second = _train_process(blob_dataset, out, "train.max_steps=10", *resume)
        _, err = second.communicate(timeout=60)
        assert second.returncode == 2 and "in use by another nerf-train" in err, err
        assert err.count("\n") == 1
        assert first.poll() is None, "the refused one must not stop the first"
        assert time.monotonic() - started < 30
    first.send_signal(2)  # Ctrl-C: checkpoint and exit 130
    first.communicate(timeout=60)
    assert first.returncode == 130
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps), "two writers interleaved metrics.jsonl"


# ---- non-finite training --------------------------------------------------------------------


def _poison_gradients(monkeypatch, steps: set[int]) -> None:
    """NaN gradients at the given steps (1-based): a hook on every parameter of the fields."""
    import nerf.train.ranks as ranks

    create = ranks.create_state

    def create_poisoned(config, images=None):
        state = create(config, images)

        def hook(grad):
            return grad * float("nan") if state.step + 1 in steps else grad

        for param in state.parameters():
            param.register_hook(hook)
        return state

    monkeypatch.setattr(ranks, "create_state", create_poisoned)


def test_a_nan_gradient_is_skipped_and_counted(blob_dataset, tmp_path, capsys, monkeypatch):
    _poison_gradients(monkeypatch, {3, 5})
    out = tmp_path / "run"
    status, err = _train(capsys, blob_dataset, out, "train.max_steps=8", "logging.val_views=0")
    assert status == 0, err
    assert "step 3: non-finite loss or gradient, step skipped" in err
    info = json.loads((out / "run.json").read_text())
    assert info["skipped_steps"] == 2 and info["status"] == "finished"
    from nerf.train.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(out / "checkpoint.pt")
    assert checkpoint["skipped_steps"] == 2
    assert all(bool(v.isfinite().all()) for v in checkpoint["fine"].values())


def test_consecutive_nan_steps_stop_the_run_with_exit_3_and_keep_the_checkpoint(
    blob_dataset, tmp_path, capsys, monkeypatch
):
    out = tmp_path / "run"
    overrides = ["logging.val_views=0", "logging.checkpoint_every_steps=4", "train.max_bad_steps=3"]
    _poison_gradients(monkeypatch, set(range(6, 100)))
    status, err = _train(capsys, blob_dataset, out, "train.max_steps=40", *overrides)
    assert status == 3, err
    assert "training diverged at step 8" in err and "Traceback" not in err
    from nerf.train.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(out / "checkpoint.pt")
    assert checkpoint["step"] == 4  # the last one before the NaNs; never overwritten
    assert json.loads((out / "run.json").read_text())["status"] == "diverged"
    monkeypatch.undo()
    status, err = _train(capsys, blob_dataset, out, "train.max_steps=6", *overrides, resume=True)
    assert status == 0, err  # the kept checkpoint resumes


def test_a_model_that_does_not_learn_is_warned_about(blob_dataset, smoke_run, tmp_path, capsys):
    """lr = 1000 kills the network at once: it renders the empty scene, which the warning's
    floor (the better of the best constant colour and the empty scene) catches; the smoke run
    (a model that learns) is not warned about."""
    out = tmp_path / "run"
    overrides = ["train.max_steps=80", "logging.every_steps=5", "logging.val_views=0"]
    status, err = _train(capsys, blob_dataset, out, *overrides, "optimiser.lr=1e3")
    assert status == 0 and "warning: not learning: after 25% of the budget" in err, err
    info = json.loads((out / "run.json").read_text())
    assert len(info["warnings"]) == 1 and "optimiser.lr=1000" in info["warnings"][0]
    _, smoke_dir = smoke_run
    assert json.loads((smoke_dir / "run.json").read_text())["warnings"] == []


def test_eval_of_a_nan_checkpoint_is_one_line(finished_run, tmp_path, capsys):
    run = shutil.copytree(finished_run, tmp_path / "run")
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    for value in checkpoint["coarse"].values():
        value.fill_(float("nan"))
    torch.save(checkpoint, run / "checkpoint.pt")
    capsys.readouterr()
    assert eval_main([str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "parameters are not finite" in err, err


def test_a_corrupt_checkpoint_gets_no_bad_advice(finished_run, tmp_path, capsys):
    run = shutil.copytree(finished_run, tmp_path / "run")
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    assert eval_main([str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "corrupt checkpoint" in err
    assert "weights_only" not in err and "internal" not in err, err


def test_a_truncated_png_prints_our_line_only(tmp_path):
    path = tmp_path / "r.png"
    write_image(path, torch.rand(16, 16, 3))
    path.write_bytes(path.read_bytes()[:200])
    result = subprocess.run(
        [sys.executable, "-c", f"from nerf.io import read_image; read_image({str(path)!r})"],
        capture_output=True,
        text=True,
    )
    assert "cannot read image" in result.stderr and "libpng error" not in result.stderr


# ---- the disk ------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MiB tmpfs (root and mount permission needed; skipped otherwise)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True
    )
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_a_full_disk_mid_run_exits_3_in_one_line_and_keeps_the_checkpoint(
    blob_dataset, finished_run, small_disk, capsys
):
    """The disk is filled to leave room for 1.5 checkpoints (of the same config, measured on
    ``finished_run``): the first fits, the second needs room for the old and the new one, so
    the disk fills part-way through the run."""
    out = small_disk / "run"
    overrides = ["logging.val_views=0", "logging.checkpoint_every_steps=2", "train.max_steps=12"]
    checkpoint_bytes = (finished_run / "checkpoint.pt").stat().st_size
    disk = os.statvfs(small_disk)
    filler = small_disk / "filler"
    filler.write_bytes(b"\1" * (disk.f_bavail * disk.f_frsize - int(1.5 * checkpoint_bytes)))
    status, err = _train(capsys, blob_dataset, out, *overrides)
    assert status == 3, err
    assert err.count("\n") == 1 and "No space left on device" in err, err
    assert "the last checkpoint is intact" in err
    from nerf.train.checkpoint import load_checkpoint

    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "a temporary was left"
    filler.unlink()
    status, err = _train(capsys, blob_dataset, out, *overrides, resume=True)
    assert status == 0, err


# ---- SIGKILL while the checkpoint's bytes are being written --------------------------------


def test_sigkill_in_the_middle_of_a_checkpoint_write_resumes_bit_identical(blob_dataset, tmp_path):
    """A grid field with 48^3 tables has a ~35 MB checkpoint: the process is killed once its
    temporary has bytes in it but before the rename; the previous checkpoint loads and the
    resumed run ends with the parameters of an uninterrupted one."""
    overrides = [
        "field.kind=grid",
        "field.grid.resolution=48",
        "field.grid.initial_resolution=48",
        "field.grid.upsample_steps=[]",
        "train.max_steps=6",
        "logging.checkpoint_every_steps=2",
        "logging.val_views=0",
        "train.threads=1",
    ]
    reference = _train_process(blob_dataset, tmp_path / "reference", *overrides)
    assert reference.wait(timeout=300) == 0, reference.communicate()
    out = tmp_path / "killed"
    victim = _train_process(blob_dataset, out, *overrides)
    killed_at = None
    deadline = time.monotonic() + 300
    while victim.poll() is None and time.monotonic() < deadline:
        temps = [p for p in out.glob(".checkpoint.*.tmp.pt")] if out.exists() else []
        if temps and (out / "checkpoint.pt").exists():
            try:
                size = temps[0].stat().st_size
            except FileNotFoundError:
                continue
            if size > 0:
                victim.kill()
                killed_at = size
                break
    victim.wait(timeout=60)
    if killed_at is None:
        pytest.skip("the checkpoint write was never caught in the act (machine too busy?)")
    from nerf.train.checkpoint import load_checkpoint

    before = load_checkpoint(out / "checkpoint.pt")
    assert before["step"] in (2, 4)
    resumed = _train_process(blob_dataset, out, *overrides, "--resume")
    assert resumed.wait(timeout=300) == 0, resumed.communicate()
    assert not list(out.glob(".checkpoint.*.tmp.pt")), "the partial temporary stayed"
    a = load_checkpoint(tmp_path / "reference" / "checkpoint.pt")
    b = load_checkpoint(out / "checkpoint.pt")
    assert a["step"] == b["step"] == 6
    for key in a["coarse"]:
        assert torch.equal(a["coarse"][key], b["coarse"][key]), key
    np.testing.assert_array_equal(a["generator"].numpy(), b["generator"].numpy())
