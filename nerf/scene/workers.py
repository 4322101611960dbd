"""Rendering the views of a dataset in worker processes, one intra-op thread each.

The reference renderers run thousands of small tensor operations per batch; two intra-op
threads of one process wait on each other at every one of them (and a second busy process on a
2-core machine makes each wait far longer), while two single-threaded processes never wait.
Measured on a 2-core machine: one training view of ``solids`` took 0.9 s in one single-threaded
process and 15 s with two threads while another job shared the cores. So views are the unit of
parallelism: each worker renders whole views with ``torch.set_num_threads(1)``, and the parent
writes them as they come back.

A bounce of the path tracer allocates and frees tensors of a few MB; glibc serves blocks that
large from fresh ``mmap`` pages and returns them on ``free``, so every bounce page-faults its
buffers in afresh. Render workers keep freed memory in the heap
(:func:`nerf.runtime.set_memory_retention`): a ``glossy`` view took 0.32-0.33 s without and
0.25-0.27 s with it (one process, one thread, the mean of 10 views; two runs each).

Every view is seeded by ``(render seed, split, index)`` alone and every render runs with one
thread, so the images do not depend on the number of workers (tested bit for bit).

Workers are forked, so the renderer callables (closures over a built scene with its meshes and
intersector) are inherited rather than pickled; where ``fork`` is not available (Windows, or
macOS where it is unsafe) views are rendered in the calling process. Ctrl-C reaches the parent
only (workers ignore it), which terminates the pool; an error in a worker is re-raised in the
parent with the worker's message.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np
import torch

from nerf import distributed
from nerf.errors import RunAborted
from nerf.runtime import retaining_memory, set_memory_retention

__all__ = [
    "available_workers",
    "fork_available",
    "map_chunks",
    "map_views",
    "shard_views",
    "tile_views",
]

Task = tuple[Any, ...]

# The task function of the current pool: set before the fork, inherited by the workers.
_TASK_FN: Callable[[Task], Any] | None = None


def fork_available() -> bool:
    """Whether worker processes can be forked here (Linux and the BSDs; not macOS/Windows)."""
    return sys.platform != "darwin" and "fork" in multiprocessing.get_all_start_methods()


def available_workers() -> int:
    """The CPU cores this process may run on (its affinity mask, not the machine's count),
    shared among the processes ``torchrun`` started on this machine (``LOCAL_WORLD_SIZE``)."""
    try:
        cores = max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no sched_getaffinity (macOS)
        cores = max(1, os.cpu_count() or 1)
    local = os.environ.get("LOCAL_WORLD_SIZE", "1")
    return max(1, cores // max(1, int(local) if local.isdigit() else 1))


def _convert(value: Any, leaf: Callable[[Any], Any]) -> Any:
    """``value`` with ``leaf`` applied inside dataclasses, dicts, tuples and lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _convert(getattr(value, f.name), leaf) for f in dataclasses.fields(value)}
        return dataclasses.replace(value, **fields)
    if isinstance(value, dict):
        return {k: _convert(v, leaf) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return type(value)(_convert(v, leaf) for v in value)
    return leaf(value)


def _to_numpy(value: Any) -> Any:
    """Tensors in a result as numpy arrays (pickled by value, no shared-memory handles)."""
    return _convert(value, lambda v: v.numpy() if isinstance(v, torch.Tensor) else v)


def _to_torch(value: Any) -> Any:
    return _convert(value, lambda v: torch.from_numpy(v) if isinstance(v, np.ndarray) else v)


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    set_memory_retention(True)  # the module docstring: page faults


def _run_task(task: Task) -> tuple[str, Any]:
    """``("ok", result)``, or ``("interrupt", None)`` for a KeyboardInterrupt raised by the task
    (which a pool would otherwise treat as the death of its worker). Exceptions propagate."""
    assert _TASK_FN is not None
    try:
        return "ok", _to_numpy(_TASK_FN(task))
    except KeyboardInterrupt:
        return "interrupt", None


def map_views(
    fn: Callable[[Task], Any], tasks: Iterable[Task], workers: int
) -> Iterator[tuple[Task, Any]]:
    """``(task, fn(task))`` for every task, in completion order, on ``workers`` processes.

    ``fn`` returns tensors, or dataclasses/dicts/tuples of them (and plain values). With
    ``workers <= 1``, or without ``fork``, the tasks run here, in order, with one intra-op
    thread. The first error of any task is raised here (the other tasks are cancelled and the
    workers stopped); a worker that dies (killed by the system, e.g. out of memory) raises
    :class:`~nerf.errors.RunAborted`.
    """
    global _TASK_FN
    tasks = list(tasks)
    workers = min(int(workers), len(tasks))
    if workers <= 1 or not fork_available():
        before, retained = torch.get_num_threads(), retaining_memory()
        torch.set_num_threads(1)
        set_memory_retention(True)
        try:
            for task in tasks:
                yield task, fn(task)
        finally:
            torch.set_num_threads(before)
            set_memory_retention(retained)
        return
    _TASK_FN = fn
    context = multiprocessing.get_context("fork")
    executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker)
    futures = {}
    try:
        futures = {executor.submit(_run_task, task): task for task in tasks}
        for future in as_completed(futures):
            try:
                status, result = future.result()
            except BrokenProcessPool:
                raise RunAborted(
                    f"a render worker process died while rendering {futures[future]} (killed by "
                    "the system: out of memory?); nothing was written"
                ) from None
            if status == "interrupt":
                raise KeyboardInterrupt
            yield futures[future], _to_torch(result)
    finally:
        for future in futures:
            future.cancel()
        # Stop the workers now rather than after their current view (Ctrl-C, an error).
        for process in list((getattr(executor, "_processes", None) or {}).values()):
            if process.is_alive():
                process.terminate()
        executor.shutdown(wait=True, cancel_futures=True)
        _TASK_FN = None


def shard_views(
    fn: Callable[[Task], Any], tasks: Iterable[Task], workers: int
) -> Iterator[tuple[Task, Any]]:
    """:func:`map_views` across the ranks of a ``torchrun`` job: rank ``r`` renders tasks
    ``r, r + W, r + 2W, ...`` (on ``workers`` local processes) and rank 0 receives every
    ``(task, result)``; the other ranks yield nothing.

    Results travel in rounds of one per rank (gloo, pickled numpy). An error while rendering on
    any rank is sent in its place, and every rank then raises
    :class:`~nerf.distributed.RankFailed` with that rank's message, so no rank waits for results
    that never come. Outside a ``torchrun`` job this is :func:`map_views`.
    """
    group = distributed.current()
    if not group.distributed:
        yield from map_views(fn, tasks, workers)
        return
    tasks = list(tasks)
    mine = tasks[group.rank :: group.world_size]
    rounds = -(-len(tasks) // group.world_size)
    local = map_views(fn, mine, workers)
    try:
        for _ in range(rounds):
            payload: tuple[Any, ...] | None = None
            error: BaseException | None = None
            try:
                item = next(local, None)
                if item is not None:
                    payload = ("ok", item[0], _to_numpy(item[1]))
            except Exception as caught:
                payload, error = ("failed", distributed.failure_of(caught)), caught
            gathered = distributed.gather_object(payload, "gathering rendered views")
            outcomes = None
            if gathered is not None:
                outcomes = [p[1] if p and p[0] == "failed" else None for p in gathered]
            outcomes = distributed.broadcast_object(outcomes, "agreeing on the rendered views")
            distributed.raise_first_failure(outcomes, error)
            for p in gathered or ():
                if p is not None:
                    yield p[1], _to_torch(p[2])
    finally:
        close = getattr(local, "close", None)
        if close is not None:
            close()


_SHARE_CHUNKS = False
"""Inside :func:`tile_views`: the chunks of every view are shared among the ranks."""


def map_chunks(fn: Callable[[int], Any], n_chunks: int) -> list[Any]:
    """``[fn(i) for i in range(n_chunks)]``; inside :func:`tile_views` in a ``torchrun`` job rank
    ``r`` computes chunks ``r, r + W, ...`` and every rank receives all of them, so every rank
    goes on with the same whole view. Each chunk is seeded by its index alone, so the results
    do not depend on the ranks. A failure on any rank is raised on all of them."""
    group = distributed.current()
    if not (_SHARE_CHUNKS and group.distributed):
        return [fn(i) for i in range(n_chunks)]
    mine: dict[int, Any] = {}
    failure, error = None, None
    try:
        for i in range(group.rank, n_chunks, group.world_size):
            mine[i] = _to_numpy(fn(i))
    except Exception as caught:
        failure, error = distributed.failure_of(caught), caught
    gathered = distributed.all_gather_object((mine, failure), "sharing the chunks of a view")
    distributed.raise_first_failure([problem for _, problem in gathered], error)
    merged: dict[int, Any] = {}
    for part, _ in gathered:
        merged.update(part)
    return [_to_torch(merged[i]) for i in range(n_chunks)]


def tile_views(fn: Callable[[Task], Any], tasks: Iterable[Task]) -> Iterator[tuple[Task, Any]]:
    """Every rank renders every view together, one view at a time, its chunks of rays shared
    among the ranks (:func:`map_chunks`): for jobs with few views (fewer than two per rank),
    where whole views would leave ranks idle. Rank 0 yields ``(task, fn(task))``."""
    global _SHARE_CHUNKS
    previous, _SHARE_CHUNKS = _SHARE_CHUNKS, True
    try:
        for task in tasks:
            result = fn(task)
            if distributed.current().is_main:
                yield task, result
    finally:
        _SHARE_CHUNKS = previous
