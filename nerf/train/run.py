"""The run folder: what a run writes besides checkpoints, and how it stops on Ctrl-C.

A run folder holds everything a run produced::

    RUN/config.yaml      the resolved config (``nerf-train RUN/config.yaml`` re-runs it)
    RUN/run.json         seed, versions, threads, dataset summary, status, speed, final metrics
    RUN/metrics.jsonl    one JSON object per log line: {"kind": "train" | "val", "step", ...}
    RUN/checkpoint.pt    fields, optimiser, step, elapsed time and RNG states (atomic)
    RUN/val/step_*.png   validation renders: ground truth | prediction | error | depth
    RUN/curves.png       loss, PSNR and learning rate against steps
    RUN/tensorboard/     event files, with ``logging.tensorboard: true``
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from nerf.data import Dataset
from nerf.errors import RunFolderError
from nerf.io.atomic import atomic_write, atomic_write_json, atomic_write_text
from nerf.train.checkpoint import CHECKPOINT_NAME

__all__ = [
    "MetricsLog",
    "RunLock",
    "StopRequest",
    "check_run_folder_path",
    "clear_partial_run",
    "config_differences",
    "dataset_summary",
    "format_eta",
    "plot_curves",
    "prepare_run_folder",
    "remove_stale_temporaries",
    "truncate_metrics",
    "write_run_info",
]


class StopRequest:
    """SIGINT sets a flag that the loop checks between steps; a second Ctrl-C aborts at once
    (one within ``grace_seconds`` of the first counts as the same request)."""

    def __init__(self, announce: Callable[[str], None], grace_seconds: float = 0.0) -> None:
        self.requested = False
        self._announce = announce
        self._previous = None
        self._grace = grace_seconds
        self._first = 0.0

    def _handle(self, signum, frame) -> None:
        if self.requested:
            if time.monotonic() - self._first < self._grace:
                return
            raise KeyboardInterrupt
        self.requested = True
        self._first = time.monotonic()
        self._announce("Ctrl-C: saving a checkpoint after this step (press again to abort)")

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def check_run_folder_path(run_dir: Path) -> None:
    """Refuses, before anything is written, a run folder path that cannot be a folder."""
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: exists and is not a folder")
    for parent in run_dir.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise RunFolderError(f"{run_dir}: {parent} is a file, not a folder")
            if not run_dir.exists() and not os.access(parent, os.W_OK | os.X_OK):
                raise RunFolderError(f"{run_dir}: cannot create it, {parent} is not writable")
            break


def prepare_run_folder(run_dir: Path, resume: bool, echo: Callable[[str], None]) -> bool:
    """Decides, under the folder's lock and before anything is written, how this run uses it.

    A folder with ``config.yaml`` but no checkpoint holds a run that stopped (failed or was
    killed) before its first checkpoint: nothing of it can be resumed, so both a rerun and
    ``--resume`` start it again from step 0 (said on ``echo``) and :func:`clear_partial_run`
    removes what it wrote.

    Returns:
        whether to resume from ``checkpoint.pt``.

    Raises:
        RunFolderError: ``--resume`` of a folder without a run, or a new run into a folder
            that holds a checkpoint.
    """
    checkpoint = run_dir / CHECKPOINT_NAME
    started = (run_dir / "config.yaml").exists()
    if checkpoint.exists():
        if not resume:
            raise RunFolderError(
                f"{run_dir}: already holds a run; pass --resume to continue it, or choose "
                "another --out"
            )
        return True
    if resume and not started:
        raise RunFolderError(f"{run_dir}: nothing to resume (no {CHECKPOINT_NAME})")
    if started:
        echo(f"{run_dir}: the run there stopped before its first checkpoint; starting it again")
    return False


PARTIAL_RUN_FILES = ("config.yaml", "run.json", "metrics.jsonl", "curves.png")
PARTIAL_RUN_FOLDERS = ("val", "tensorboard")
_TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{12}\.tmp(\.[^.]*)?$")
"""The hidden temporaries of :func:`nerf.io.atomic.atomic_write` (and of folder swaps)."""


def clear_partial_run(run_dir: Path) -> None:
    """Removes what a run that never reached its first checkpoint wrote (nothing else)."""
    for name in PARTIAL_RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for name in PARTIAL_RUN_FOLDERS:
        if (run_dir / name).is_dir():
            shutil.rmtree(run_dir / name)


def remove_stale_temporaries(run_dir: Path) -> list[Path]:
    """Deletes the temporaries killed writers left in the run folder and its ``val/`` folder
    (call under the run's lock: a live writer's temporary would go too). ``eval/`` is left
    alone: ``nerf-eval`` takes no lock, and may be rendering into it while a run trains."""
    removed = []
    for folder in (run_dir, run_dir / "val"):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if _TEMPORARY.match(path.name):
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
                removed.append(path)
    return removed


class RunLock:
    """An advisory lock (``flock``) on the run folder itself, held for a run's life: a second
    ``nerf-train`` (or ``--resume``) of a live folder is refused at once. The lock lives in the
    open folder descriptor, so the folder gains no file and the lock goes with the process,
    however it ends. Where ``fcntl`` does not exist (Windows) there is no lock."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        fd = os.open(self.run_dir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunFolderError(
                f"{self.run_dir}: in use by another nerf-train (its lock is held); wait for it "
                "to finish or stop it, or choose another --out"
            ) from None
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None


def config_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            keys += config_differences(va, vb, f"{prefix}{key}.")
        elif va != vb:
            keys.append(f"{prefix}{key}")
    return keys


def truncate_metrics(path: Path, step: int) -> None:
    """Drops log lines written after the checkpoint a run resumes from."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                kept.append(line)
        except json.JSONDecodeError:
            continue  # a line cut short by a crash
    atomic_write_text(path, "".join(line + "\n" for line in kept))


class MetricsLog:
    """``metrics.jsonl`` lines, optional TensorBoard scalars and images."""

    def __init__(self, run_dir: Path, tensorboard: bool) -> None:
        self.path = run_dir / "metrics.jsonl"
        self._handle = open(self.path, "a", encoding="utf-8")
        self._writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, record: dict[str, Any]) -> None:
        self._handle.write(json.dumps(record) + "\n")
        self._handle.flush()
        if self._writer is not None:
            kind, step = record["kind"], record["step"]
            for key, value in record.items():
                if key not in ("kind", "step") and isinstance(value, int | float):
                    self._writer.add_scalar(f"{kind}/{key}", value, step)

    def image(self, tag: str, image: torch.Tensor, step: int) -> None:
        if self._writer is not None:
            self._writer.add_image(tag, image.clamp(0, 1), step, dataformats="HWC")

    def close(self) -> None:
        self._handle.close()
        if self._writer is not None:
            self._writer.close()


def plot_curves(run_dir: str | os.PathLike) -> Path | None:
    """Draws ``metrics.jsonl`` as ``curves.png`` (loss, PSNR, learning rate against steps)."""
    run_dir = Path(run_dir)
    records = []
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return None
    for line in path.read_text(encoding="utf-8").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            records.append(json.loads(line))
    train_rows = [r for r in records if r.get("kind") == "train"]
    val_rows = [r for r in records if r.get("kind") == "val"]
    if not train_rows:
        return None
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in train_rows]
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)

    def column(name: str) -> list[float]:  # steps that were all skipped log null
        return [math.nan if r.get(name) is None else r[name] for r in train_rows]

    axes[0].semilogy(steps, column("loss"))
    axes[0].set(title="loss (fine + coarse)", xlabel="step")
    axes[1].plot(steps, column("psnr"), label="train (fine)")
    if val_rows:
        axes[1].plot(
            [r["step"] for r in val_rows], [r["psnr"] for r in val_rows], "o-", label="validation"
        )
    axes[1].set(title="PSNR (dB)", xlabel="step")
    axes[1].legend()
    axes[2].plot(steps, [r["lr"] for r in train_rows])
    axes[2].set(title="learning rate", xlabel="step", yscale="log")
    for axis in axes:
        axis.grid(alpha=0.3)
    try:
        return atomic_write(run_dir / "curves.png", lambda temp: figure.savefig(temp, dpi=100))
    finally:
        plt.close(figure)


def format_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600:d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def dataset_summary(dataset: Dataset) -> dict[str, Any]:
    train = dataset.train
    return {
        "path": str(dataset.root),
        "train_images": len(train),
        "val_split": None if dataset.val is None else dataset.val.name,
        "val_images": 0 if dataset.val is None else len(dataset.val),
        "width": train.width,
        "height": train.height,
        "has_alpha": train.has_alpha,
        "layout": train.layout,
        "notes": train.notes,
        "near": train.near,
        "far": train.far,
        "aabb": train.aabb,
    }


def write_run_info(run_dir: Path, info: dict[str, Any]) -> None:
    """Writes ``RUN/run.json`` atomically."""
    atomic_write_json(run_dir / "run.json", info)
