"""A CPU without AMX or native bf16 (an AVX2 laptop), stood in for by this machine with AMX
switched off and oneDNN capped at AVX2: every preset's fast path falls back and trains."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch
from conftest import REPO

SCRIPT = """
import json, sys
from nerf.cli import train_main
from nerf.fields.kernels import native
from nerf.runtime import native_bf16

root, data = sys.argv[1], sys.argv[2]
quiet = [f"data.path={data}", "logging.progress_bar=false", "logging.val_views=0",
         "train.max_seconds=null", "train.threads=1", "eval.video_frames=0"]
runs = {
    # bf16 auto: float32 here. Forced bf16: emulated, slow, but it must not crash (it did, in
    # oneDNN's bf16 inner product, before the fused pass checked the CPU).
    "cpu": ["cpu", "train.max_steps=3", "sampling.rays_per_batch=64"],
    "cpu_bf16": ["cpu", "train.max_steps=2", "sampling.rays_per_batch=64", "train.bf16=true"],
    "fast": ["fast", "train.max_steps=3", "sampling.rays_per_batch=64",
             "field.grid.resolution=32", "field.grid.initial_resolution=16",
             "occupancy.grid.resolution=32"],
    "hash": ["hash", "train.max_steps=3", "sampling.rays_per_batch=64",
             "field.hash.log2_hashmap_size=14", "occupancy.grid.resolution=32"],
}
import time
status, seconds = {}, {}
for name, args in runs.items():
    start = time.perf_counter()
    status[name] = train_main([*args, *quiet, "--out", f"{root}/{name}"])
    seconds[name] = round(time.perf_counter() - start, 1)
print(seconds, file=sys.stderr)
print(json.dumps({"status": status, "amx": native.amx_available(), "bf16": native_bf16()}))
"""


def test_presets_train_with_amx_off_and_onednn_capped_at_avx2(blob_dataset, tmp_path):
    env = {
        **os.environ,
        "NERF_AMX": "0",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
        "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path), str(blob_dataset)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["status"] == {"cpu": 0, "cpu_bf16": 0, "fast": 0, "hash": 0}, done.stderr
    assert report["amx"] is False and report["bf16"] is False
    for name in ("cpu", "fast", "hash"):
        run = json.loads((tmp_path / name / "run.json").read_text())
        assert run["status"] == "finished", (name, run["status"])
    recorded = (tmp_path / "cpu" / "config.yaml").read_text()
    assert "bf16: false" in recorded  # auto resolved to float32 without native bf16


def test_an_isa_cap_below_avx512_bf16_means_no_native_bf16(monkeypatch):
    """PyTorch's bf16 probe reads the CPU flags only; under ``ONEDNN_MAX_CPU_ISA=AVX2`` on an AMX
    machine it says yes while oneDNN refuses bf16 primitives, so ``train.bf16: auto`` must say
    no (the crash of the issue)."""
    from nerf import runtime

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True, raising=False)
    runtime.native_bf16.cache_clear()
    try:
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
        assert runtime.native_bf16() is False
        runtime.native_bf16.cache_clear()
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
        assert runtime.native_bf16() is torch.backends.mkldnn.is_available()
    finally:
        runtime.native_bf16.cache_clear()
