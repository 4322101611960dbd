"""Lens distortion of the OpenCV camera model (radial ``k1 k2 k3``, tangential ``p1 p2``).

In normalised image coordinates of a camera looking down +Z with +Y down (OpenCV's), an ideal
point ``(x, y)`` is imaged at

    r^2 = x^2 + y^2,   s = 1 + k1 r^2 + k2 r^4 + k3 r^6,
    x_d = x s + 2 p1 x y + p2 (r^2 + 2 x^2),
    y_d = y s + p1 (r^2 + 2 y^2) + 2 p2 x y,

and at pixel ``(fx x_d + cx, fy y_d + cy)``. Rays are cast the other way: a pixel gives
``(x_d, y_d)``, and :func:`undistort` inverts the map by Newton's method on its 2x2 Jacobian
(closed form), starting from ``(x_d, y_d)`` -- the fixed point of ``x = x_d`` minus the
distortion's excess. Float64 throughout.
"""

from __future__ import annotations

import torch

__all__ = ["COEFFICIENTS", "distort", "undistort"]

COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3")
"""The order of the coefficient vectors (OpenCV's ``distCoeffs`` order)."""


def _terms(x: torch.Tensor, y: torch.Tensor, coefficients: torch.Tensor):
    k1, k2, p1, p2, k3 = coefficients.unbind(-1)
    r2 = x * x + y * y
    s = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * s + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd, r2, s, (k1, k2, p1, p2, k3)


def distort(x: torch.Tensor, y: torch.Tensor, coefficients: torch.Tensor):
    """Distorted normalised coordinates ``(x_d, y_d)`` of ideal ones ``(x, y)``.

    Args:
        x, y: ``(...)`` ideal normalised coordinates (OpenCV axes).
        coefficients: ``(5,)`` or ``(..., 5)`` ``k1, k2, p1, p2, k3``.
    """
    xd, yd, *_ = _terms(x, y, coefficients)
    return xd, yd


def undistort(xd: torch.Tensor, yd: torch.Tensor, coefficients: torch.Tensor, iterations: int = 12):
    """Ideal normalised coordinates ``(x, y)`` whose distortion is ``(x_d, y_d)``.

    Newton's method on ``F(x, y) = distort(x, y) - (x_d, y_d)``; each step solves the 2x2
    system with the Jacobian in closed form. Converges quadratically for the distortions of real
    lenses inside the image; where the Jacobian is singular (far outside the valid field of a
    strongly distorted lens) the step is skipped.

    Args:
        xd, yd: ``(...)`` distorted normalised coordinates.
        coefficients: ``(5,)`` or ``(..., 5)`` ``k1, k2, p1, p2, k3``.
        iterations: Newton steps.
    """
    x, y = xd.clone(), yd.clone()
    for _ in range(iterations):
        fx_, fy_, r2, s, (k1, k2, p1, p2, k3) = _terms(x, y, coefficients)
        ex, ey = fx_ - xd, fy_ - yd
        ds = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2  # d s / d (r^2)
        j11 = s + 2 * x * x * ds + 2 * p1 * y + 6 * p2 * x
        j12 = 2 * x * y * ds + 2 * p1 * x + 2 * p2 * y
        j21 = 2 * x * y * ds + 2 * p1 * x + 2 * p2 * y
        j22 = s + 2 * y * y * ds + 6 * p1 * y + 2 * p2 * x
        det = j11 * j22 - j12 * j21
        ok = det.abs() > 1e-12
        safe = torch.where(ok, det, torch.ones_like(det))
        x = torch.where(ok, x - (j22 * ex - j12 * ey) / safe, x)
        y = torch.where(ok, y - (j11 * ey - j21 * ex) / safe, y)
    return x, y
