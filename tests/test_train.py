"""Training: schedule, losses, the step, determinism, checkpoints and resume, the smoke run."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal

import pytest
import torch
from conftest import REPO, smoke_overrides

from nerf.config import ConfigError, config_from_dict, load_config
from nerf.data import RayBatch, load_dataset, sample_ray_batch
from nerf.errors import RunFolderError
from nerf.evaluate import evaluate_run
from nerf.losses import charbonnier, huber, mse, nerf_loss
from nerf.render.dense import RenderOutput
from nerf.train import (
    CHECKPOINT_NAME,
    create_state,
    learning_rate,
    load_checkpoint,
    run_progress,
    save_checkpoint,
    train,
    train_step,
)

pytestmark = pytest.mark.usefixtures("one_thread")

SMOKE = REPO / "configs" / "train" / "smoke.yaml"


def _quiet(message: str) -> None:
    pass


def _smoke(data, *extra):
    return load_config(SMOKE, smoke_overrides(data, *extra))


def _params(state):
    return torch.cat([p.detach().flatten() for p in state.parameters()])


# --------------------------------------------------------------------------------------------
# Schedule and losses
# --------------------------------------------------------------------------------------------


def test_exponential_schedule_goes_from_lr_to_lr_final_geometrically():
    config = config_from_dict({"optimiser": {"lr": 1e-2}, "schedule": {"lr_final": 1e-4}})
    assert learning_rate(config, 0, 0.0) == pytest.approx(1e-2)
    assert learning_rate(config, 0, 0.5) == pytest.approx(1e-3)
    assert learning_rate(config, 0, 1.0) == pytest.approx(1e-4)
    warm = config_from_dict({"optimiser": {"lr": 1e-2}, "schedule": {"warmup_steps": 10}})
    assert learning_rate(warm, 4, 0.0) == pytest.approx(5e-3)
    constant = config_from_dict({"schedule": {"kind": "constant"}})
    assert learning_rate(constant, 0, 0.9) == constant.optimiser.lr


def test_progress_follows_whichever_budget_ends_first():
    steps = config_from_dict({"train": {"max_steps": 100}})
    assert run_progress(steps, 25, 1e6) == 0.25
    clock = config_from_dict({"train": {"max_steps": None, "max_seconds": 60}})
    assert run_progress(clock, 10**6, 15.0) == 0.25
    both = config_from_dict({"train": {"max_steps": 100, "max_seconds": 60}})
    assert run_progress(both, 50, 45.0) == 0.75 and run_progress(both, 90, 6.0) == 0.9
    assert run_progress(both, 200, 120.0) == 1.0


def test_losses_against_closed_forms():
    pred = torch.tensor([[0.0, 0.5, 1.0]])
    target = torch.tensor([[0.0, 0.0, 0.0]])
    assert mse(pred, target) == pytest.approx((0.25 + 1.0) / 3)
    # huber, delta 0.1: 0.1 * (|r| - 0.05)
    assert huber(pred, target) == pytest.approx((0.1 * 0.45 + 0.1 * 0.95) / 3)
    assert charbonnier(pred, target, eps=1e-3) == pytest.approx(
        (1e-3 + math.sqrt(0.25 + 1e-6) + math.sqrt(1 + 1e-6)) / 3
    )
    with pytest.raises(ValueError, match="differ"):
        mse(pred, target[:, :2])


def test_nerf_loss_sums_fine_and_weighted_coarse():
    def output(rgb):
        n = rgb.shape[0]
        return RenderOutput(
            rgb,
            torch.zeros(n),
            torch.zeros(n),
            torch.zeros(n, 1),
            torch.zeros(n, 2),
            torch.zeros(n, 3),
        )

    target = torch.zeros(4, 3)
    fine = output(torch.full((4, 3), 0.1, requires_grad=True))
    fine.coarse = output(torch.full((4, 3), 0.3, requires_grad=True))
    terms = nerf_loss(fine, target, coarse_weight=0.5)
    assert terms.total.item() == pytest.approx(0.01 + 0.5 * 0.09)
    assert terms.mse_fine.item() == pytest.approx(0.01)
    terms.total.backward()
    assert fine.rgb.grad is not None and fine.coarse.rgb.grad is not None


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def test_train_step_fits_a_fixed_batch(blob_dataset):
    config = _smoke(blob_dataset)
    state = create_state(config)
    images = load_dataset(blob_dataset).train
    batch = sample_ray_batch(images, 256, torch.Generator().manual_seed(0))
    losses = [float(train_step(state, batch, 5e-3).total) for _ in range(40)]
    assert state.step == 40
    assert losses[-1] < 0.2 * losses[0]


def test_random_background_is_shared_by_render_and_target(blob_dataset):
    """With a random background the loss only vanishes where the field matches the alpha."""
    config = _smoke(blob_dataset)
    assert config.render.background == "random"
    images = load_dataset(blob_dataset).train
    batch = sample_ray_batch(images, 128, torch.Generator().manual_seed(0))
    # A "perfect" render: the renderer's own background is what the target is composited over.
    background = torch.rand(128, 3, generator=torch.Generator().manual_seed(1))
    target = batch.target(background)
    assert torch.allclose(target, batch.rgb + (1 - batch.alpha[:, None]) * background)
    shifted = RayBatch(batch.rays, batch.rgb, batch.alpha).target(1 - background)
    transparent = batch.alpha < 0.5
    assert (shifted - target)[transparent].abs().mean() > 0.1


def test_bf16_step_agrees_with_float32(blob_dataset):
    images = load_dataset(blob_dataset).train
    batch = sample_ray_batch(images, 256, torch.Generator().manual_seed(0))
    losses = {}
    for bf16 in (False, True):
        state = create_state(
            _smoke(blob_dataset, f"train.bf16={str(bf16).lower()}", "render.background=white")
        )
        losses[bf16] = float(train_step(state, batch, 1e-3).total)
    assert math.isfinite(losses[True])
    assert losses[True] == pytest.approx(losses[False], rel=0.05)


# --------------------------------------------------------------------------------------------
# Runs: folder contents, determinism, checkpoints, resume
# --------------------------------------------------------------------------------------------


def test_same_seed_gives_bitwise_identical_parameters(blob_dataset, tmp_path):
    results = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        config = _smoke(blob_dataset, "train.max_steps=12", "logging.val_views=0", f"seed={seed}")
        results.append(train(config, tmp_path / name, echo=_quiet))
    a, b, c = (_params(r.state) for r in results)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_resume_after_ctrl_c_equals_an_uninterrupted_run(blob_dataset, tmp_path):
    n = 16
    config = _smoke(
        blob_dataset,
        f"train.max_steps={n}",
        "logging.val_views=0",
        "logging.checkpoint_every_steps=5",
    )
    straight = train(config, tmp_path / "straight", echo=_quiet)

    def interrupt(state, terms):
        if state.step == n // 2:
            os.kill(os.getpid(), signal.SIGINT)  # handled: stop after this step

    run_dir = tmp_path / "interrupted"
    first = train(config, run_dir, on_step=interrupt, echo=_quiet)
    assert first.status == "interrupted" and first.step == n // 2
    assert load_checkpoint(run_dir / CHECKPOINT_NAME)["step"] == n // 2
    assert json.loads((run_dir / "run.json").read_text())["status"] == "interrupted"

    resumed = train(load_config(run_dir / "config.yaml"), run_dir, resume=True, echo=_quiet)
    assert resumed.status == "finished" and resumed.step == n
    assert torch.equal(_params(resumed.state), _params(straight.state))
    exp_avg = [s["exp_avg"] for s in resumed.state.optimizer.state_dict()["state"].values()]
    exp_avg_straight = [
        s["exp_avg"] for s in straight.state.optimizer.state_dict()["state"].values()
    ]
    assert all(torch.equal(x, y) for x, y in zip(exp_avg, exp_avg_straight, strict=True))
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").open()]
    assert steps == sorted(steps) and steps[-1] == n  # no duplicated steps after the resume


def test_an_existing_run_is_not_overwritten_and_resume_needs_a_checkpoint(blob_dataset, tmp_path):
    config = _smoke(blob_dataset, "train.max_steps=2", "logging.val_views=0")
    train(config, tmp_path / "run", echo=_quiet)
    before = {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()}
    with pytest.raises(RunFolderError, match="already holds a run; pass --resume"):
        train(config, tmp_path / "run", echo=_quiet)
    with pytest.raises(RunFolderError, match="nothing to resume"):
        train(config, tmp_path / "other", resume=True, echo=_quiet)
    after = {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()}
    assert after == before
    assert not (tmp_path / "other").exists()


def test_checkpoint_writes_are_atomic(blob_dataset, tmp_path, monkeypatch):
    state = create_state(_smoke(blob_dataset))
    path = tmp_path / CHECKPOINT_NAME
    save_checkpoint(state, path)
    good = path.read_bytes()
    state.step = 99

    def broken_save(obj, handle):  # the checkpoint's bytes go through a file object
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(state, path)
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == [CHECKPOINT_NAME]
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(RunFolderError, match="corrupt checkpoint"):
        load_checkpoint(path)


def test_run_folder_records_config_seed_versions_and_metrics(smoke_run):
    result, run_dir = smoke_run
    assert result.status == "finished"
    config = load_config(run_dir / "config.yaml")
    assert config == result.state.config
    info = json.loads((run_dir / "run.json").read_text())
    assert info["seed"] == config.seed and info["step"] == config.train.max_steps
    env = info["environment"]
    for key in ("torch", "python", "nerf", "cpu", "torch_threads", "deterministic_algorithms"):
        assert env[key] not in (None, "")
    assert env["torch_threads"] == config.train.threads == 1
    assert env["deterministic_algorithms"] is config.train.deterministic
    assert info["rays_per_second"] > 0
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").open()]
    train_rows = [r for r in records if r["kind"] == "train"]
    assert train_rows[-1]["step"] == config.train.max_steps
    assert train_rows[-1]["lr"] == pytest.approx(config.schedule.lr_final, rel=0.05)
    assert any(r["kind"] == "val" for r in records)
    assert (run_dir / "curves.png").stat().st_size > 1000
    assert sorted(p.name for p in (run_dir / "val").iterdir())  # validation images saved
    checkpoint = load_checkpoint(run_dir / CHECKPOINT_NAME)
    assert set(checkpoint) >= {"coarse", "fine", "optimizer", "generator", "torch_rng", "step"}


def test_smoke_training_beats_the_best_constant_colour(smoke_run):
    """Real learning: test PSNR well above the best one-colour-per-view prediction."""
    _, run_dir = smoke_run
    report = evaluate_run(run_dir, progress=False, video_frames=0)
    baseline = report["baseline_constant_colour_psnr"]
    assert report["mean"]["psnr"] > baseline + 10.0, (report["mean"], baseline)
    assert report["mean"]["ssim"] > 0.8


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is not None, reason="installed")
def test_tensorboard_without_the_package_is_a_config_error(blob_dataset, tmp_path):
    config = _smoke(blob_dataset, "logging.tensorboard=true")
    with pytest.raises(ConfigError, match="needs the tensorboard package"):
        train(config, tmp_path / "run", echo=_quiet)
    assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def tiny_preset(tmp_path_factory):
    """The real CI scene preset (``configs/scenes/tiny.yaml``), written in the nerfstudio layout:
    the Blender layout of the same dataset loads the same rays and pixels
    (``tests/test_layouts.py``), and the blob fixture trains through the Blender one."""
    from nerf.scene import make_dataset

    preset = REPO / "configs" / "scenes" / "tiny.yaml"
    out = tmp_path_factory.mktemp("tiny") / "tiny"
    return make_dataset(preset, out, progress=False, layout="nerfstudio")


def test_smoke_training_on_the_tiny_preset(tiny_preset, tmp_path):
    """CI smoke training on the procedural tiny scene (one nerfstudio transforms.json): real
    learning within a bounded run, and the run records the layout and its split rule."""
    result = train(_smoke(tiny_preset), tmp_path / "run", echo=_quiet)
    assert result.step == 150
    dataset = json.loads((tmp_path / "run" / "run.json").read_text())["dataset"]
    assert dataset["layout"] == "nerfstudio" and dataset["notes"]["split"] == "train_filenames"
    report = evaluate_run(tmp_path / "run", progress=False, video_frames=0)
    baseline = report["baseline_constant_colour_psnr"]
    assert report["mean"]["psnr"] > baseline + 8.0, (report["mean"], baseline)
