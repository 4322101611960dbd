"""Several processes as one job (torch.distributed, gloo, launched by torchrun on localhost).

The contracts: per-ray random draws do not depend on how a batch is split; a dataset rendered
by 2 ranks is the one 1 process renders, pixel for pixel; 2 data-parallel ranks train the
parameters 1 process trains on the same global batch, up to the order of floating-point sums;
a Ctrl-C on one rank stops the job after one agreed step and a resume continues it exactly;
a failure on one rank ends the whole job with one message, in bounded time.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from conftest import REPO
from test_reference_speed import _files

from nerf import distributed
from nerf.config import load_config
from nerf.render.shards import RayShard, randint, uniform
from nerf.train.state import build_fields

DRIVER = Path(__file__).with_name("rank_driver.py")
TIMEOUT_S = 240


def torchrun(command: str, *args: str, mode: str = "plain", ranks: int = 2, cwd: Path):
    """Runs ``command`` as a ``ranks``-process torchrun job; returns the CompletedProcess."""
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    launcher += [f"--nproc-per-node={ranks}", str(DRIVER), command, mode, *args]
    env = {**os.environ, "NERF_DIST_TIMEOUT": "60", "PYTHONPATH": str(REPO)}
    return subprocess.run(
        launcher, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S
    )


def single(command: str, *args: str, cwd: Path):
    """The same command in one plain process."""
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK")}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run(
        [sys.executable, str(DRIVER), command, "plain", *args],
        cwd=cwd,
        env={**env, "RANK": "0"},
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


# ---- per-ray draws ---------------------------------------------------------------------------


@pytest.mark.parametrize("world_size", [1, 2, 3, 7])
def test_shards_tile_the_batch_and_draw_its_numbers(world_size):
    total = 1000
    shards = [
        RayShard.of_rank(torch.Generator().manual_seed(5), total, r, world_size)
        for r in range(world_size)
    ]
    assert shards[0].start == 0 and shards[-1].stop == total
    assert all(a.stop == b.start for a, b in itertools.pairwise(shards))
    assert max(s.n_rays for s in shards) - min(s.n_rays for s in shards) <= 1
    whole = torch.Generator().manual_seed(5)
    expected_u = torch.rand(total, 3, generator=whole)
    expected_i = torch.randint(50, (total,), generator=whole)
    got_u = torch.cat([uniform(s, s.n_rays, 3) for s in shards])
    got_i = torch.cat([randint(s, 50, s.n_rays) for s in shards])
    assert torch.equal(got_u, expected_u) and torch.equal(got_i, expected_i)
    # Every rank's generator advanced exactly as the one process's did.
    assert all(torch.equal(s.generator.get_state(), whole.get_state()) for s in shards)
    with pytest.raises(ValueError, match="per-ray draw for 3 rays"):
        uniform(shards[0], 3, 2)


def test_a_command_that_does_not_shard_refuses_torchrun(monkeypatch, capsys):
    from nerf.cli import export_main

    monkeypatch.setenv("WORLD_SIZE", "2")
    assert export_main(["some-run", "--mesh", "x.ply"]) == 2
    assert "does not run on several processes" in capsys.readouterr().err
    assert distributed.current().world_size == 1


# ---- sharded rendering -------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["tiny", "solids"])
def test_a_dataset_rendered_by_two_ranks_is_the_one_process_dataset(preset, tmp_path):
    args = ["--resolution", "12", "--spp", "2", "--train-views", "3", "--val-views", "1"]
    args += ["--test-views", "2", "--quiet"]
    one = single("make-scene", preset, "one", *args, cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    two = torchrun("make-scene", preset, "two", *args, cwd=tmp_path)
    assert two.returncode == 0, two.stderr
    files = _files(tmp_path / "one")
    assert files == _files(tmp_path / "two") and len(files) > 10
    manifest = json.loads((tmp_path / "two" / "dataset.json").read_text())
    assert manifest["world_size"] == 2 and manifest["backend"] == "gloo"
    assert manifest["views"] == {"train": 3, "val": 1, "test": 2}
    assert manifest["ranks_shared"] == "views"
    assert json.loads((tmp_path / "one" / "dataset.json").read_text())["world_size"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left


@pytest.mark.parametrize("preset", ["solids"])  # path-traced: chunks of rays and of passes
def test_few_views_are_rendered_by_all_ranks_chunk_by_chunk(preset, tmp_path):
    # Fewer views than two per rank: the ranks share each view's chunks of rays (and passes).
    scene = yaml.safe_load((REPO / "configs" / "scenes" / f"{preset}.yaml").read_text())
    scene["render"]["chunk_rays"] = 50  # 144 rays per pass at 12x12: several chunks a view
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(scene))
    args = ["--resolution", "12", "--spp", "2", "--train-views", "1", "--val-views", "1"]
    args += ["--test-views", "1", "--quiet"]
    one = single("make-scene", "scene.yaml", "one", *args, cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    two = torchrun("make-scene", "scene.yaml", "two", *args, cwd=tmp_path)
    assert two.returncode == 0, two.stderr
    assert _files(tmp_path / "one") == _files(tmp_path / "two")
    manifest = json.loads((tmp_path / "two" / "dataset.json").read_text())
    assert manifest["ranks_shared"] == "chunks of each view"


# ---- data-parallel training --------------------------------------------------------------------


def _parameters(run: Path, name: str = "coarse") -> dict[str, torch.Tensor]:
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    return {k: v.double() for k, v in checkpoint[name].items() if k != "aabb"}


def _relative_distance(a: dict, b: dict) -> float:
    num = sum(float((a[k] - b[k]).square().sum()) for k in a)
    return (num / sum(float(a[k].square().sum()) for k in a)) ** 0.5


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    made = single("make-scene", "tiny", "data", "--quiet", cwd=root)
    assert made.returncode == 0, made.stderr
    return root / "data"


COMMON = ["logging.progress_bar=false", "train.threads=1", "train.max_seconds=null"]
MLP = ["smoke", *COMMON, "train.max_steps=10"]
GRID = ["fast", *COMMON, "train.max_steps=24", "field.grid.resolution=32"]
GRID += ["field.grid.initial_resolution=16", "field.grid.tv_density=1e-4"]
GRID += ["occupancy.grid.resolution=32", "optimiser.eps=1e-8"]


@pytest.mark.parametrize(
    "args, tolerance",
    [(MLP, 1e-4), (GRID, 2e-3)],
    ids=["mlp", "grid-with-occupancy"],
)
def test_two_ranks_train_the_parameters_of_one_process(tiny_dataset, tmp_path, args, tolerance):
    data = f"data.path={tiny_dataset}"
    one = single("train", *args, data, "--out", "one", cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    two = torchrun("train", *args, data, "--out", "two", cwd=tmp_path)
    assert two.returncode == 0, two.stderr
    assert two.stderr.count("nerf-train: 10 steps") + two.stderr.count("nerf-train: 24") == 1
    config = load_config(tmp_path / "one" / "config.yaml")
    torch.manual_seed(config.seed)
    initial = {k: v.double() for k, v in build_fields(config)[0].state_dict().items()}
    initial.pop("aabb", None)
    trained, sharded = _parameters(tmp_path / "one"), _parameters(tmp_path / "two")
    if args is MLP:
        assert _relative_distance(trained, initial) > 0.05  # training moved them
    else:  # the grid was upsampled; its density table starts at zero
        assert float(trained["density_grid"].abs().max()) > 0.1
    assert _relative_distance(trained, sharded) < tolerance
    if args is MLP:  # the fine network too
        fine = _parameters(tmp_path / "one", "fine"), _parameters(tmp_path / "two", "fine")
        assert _relative_distance(*fine) < tolerance
    info = json.loads((tmp_path / "two" / "run.json").read_text())
    assert info["world_size"] == 2 and info["backend"] == "gloo"
    # One writer: one line per logged step.
    records = [json.loads(line) for line in (tmp_path / "two" / "metrics.jsonl").open()]
    steps = [r["step"] for r in records if r["kind"] == "train"]
    assert steps and steps == sorted(set(steps))
    if args is MLP:  # nerf-eval sharded over 2 ranks scores exactly what one process scores
        alone = single("eval", "one", "--quiet", cwd=tmp_path)
        assert alone.returncode == 0, alone.stderr
        expected = json.loads((tmp_path / "one" / "metrics.json").read_text())
        (tmp_path / "one" / "metrics.json").unlink()
        sharded = torchrun("eval", "one", "--quiet", cwd=tmp_path)
        assert sharded.returncode == 0, sharded.stderr
        got = json.loads((tmp_path / "one" / "metrics.json").read_text())
        assert got["views"] == expected["views"] and got["n_views"] == 3


def test_ctrl_c_on_one_rank_stops_the_job_and_a_resume_ends_as_an_uninterrupted_run(
    tiny_dataset, tmp_path
):
    args = ["smoke", *COMMON, "train.max_steps=10", f"data.path={tiny_dataset}"]
    whole = torchrun("train", *args, "--out", "whole", cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    cut = torchrun("train", *args, "--out", "cut", mode="sigint-at-4", cwd=tmp_path)
    assert cut.returncode != 0
    checkpoint = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert checkpoint["step"] == 4 and checkpoint["world_size"] == 2
    shutil.copytree(tmp_path / "cut", tmp_path / "cut-alone")
    resumed = torchrun("train", "cut", "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    for name in ("coarse", "fine"):
        a, b = _parameters(tmp_path / "whole", name), _parameters(tmp_path / "cut", name)
        assert all(torch.equal(a[k], b[k]) for k in a), name
    # The same checkpoint resumed by one process: told so, and it continues the same run.
    alone = single("train", "cut-alone", "--resume", cwd=tmp_path)
    assert alone.returncode == 0, alone.stderr
    assert "resuming a run trained on 2 process(es) on 1" in alone.stderr
    for name in ("coarse", "fine"):
        whole_params = _parameters(tmp_path / "whole", name)
        assert _relative_distance(whole_params, _parameters(tmp_path / "cut-alone", name)) < 1e-4


@pytest.mark.parametrize(
    "mode, message",
    [
        ("bad-data", "rank 1: /nonexistent/dataset"),
        ("other-config", "rank 1's config differs from rank 0's (optimiser.lr)"),
    ],
)
def test_a_failing_rank_ends_the_job_with_one_message(tiny_dataset, tmp_path, mode, message):
    args = ["smoke", *COMMON, "train.max_steps=5", f"data.path={tiny_dataset}", "--out", "run"]
    job = torchrun("train", *args, mode=mode, cwd=tmp_path)
    assert job.returncode != 0
    ours = [line for line in job.stderr.splitlines() if line.startswith("nerf-train: error")]
    assert len(ours) == 1 and message in ours[0], job.stderr
    # torchrun prints its own summary (and traceback); no rank printed one of its own.
    assert not [line for line in job.stderr.splitlines() if "/nerf/" in line], job.stderr
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
