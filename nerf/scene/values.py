"""What the scene's spec modules share: the 3-vector annotation and the colour check."""

from __future__ import annotations

import math

__all__ = ["Vec3", "check_color"]

Vec3 = tuple[float, float, float]
"""A 3-vector in YAML: ``[x, y, z]`` (a position, a direction or a linear RGB colour)."""


def check_color(name: str, value: Vec3, *, upper: float | None = None) -> None:
    """Raises ``ValueError`` unless every channel of ``value`` is finite, >= 0 and <= ``upper``."""
    if any(not math.isfinite(c) or c < 0 for c in value):
        raise ValueError(f"{name} must be finite and >= 0, got {list(value)}")
    if upper is not None and any(c > upper for c in value):
        raise ValueError(f"{name} must be <= {upper}, got {list(value)}")
