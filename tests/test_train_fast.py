"""The fast path in the trainer: a grid field trained through the occupancy grid."""

from __future__ import annotations

import os
import signal

import pytest
import torch
from conftest import REPO, smoke_overrides

from nerf.config import load_config
from nerf.train import train

pytestmark = pytest.mark.usefixtures("one_thread")

FAST = REPO / "configs" / "train" / "fast.yaml"
SMALL = (
    "field.grid.resolution=32",
    "field.grid.initial_resolution=16",
    "field.grid.upsample_steps=[12]",
    "occupancy.grid.resolution=32",
    "occupancy.grid.n_steps=128",
    "occupancy.grid.warmup_steps=8",
    "occupancy.grid.update_every=4",
    "sampling.rays_per_batch=1024",
    "train.max_seconds=null",
    "logging.val_views=0",
    "logging.progress_bar=false",
)


def _fast(data, *extra):
    return load_config(FAST, smoke_overrides(data, *SMALL, *extra))


def _params(state):
    return torch.cat([p.detach().flatten() for p in state.parameters()])


def test_fast_resume_across_an_upsampling_equals_an_uninterrupted_run(blob_dataset, tmp_path):
    """The grid grows at step 12: the interrupted run resumes at step 8 with the small grids, the
    other at 16 with the grown ones; both must match the straight run bit for bit."""
    n = 20
    config = _fast(blob_dataset, f"train.max_steps={n}", "logging.checkpoint_every_steps=4")
    straight = train(config, tmp_path / "straight", echo=lambda m: None)
    for stop_at in (8, 16):

        def interrupt(state, terms, stop_at=stop_at):
            if state.step == stop_at:
                os.kill(os.getpid(), signal.SIGINT)

        run_dir = tmp_path / f"stop{stop_at}"
        first = train(config, run_dir, on_step=interrupt, echo=lambda m: None)
        assert first.status == "interrupted" and first.step == stop_at
        resumed = train(
            load_config(run_dir / "config.yaml"), run_dir, resume=True, echo=lambda m: None
        )
        assert resumed.step == n
        assert torch.equal(_params(resumed.state), _params(straight.state))
        for key, value in straight.state.occupancy.state_dict().items():
            assert torch.equal(resumed.state.occupancy.state_dict()[key], value), key


def test_fast_config_learns_the_blob_through_the_carved_grid(blob_dataset, tmp_path):
    """Real learning on the fast path: the grid field through the occupancy grid, deferred
    colour, row-sparse Adam -- 150 steps reach far above a constant colour (measured: 37.5 dB
    against 13.4 dB). The blob's Gaussian tails leave no pixel transparent, so the masks carve
    nothing here (carving itself: tests/test_occupancy.py)."""
    from nerf.evaluate import evaluate_run

    config = _fast(
        blob_dataset,
        "train.max_steps=150",
        "field.grid.upsample_steps=[40]",
        "field.grid.upsample_progress=null",
    )
    result = train(config, tmp_path / "run", echo=lambda m: None)
    assert result.step == 150 and result.state.occupancy.occupied_fraction < 1.0
    report = evaluate_run(tmp_path / "run", progress=False, video_frames=0)
    baseline = report["baseline_constant_colour_psnr"]
    assert report["mean"]["psnr"] > baseline + 15.0, (report["mean"], baseline)
    assert report["mean"]["ssim"] > 0.9
