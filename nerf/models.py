"""The field registry: ``field.kind`` in a config names a builder registered here.

A builder takes the :class:`~nerf.config.FieldConfig` and returns an ``nn.Module`` that maps
``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``. New kinds register with::

    @register_field("grid")
    def _build_grid(config: FieldConfig) -> nn.Module:
        return GridField(config.grid)
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from .config import Config, FieldConfig
from .fields import NeRFField
from .grid_fields import GridField

__all__ = ["build_field", "build_fields", "field_kinds", "register_field"]

FieldBuilder = Callable[[FieldConfig], nn.Module]
_BUILDERS: dict[str, FieldBuilder] = {}


def register_field(kind: str) -> Callable[[FieldBuilder], FieldBuilder]:
    """Decorator registering ``builder`` for ``field.kind == kind``."""

    def decorate(builder: FieldBuilder) -> FieldBuilder:
        if kind in _BUILDERS and _BUILDERS[kind] is not builder:
            raise ValueError(f"field kind {kind!r} is already registered")
        _BUILDERS[kind] = builder
        return builder

    return decorate


def field_kinds() -> list[str]:
    """Names of the registered field kinds."""
    return sorted(_BUILDERS)


def build_field(config: FieldConfig) -> nn.Module:
    """One field network of the configured kind.

    Raises:
        ValueError: ``config.kind`` is not registered (the message lists the kinds).
    """
    builder = _BUILDERS.get(config.kind)
    if builder is None:
        raise ValueError(f"unknown field.kind {config.kind!r}; registered kinds: {field_kinds()}")
    return builder(config)


def build_fields(config: Config) -> tuple[nn.Module, nn.Module | None]:
    """The coarse network and the fine one (``None`` when the passes share one network or there
    is no fine pass). Both are built right after each other, so the seed fixes both."""
    coarse = build_field(config.field)
    needs_fine = config.field.separate_fine and config.render.n_fine > 0
    return coarse, (build_field(config.field) if needs_fine else None)


@register_field("mlp")
def _build_mlp(config: FieldConfig) -> nn.Module:
    return NeRFField(config.mlp)


@register_field("grid")
def _build_grid(config: FieldConfig) -> nn.Module:
    return GridField(config.grid)
