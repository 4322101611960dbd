"""The Henyey–Greenstein phase function.

Direction convention (the same for phase functions and BSDFs in this package): both ``wo`` and
``wi`` point *away* from the scattering point. ``wo`` points back towards the camera (it is minus
the direction the path arrived along) and ``wi`` points towards the light, i.e. along the
direction in which the path continues. The scattering angle ``theta`` is the angle between the
direction light travels before (``-wi``) and after (``wo``) scattering:

    cos(theta) = dot(-wi, wo),   p(wo, wi) = (1 - g^2) / (4 pi (1 + g^2 - 2 g cos(theta))^(3/2)).

So ``g > 0`` scatters forward (the path continues roughly straight on, ``wi ~ -wo``) and
``E[cos(theta)] = g``. ``p`` integrates to 1 over the sphere of ``wi``: its value *is* its pdf.
"""

from __future__ import annotations

import math

import torch

from .vectors import dot

__all__ = ["HenyeyGreenstein", "frame_from_axis", "uniform_sphere"]


def frame_from_axis(axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors ``(s, t)`` completing the unit ``axis (N, 3)`` to an orthonormal frame.

    Branchless construction of Duff et al. 2017 ("Building an orthonormal basis, revisited").
    """
    x, y, z = axis.unbind(-1)
    sign = torch.where(z >= 0, 1.0, -1.0).to(axis.dtype)
    a = -1.0 / (sign + z)
    b = x * y * a
    s = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=-1)
    t = torch.stack([b, sign + y * y * a, -y], dim=-1)
    return s, t


def _from_local(axis: torch.Tensor, cos_theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Direction at polar angle ``acos(cos_theta)`` and azimuth ``phi`` about ``axis (N, 3)``."""
    s, t = frame_from_axis(axis)
    sin_theta = (1.0 - cos_theta * cos_theta).clamp_min(0.0).sqrt()
    return (
        (sin_theta * torch.cos(phi))[:, None] * s
        + (sin_theta * torch.sin(phi))[:, None] * t
        + cos_theta[:, None] * axis
    )


def uniform_sphere(u: torch.Tensor) -> torch.Tensor:
    """Uniform directions on the unit sphere from ``u (N, 2)`` in [0, 1); pdf ``1 / (4 pi)``."""
    z = 1.0 - 2.0 * u[:, 0]
    r = (1.0 - z * z).clamp_min(0.0).sqrt()
    phi = 2.0 * math.pi * u[:, 1]
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


class HenyeyGreenstein:
    """Henyey–Greenstein phase function with asymmetry ``g`` in (-1, 1) (see module docstring)."""

    def __init__(self, g: float = 0.0) -> None:
        g = float(g)
        if not -1.0 < g < 1.0:
            raise ValueError(f"Henyey-Greenstein g must be in (-1, 1), got {g}")
        self.g = g

    def __repr__(self) -> str:
        return f"HenyeyGreenstein(g={self.g})"

    def eval_cos(self, cos_theta: torch.Tensor) -> torch.Tensor:
        """``p`` as a function of the scattering cosine ``dot(-wi, wo)``, shape preserved."""
        g = self.g
        denom = (1.0 + g * g - 2.0 * g * cos_theta).clamp_min(1e-12)
        return (1.0 - g * g) / (4.0 * math.pi * denom * denom.sqrt())

    def eval(self, wo: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """Phase function value (= pdf of ``wi``) for unit ``wo, wi (N, 3)``; returns ``(N,)``."""
        return self.eval_cos(-dot(wo, wi))

    def pdf(self, wo: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf of :meth:`sample`, identical to :meth:`eval`."""
        return self.eval(wo, wi)

    def sample_cos(self, u: torch.Tensor) -> torch.Tensor:
        """Scattering cosines ``dot(-wi, wo)`` from uniform ``u (N,)`` by inverting the CDF."""
        g = self.g
        if abs(g) < 1e-4:
            return 1.0 - 2.0 * u
        sq = (1.0 - g * g) / (1.0 - g + 2.0 * g * u)
        return ((1.0 + g * g - sq * sq) / (2.0 * g)).clamp(-1.0, 1.0)

    def sample(self, wo: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample ``wi`` given ``wo (N, 3)`` and uniform ``u (N, 2)``.

        Returns:
            ``(wi (N, 3), pdf (N,))``; the throughput weight ``p / pdf`` is exactly 1.
        """
        if u.shape != (wo.shape[0], 2):
            raise ValueError(f"u must be ({wo.shape[0]}, 2), got {tuple(u.shape)}")
        cos_theta = self.sample_cos(u[:, 0])
        wi = _from_local(-wo, cos_theta, 2.0 * math.pi * u[:, 1])
        return wi, self.eval_cos(cos_theta)
