"""What the trainer, the renderers and the evaluator may call on a radiance field.

A field maps ``(positions (..., 3), directions (..., 3)) -> (rgb (..., 3), sigma (...))`` and
knows nothing of rays. :class:`RadianceField` lists everything else the rest of the framework
calls on it; :class:`FieldBase` gives the defaults of a field without grids, schedules or
regularisers, so a new kind overrides only what it has. A new field kind is one module with a
:class:`FieldBase` subclass plus one :func:`nerf.fields.registry.register_field` line.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

__all__ = ["FieldBase", "RadianceField"]


@runtime_checkable
class RadianceField(Protocol):
    """The interface of every registered field kind."""

    has_separable_color: bool
    """Whether :meth:`color` evaluates colour without the density pass, so that the occupancy
    renderer can decode colour only at samples whose weight shows (deferred colour)."""

    def __call__(
        self, positions: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``positions (..., 3)``, unit ``directions (..., 3)`` -> ``rgb (..., 3)`` in
        ``[0, 1]`` and ``sigma (...) >= 0`` (1 / scene unit)."""
        ...

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """``sigma (...)`` at ``positions (..., 3)``, without colour."""
        ...

    def color(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """``rgb (..., 3)`` alone; only called where :attr:`has_separable_color`."""
        ...

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        """Optimiser parameter groups, each ``{"params": [...], "lr": rate}``, for a base
        learning rate ``lr``."""
        ...

    def maybe_upsample(self, step: int, progress: float) -> bool:
        """Applies a scheduled change of the parameters' shapes before ``step`` (at ``progress``
        in ``[0, 1]`` of the budget); returns whether it did, so the trainer rebuilds the
        optimiser."""
        ...

    @property
    def regularized(self) -> bool:
        """Whether :meth:`regularization` adds anything to the loss."""
        ...

    def regularization(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """A scalar loss term (e.g. total variation) over ``vertices`` (``None``: everywhere)."""
        ...

    def vertices_where(self, inside: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Indices of the parameter vertices at which ``inside(points (N, 3)) -> (N,) bool``
        holds: the region :meth:`regularization` covers."""
        ...


class FieldBase(nn.Module):
    """Defaults of :class:`RadianceField` for a field of plain parameters."""

    has_separable_color = False

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        directions = torch.zeros_like(positions)
        return self(positions, directions)[1]

    def color(self, positions: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no separable colour")

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        return [{"params": list(self.parameters()), "lr": lr}]

    def maybe_upsample(self, step: int, progress: float) -> bool:
        return False

    @property
    def regularized(self) -> bool:
        return False

    def regularization(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        return torch.zeros(())

    def vertices_where(self, inside: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        return torch.zeros(0, dtype=torch.long)
