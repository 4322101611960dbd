"""The command-line contract: exit codes, one-line errors, untouched run folders, Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import REPO

from nerf.cli import eval_main, quickstart_main, train_main
from nerf.io import write_image

pytestmark = pytest.mark.usefixtures("one_thread")

SMOKE = str(REPO / "configs" / "train" / "smoke.yaml")


def _snapshot(folder):
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def existing_run(tmp_path_factory, blob_dataset):
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    status = train_main(
        [
            SMOKE,
            "--out",
            str(run_dir),
            f"data.path={blob_dataset}",
            "logging.progress_bar=false",
            "train.max_steps=3",
            "logging.val_views=0",
        ]
    )
    assert status == 0
    return run_dir


def _break_missing_folder(data, tmp_path):
    return [
        f"data.path={tmp_path / 'no_such_scene'}"
    ], "no_such_scene: dataset folder does not exist"


def _break_missing_image(data, tmp_path):
    (data / "train" / "r_3.png").unlink()
    return [], "r_3.png"


def _break_corrupt_image(data, tmp_path):
    (data / "train" / "r_3.png").write_bytes(b"garbage")
    return [], "r_3.png"


def _break_json(data, tmp_path):
    (data / "transforms_train.json").write_text('{"frames": [')
    return [], "transforms_train.json: malformed JSON"


def _break_sizes(data, tmp_path):
    write_image(data / "train" / "r_7.png", torch.zeros(12, 12, 4))
    return [], "mixed sizes"


def _break_pose(data, tmp_path):
    path = data / "transforms_train.json"
    meta = json.loads(path.read_text())
    meta["frames"][1]["transform_matrix"][2] = meta["frames"][1]["transform_matrix"][0]
    path.write_text(json.dumps(meta))
    return [], "transforms_train.json: frame 1 (./train/r_1): transform_matrix is not invertible"


def _break_config_key(data, tmp_path):
    return ["optimiser.learning_rate=1"], "unknown key 'optimiser.learning_rate'"


def _break_config_type(data, tmp_path):
    return ["train.max_steps=ten"], "'train.max_steps' expects int or null"


@pytest.mark.parametrize(
    "breaker",
    [
        _break_missing_folder,
        _break_missing_image,
        _break_corrupt_image,
        _break_json,
        _break_sizes,
        _break_pose,
        _break_config_key,
        _break_config_type,
    ],
    ids=lambda f: f.__name__.removeprefix("_break_"),
)
def test_bad_input_exits_2_with_one_line_and_leaves_the_run_alone(
    breaker, blob_dataset, existing_run, tmp_path, capsys
):
    data = shutil.copytree(blob_dataset, tmp_path / "data")
    overrides, expected = breaker(data, tmp_path)
    before = _snapshot(existing_run)
    capsys.readouterr()
    status = train_main(
        [
            SMOKE,
            "--out",
            str(existing_run),
            "--resume",
            f"data.path={data}",
            "logging.progress_bar=false",
            *overrides,
        ]
    )
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("nerf-train: error: ") and err.count("\n") == 1, err
    assert expected in err and "Traceback" not in err
    assert _snapshot(existing_run) == before


def test_malformed_config_file(tmp_path, existing_run, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  max_steps: [1\n")
    status = train_main([str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert status == 2 and f"{bad}: malformed YAML at line" in err and err.count("\n") == 1
    assert train_main([str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml: no such config file" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_training_into_an_occupied_run_folder_is_refused(existing_run, blob_dataset, capsys):
    before = _snapshot(existing_run)
    status = train_main([SMOKE, "--out", str(existing_run), f"data.path={blob_dataset}"])
    assert status == 2 and "already holds a run" in capsys.readouterr().err
    assert _snapshot(existing_run) == before


def test_a_run_folder_resumes_from_its_own_config(existing_run, capsys):
    """``nerf-train RUN --resume train.max_steps=5`` continues the 3-step run to 5 steps."""
    status = train_main([str(existing_run), "--resume", "train.max_steps=5"])
    assert status == 0
    info = json.loads((existing_run / "run.json").read_text())
    assert info["started_at_step"] == 3 and info["step"] == 5
    assert "changed config: train.max_steps" in capsys.readouterr().err


def test_eval_writes_metrics_json_and_rejects_bad_folders(existing_run, tmp_path, capsys):
    assert eval_main([str(existing_run), "--quiet", "--video-frames", "0"]) == 0
    out = capsys.readouterr().out
    report = json.loads((existing_run / "metrics.json").read_text())
    assert f"PSNR {report['mean']['psnr']:.2f} dB" in out and "metrics.json" in out
    assert eval_main([str(existing_run), "--split", "val", "--quiet", "--video-frames", "0"]) == 0
    assert json.loads((existing_run / "metrics_val.json").read_text())["split"] == "val"
    assert eval_main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert "nerf-eval: error:" in err and "run folder does not exist" in err
    assert eval_main([str(existing_run), "--split", "nosuch", "--quiet"]) == 2
    assert "transforms_nosuch.json: no such file" in capsys.readouterr().err


def test_quickstart_runs_end_to_end_on_an_existing_dataset(blob_dataset, tmp_path, capsys):
    out = tmp_path / "qs"
    status = quickstart_main(
        [
            "--data",
            str(blob_dataset),
            "--out",
            str(out),
            "--minutes",
            "0.1",
            "logging.progress_bar=false",
            "eval.video_frames=2",
            "field.mlp.width=32",
            "train.threads=1",
        ]
    )
    assert status == 0
    stdout = capsys.readouterr().out
    report = json.loads((out / "metrics.json").read_text())
    assert f"PSNR {report['mean']['psnr']:.2f} dB" in stdout and str(out) in stdout
    info = json.loads((out / "run.json").read_text())
    assert 4.0 <= info["elapsed_seconds"] < 12.0  # the budget ended training


def test_console_script_ctrl_c_saves_a_checkpoint(blob_dataset, tmp_path):
    """A real process: SIGINT mid-run gives exit 130 and a resumable checkpoint."""
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(
        [
            sys.executable,
            str(REPO / "scripts" / "train.py"),
            SMOKE,
            "--out",
            str(run_dir),
            f"data.path={blob_dataset}",
            "logging.progress_bar=false",
            "train.max_steps=100000",
            "logging.every_steps=1",
            "logging.val_views=0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.time() + 120
    metrics = run_dir / "metrics.jsonl"
    while time.time() < deadline and not (
        metrics.exists() and metrics.read_text().count("\n") >= 3
    ):
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert "Traceback" not in err and "--resume" in err
    from nerf.train import load_checkpoint

    step = load_checkpoint(run_dir / "checkpoint.pt")["step"]
    assert step >= 3
    assert json.loads((run_dir / "run.json").read_text())["status"] == "interrupted"
