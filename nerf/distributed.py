"""One job on several processes: ``torch.distributed`` (gloo, CPU) when launched by ``torchrun``.

``torchrun --standalone --nproc-per-node N nerf-train ...`` starts ``N`` processes with
``WORLD_SIZE``, ``RANK`` and the rendezvous address in their environment; :func:`job` then
joins them into one process group (gloo, with a timeout on every collective) and
:func:`current` tells each process its rank. Without ``torchrun`` (no ``WORLD_SIZE``, or 1)
nothing here does anything: every helper is the identity of one process.

Errors: a user error on one rank (a missing dataset, a bad config) must stop every rank with
one message, not leave the others waiting in a collective. :func:`agree` runs a set-up step on
every rank and exchanges how it ended; if it failed anywhere, every rank raises
:class:`RankFailed` with the failing rank's message (printed once, by rank 0). A rank that dies
is seen by ``torchrun``, which stops the others; a rank that hangs is caught by the collectives'
timeout (``NERF_DIST_TIMEOUT`` seconds, default :data:`DEFAULT_TIMEOUT_S`), which raises
:class:`~nerf.errors.RunAborted` naming the operation.
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from nerf.errors import ConfigError, RunAborted, UserError

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "Group",
    "RankFailed",
    "agree",
    "all_gather_object",
    "all_reduce_",
    "barrier",
    "broadcast_object",
    "current",
    "failure_of",
    "gather_object",
    "job",
    "launched_world_size",
    "raise_first_failure",
]

DEFAULT_TIMEOUT_S = 900.0
"""Seconds a collective waits for the other ranks (``NERF_DIST_TIMEOUT`` overrides): long
enough for rank 0 to render validation views and write a checkpoint while the others wait."""

if TYPE_CHECKING:  # torch is imported by the collectives only: the CLI starts without it
    import torch

T = TypeVar("T")


@dataclass(frozen=True)
class Group:
    """This process's place in the job.

    Attributes:
        rank: 0 .. ``world_size - 1``; rank 0 writes every output.
        world_size: processes in the job (1 without ``torchrun``).
        backend: ``gloo``, or ``None`` for a single process.
    """

    rank: int = 0
    world_size: int = 1
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def describe(self) -> dict[str, Any]:
        """What ``run.json`` and ``dataset.json`` record of the job."""
        return {"world_size": self.world_size, "backend": self.backend}


_SINGLE = Group()
_current = _SINGLE


def current() -> Group:
    """The job this process belongs to (a single process outside :func:`job`)."""
    return _current


def _env_int(name: str, default: int) -> int:
    text = os.environ.get(name)
    if text is None or not text.strip():
        return default
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"environment variable {name}={text!r} is not an integer") from None


def launched_world_size() -> int:
    """``WORLD_SIZE`` as ``torchrun`` set it (1 when it did not start this process)."""
    return max(1, _env_int("WORLD_SIZE", 1))


def timeout_seconds() -> float:
    text = os.environ.get("NERF_DIST_TIMEOUT", "").strip()
    if not text:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise ConfigError(f"NERF_DIST_TIMEOUT={text!r}: must be a number of seconds > 0")
    return value


@contextlib.contextmanager
def job() -> Iterator[Group]:
    """Joins the process group ``torchrun`` set up (gloo), for the duration of the block.

    Without ``torchrun`` this yields the single-process :class:`Group`. Nested use (a library
    call inside a command that already joined) reuses the group.
    """
    global _current
    world_size = launched_world_size()
    if world_size == 1 or _current.distributed:
        yield _current
        return
    import torch.distributed as dist

    rank = _env_int("RANK", -1)
    if not 0 <= rank < world_size:
        raise ConfigError(f"RANK={os.environ.get('RANK')!r} must be in 0..{world_size - 1}")
    timeout = timeout_seconds()
    try:
        dist.init_process_group(
            "gloo",
            rank=rank,
            world_size=world_size,
            timeout=datetime.timedelta(seconds=timeout),
        )
    except (RuntimeError, ValueError) as error:
        raise RunAborted(
            f"rank {rank}: could not join the {world_size} processes (MASTER_ADDR="
            f"{os.environ.get('MASTER_ADDR')}, MASTER_PORT={os.environ.get('MASTER_PORT')}): "
            f"{_first_line(error)}"
        ) from None
    _current = Group(rank, world_size, "gloo")
    try:
        yield _current
        # Leave together: a rank that tears gloo down while another still writes its outputs
        # can abort in gloo's threads ("terminate called without an active exception").
        with contextlib.suppress(Exception):
            dist.barrier()
    finally:
        _current = _SINGLE
        with contextlib.suppress(Exception):
            dist.destroy_process_group()


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


@contextlib.contextmanager
def _collective(what: str) -> Iterator[None]:
    """Turns a failed or timed-out collective into one :class:`RunAborted` line."""
    try:
        yield
    except RuntimeError as error:
        raise RunAborted(
            f"rank {_current.rank}: lost the other ranks while {what} ({_first_line(error)}); "
            f"one of them failed or hangs (collectives wait {timeout_seconds():g} s, "
            "NERF_DIST_TIMEOUT)"
        ) from None


class RankFailed(UserError):
    """A set-up step failed on some rank; raised on every rank with that rank's message.

    Attributes:
        rank: the first rank that failed.
        kind: ``"user"`` (bad input, exit status 2) or ``"aborted"`` (exit status 3).
        quiet: true on every rank but 0, which alone prints the message.
    """

    def __init__(self, message: str, rank: int, kind: str, quiet: bool) -> None:
        super().__init__(message)
        self.rank, self.kind, self.quiet = rank, kind, quiet


def failure_of(error: BaseException) -> tuple[str, str]:
    """``(kind, message)`` of an error to send to the other ranks: ``"user"`` for bad input
    (exit status 2), ``"aborted"`` for anything else (exit status 3)."""
    if isinstance(error, UserError):
        return "user", str(error)
    if isinstance(error, RunAborted):
        return "aborted", str(error)
    return "aborted", f"{type(error).__name__}: {error}"


def raise_first_failure(
    outcomes: Sequence[tuple[str, str] | None], own: BaseException | None = None
) -> None:
    """Raises, on every rank alike, the first failure among the ranks' ``outcomes`` (``None``:
    that rank succeeded) as :class:`RankFailed`, its message prefixed ``rank R:`` unless every
    rank failed alike. A rank whose own error (``own``) was a bug re-raises it instead, so its
    traceback is printed."""
    for rank, outcome in enumerate(outcomes):
        if outcome is None:
            continue
        if own is not None and not isinstance(own, UserError | RunAborted):
            raise own
        kind, message = outcome
        if any(other != outcome for other in outcomes):  # not every rank: say which
            message = f"rank {rank}: {message}"
        raise RankFailed(message, rank, kind, quiet=not _current.is_main)


def agree(step: Callable[[], T], what: str) -> T:
    """Runs ``step`` on every rank; if it raised a user error (or :class:`RunAborted`) on any
    rank, raises :class:`RankFailed` on all of them with the first failing rank's message
    (:func:`raise_first_failure`).

    With one process this is ``step()`` (its errors propagate unchanged).
    """
    if not _current.distributed:
        return step()
    failure = None
    result = None
    try:
        result = step()
    except (UserError, RunAborted) as error:
        failure = failure_of(error)
    raise_first_failure(all_gather_object(failure, what))
    return result  # type: ignore[return-value]


def all_gather_object(obj: Any, what: str = "exchanging state") -> list[Any]:
    """Every rank's ``obj``, in rank order, on every rank (pickled)."""
    if not _current.distributed:
        return [obj]
    import torch.distributed as dist

    gathered: list[Any] = [None] * _current.world_size
    with _collective(what):
        dist.all_gather_object(gathered, obj)
    return gathered


def gather_object(obj: Any, what: str = "gathering results") -> list[Any] | None:
    """Every rank's ``obj`` in rank order on rank 0; ``None`` on the other ranks."""
    if not _current.distributed:
        return [obj]
    import torch.distributed as dist

    gathered: list[Any] | None = [None] * _current.world_size if _current.is_main else None
    with _collective(what):
        dist.gather_object(obj, gathered, dst=0)
    return gathered


def broadcast_object(obj: Any, what: str = "receiving rank 0's state") -> Any:
    """Rank 0's ``obj`` on every rank (the others' argument is ignored)."""
    if not _current.distributed:
        return obj
    import torch.distributed as dist

    box = [obj if _current.is_main else None]
    with _collective(what):
        dist.broadcast_object_list(box, src=0)
    return box[0]


def all_reduce_(tensor: torch.Tensor, what: str = "summing gradients") -> torch.Tensor:
    """Sums ``tensor`` over the ranks, in place (returns it)."""
    if _current.distributed:
        import torch.distributed as dist

        with _collective(what):
            dist.all_reduce(tensor)
    return tensor


def barrier(what: str = "waiting for the other ranks") -> None:
    """Returns once every rank got here."""
    if _current.distributed:
        import torch.distributed as dist

        with _collective(what):
            dist.barrier()
