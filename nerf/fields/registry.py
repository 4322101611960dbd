"""The field registry: ``field.kind`` in a config names a builder registered here.

A builder takes the config's ``field`` section (:class:`nerf.config.FieldConfig`) and returns a
:class:`~nerf.fields.protocol.RadianceField`. A new kind registers with::

    @register_field("grid")
    def _build_grid(config) -> RadianceField:
        return GridField(config.grid)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from nerf.fields.grid import GridField
from nerf.fields.hash import HashField
from nerf.fields.mlp import NeRFField
from nerf.fields.protocol import RadianceField
from nerf.fields.tensorf import TensorfField

__all__ = ["build_field", "field_kinds", "register_field"]

FieldBuilder = Callable[[Any], RadianceField]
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


def build_field(config: Any) -> RadianceField:
    """One field network of the kind ``config.kind`` (a :class:`nerf.config.FieldConfig`).

    Raises:
        ValueError: ``config.kind`` is not registered (the message lists the kinds).
    """
    builder = _BUILDERS.get(config.kind)
    if builder is None:
        raise ValueError(f"unknown field.kind {config.kind!r}; registered kinds: {field_kinds()}")
    return builder(config)


@register_field("mlp")
def _build_mlp(config: Any) -> RadianceField:
    return NeRFField(config.mlp)


@register_field("grid")
def _build_grid(config: Any) -> RadianceField:
    return GridField(config.grid)


@register_field("hash")
def _build_hash(config: Any) -> RadianceField:
    return HashField(config.hash)


@register_field("tensorf")
def _build_tensorf(config: Any) -> RadianceField:
    return TensorfField(config.tensorf)
