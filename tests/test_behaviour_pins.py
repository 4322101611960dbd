"""Behaviour pinned across refactorings: training and rendering give the values recorded before
the restructuring of the package ("The house in one step").

``tests/data/behaviour_pins.json`` holds fingerprints taken at the commit before the move: for
every parameter tensor after a fixed number of steps at a fixed seed, and for every rendered
image, the sum, the sum of squares and four projections onto fixed Gaussian vectors (seed 1234).
Equal fingerprints mean equal tensors up to rounding; a behaviour change (a different sampler
draw, a learning rate, a missed pre-crop, a changed scene) moves the projections by the order of
the tensor's norm.

The ``solids`` scene's three PNGs were recorded again when the compiled surface wavefront
(issue 17) gave its paths their own random streams: the estimator is the same, the draws are
not. ``tests/test_reference_equivalence.py`` z-tests each preset's first view against a render
by the implementation before the first speed work, and ``tests/test_reference_native_surfaces.py``
the compiled wavefront against the PyTorch loop.

Tolerances: the projections may differ by ``5e-3 |x|`` for trained parameters -- two runs of the
same config that differ only in float32 rounding (native kernels on and off) differ by up to
``1.2e-3 |x|`` after 30 steps on this suite's smoke config, since training amplifies rounding --
and by ``1e-3 |x|`` for renders of trained models; deterministic scene renders must agree to
``1e-6 |x|``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from conftest import REPO

from nerf.config import load_config
from nerf.data import load_split
from nerf.io import read_image
from nerf.render.image import render_image
from nerf.scene import make_dataset
from nerf.train.loop import train

PINS = json.loads((Path(__file__).parent / "data" / "behaviour_pins.json").read_text())

pytestmark = pytest.mark.usefixtures("one_thread")


def fingerprint(tensor: torch.Tensor) -> dict:
    """Sum, sum of squares and four fixed random projections of ``tensor`` (float64)."""
    x = tensor.detach().double().reshape(-1)
    generator = torch.Generator().manual_seed(1234)
    directions = torch.randn(4, x.numel(), generator=generator, dtype=torch.float64)
    return {
        "n": x.numel(),
        "sum": float(x.sum()),
        "sumsq": float((x * x).sum()),
        "proj": [float(v) for v in directions @ x],
    }


def drift(recorded: dict, measured: dict) -> float:
    """The largest projection difference relative to the recorded tensor's norm."""
    assert recorded["n"] == measured["n"]
    norm = math.sqrt(recorded["sumsq"]) + 1e-30
    return max(abs(a - b) for a, b in zip(recorded["proj"], measured["proj"], strict=True)) / norm


TRAINING = {
    "smoke": ("smoke", ["train.max_steps=30"]),
    # A grid field marched through a carved occupancy grid, two upsamplings and two updates.
    "fast": (
        "fast",
        [
            "train.max_seconds=null",
            "train.max_steps=12",
            "sampling.rays_per_batch=512",
            "field.grid.resolution=48",
            "field.grid.initial_resolution=24",
            "field.grid.upsample_progress=[0.3,0.6]",
            "occupancy.grid.resolution=32",
            "occupancy.grid.first_update=4",
            "occupancy.grid.update_every=4",
        ],
    ),
    # The CPU-sized coarse + fine MLPs through the fused float32 pass.
    "cpu_fp32": (
        "cpu",
        [
            "train.max_seconds=null",
            "train.max_steps=6",
            "train.bf16=false",
            "sampling.rays_per_batch=192",
        ],
    ),
}


@pytest.mark.parametrize("name", sorted(TRAINING))
def test_training_reaches_the_recorded_parameters_and_renders(name, blob_dataset, tmp_path):
    preset, overrides = TRAINING[name]
    config = load_config(
        preset,
        [
            f"data.path={blob_dataset}",
            "logging.progress_bar=false",
            "logging.val_views=0",
            *overrides,
        ],
    )
    result = train(config, tmp_path / "run", echo=lambda message: None)
    state, pins = result.state, PINS[name]
    assert state.step == pins["step"]
    measured = {}
    for role, field in (("coarse", state.coarse), ("fine", state.fine)):
        if field is not None:
            for key, value in field.state_dict().items():
                measured[f"{role}.{key}"] = fingerprint(value)
    assert sorted(measured) == sorted(pins["params"])
    worst = max(drift(pins["params"][key], measured[key]) for key in measured)
    assert worst < 5e-3, f"parameters drifted by {worst:.2e} of their norm"

    test = load_split(blob_dataset, "test")
    image = render_image(
        state.coarse,
        state.fine,
        test.rays(0),
        state.config.render,
        background="white",
        chunk=4096,
        occupancy=state.occupancy,
        marching=state.config.occupancy,
    )
    for key in ("rgb", "depth", "opacity"):
        assert drift(pins["render"][key], fingerprint(image[key])) < 1e-3, key


SCENES = {
    "scene_tiny": ("tiny", {}),
    "scene_solids": (
        "solids",
        {"resolution": 12, "spp": 2, "views": {"train": 1, "val": 1, "test": 1}},
    ),
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scene_presets_render_the_recorded_pixels(name, tmp_path):
    preset, overrides = SCENES[name]
    root = make_dataset(
        REPO / "configs" / "scenes" / f"{preset}.yaml",
        tmp_path / "data",
        progress=False,
        **overrides,
    )
    pins = PINS[name]
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == pins["_files"]
    images = {k: v for k, v in pins.items() if not k.startswith("_")}
    assert images
    for key, recorded in images.items():
        assert drift(recorded, fingerprint(read_image(root / key))) < 1e-6, key
