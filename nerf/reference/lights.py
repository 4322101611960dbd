"""Light sources for next-event estimation.

* :class:`PointLight`: radiant ``intensity`` (W/sr per channel); irradiance ``I / r^2`` at
  distance ``r``. A delta light: reached by next-event estimation only.
* :class:`DirectionalLight`: ``irradiance`` E (W/m^2) arriving from infinitely far along the unit
  ``direction`` in which the light *travels* (so the direction towards the light is
  ``-direction``). A delta light too.
* :class:`EnvironmentLight`: radiance arriving from infinity, ``uniform`` (``color``) or a vertical
  ``gradient`` from ``bottom`` (looking down, ``d_z = -1``) to ``top`` (``d_z = +1``, the Blender
  up axis), linear in ``d_z``. Sampled uniformly over the sphere and combined by MIS.
* :class:`AreaLights`: all emissive triangles of the scene, sampled uniformly by area and combined
  with BSDF / phase sampling by MIS. Built by the scene from emissive :class:`Surface`\\ s.

``sample`` methods return a :class:`LightSample` whose ``value`` is the radiance (or irradiance,
for delta lights) divided by the pdf of the sample, so that the estimate of the reflected
radiance is ``f * cos * value * transmittance``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .phase import uniform_sphere
from .vectors import dot

__all__ = ["AreaLights", "DirectionalLight", "EnvironmentLight", "LightSample", "PointLight"]

_F64 = torch.float64


def _vec(value, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=_F64)
    t = t.expand(3) if t.ndim == 0 else t
    if t.shape != (3,):
        raise ValueError(f"{name} must be a scalar or a 3-vector, got shape {tuple(t.shape)}")
    return t.clone()


@dataclass
class LightSample:
    """A light sample seen from ``N`` shading points.

    Attributes:
        wi: ``(N, 3)`` unit direction towards the light.
        distance: ``(N,)`` distance to the light (``inf`` for lights at infinity).
        value: ``(N, 3)`` radiance / pdf (delta lights: the incident irradiance).
        pdf: ``(N,)`` solid-angle pdf of ``wi`` (0 for delta lights: no MIS).
    """

    wi: torch.Tensor
    distance: torch.Tensor
    value: torch.Tensor
    pdf: torch.Tensor


class PointLight:
    """An isotropic point light (see module docstring)."""

    def __init__(self, position, intensity) -> None:
        self.position = _vec(position, "position")
        self.intensity = _vec(intensity, "intensity")

    def __repr__(self) -> str:
        return f"PointLight(position={self.position.tolist()}, intensity={self.intensity.tolist()})"

    def sample(self, points: torch.Tensor, u: torch.Tensor) -> LightSample:
        offset = self.position - points
        dist = offset.norm(dim=-1).clamp_min(1e-12)
        value = self.intensity / (dist * dist)[:, None]
        return LightSample(offset / dist[:, None], dist, value, torch.zeros_like(dist))


class DirectionalLight:
    """A distant light of given irradiance travelling along ``direction`` (module docstring)."""

    def __init__(self, direction, irradiance) -> None:
        d = _vec(direction, "direction")
        if float(d.norm()) == 0.0:
            raise ValueError("DirectionalLight direction must be non-zero")
        self.direction = d / d.norm()
        self.irradiance = _vec(irradiance, "irradiance")

    def __repr__(self) -> str:
        return f"DirectionalLight(direction={self.direction.tolist()}, irradiance={self.irradiance.tolist()})"

    def sample(self, points: torch.Tensor, u: torch.Tensor) -> LightSample:
        n = points.shape[0]
        wi = (-self.direction).expand(n, 3)
        dist = torch.full((n,), float("inf"), dtype=_F64)
        return LightSample(wi, dist, self.irradiance.expand(n, 3), torch.zeros(n, dtype=_F64))


class EnvironmentLight:
    """Radiance from infinity: ``kind="uniform"`` with ``color`` or ``"gradient"`` top/bottom."""

    def __init__(
        self,
        kind: str = "uniform",
        color=(1.0, 1.0, 1.0),
        top=(1.0, 1.0, 1.0),
        bottom=(0.0, 0.0, 0.0),
    ) -> None:
        if kind not in ("uniform", "gradient"):
            raise ValueError(f"environment kind must be 'uniform' or 'gradient', got {kind!r}")
        self.kind = kind
        if kind == "uniform":
            self.top = self.bottom = _vec(color, "color")
        else:
            self.top, self.bottom = _vec(top, "top"), _vec(bottom, "bottom")

    def __repr__(self) -> str:
        return f"EnvironmentLight({self.kind!r}, top={self.top.tolist()}, bottom={self.bottom.tolist()})"

    def radiance(self, directions: torch.Tensor) -> torch.Tensor:
        """``(N, 3)`` radiance arriving along ``-directions`` (i.e. seen looking along them)."""
        s = (0.5 * (directions[:, 2:3] + 1.0)).clamp(0.0, 1.0)
        return self.bottom + s * (self.top - self.bottom)

    def pdf(self, directions: torch.Tensor) -> torch.Tensor:
        return torch.full(directions.shape[:1], 1.0 / (4.0 * math.pi), dtype=_F64)

    def sample(self, points: torch.Tensor, u: torch.Tensor) -> LightSample:
        wi = uniform_sphere(u[:, :2])
        pdf = self.pdf(wi)
        dist = torch.full_like(pdf, float("inf"))
        return LightSample(wi, dist, self.radiance(wi) / pdf[:, None], pdf)


class AreaLights:
    """Emissive triangles, sampled uniformly by area (two-sided emitters).

    Args:
        triangles: ``(F, 3, 3)`` vertices; emission: ``(F, 3)`` radiance per face; face_ids:
            ``(F,)`` their indices in the scene's concatenated mesh.
        n_faces: number of faces in the scene's mesh (for the face -> light lookup).
    """

    def __init__(
        self, triangles: torch.Tensor, emission: torch.Tensor, face_ids: torch.Tensor, n_faces: int
    ) -> None:
        self.triangles = triangles
        self.emission = emission
        cross = torch.linalg.cross(
            triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
        )
        self.areas = 0.5 * cross.norm(dim=-1)
        self.normals = cross / (2.0 * self.areas[:, None]).clamp_min(1e-300)
        self.total_area = float(self.areas.sum())
        self.cdf = torch.cumsum(self.areas, 0) / self.total_area
        self.face_emission = torch.zeros(n_faces, 3, dtype=_F64)
        self.face_emission[face_ids] = emission

    def __repr__(self) -> str:
        return f"AreaLights(faces={self.triangles.shape[0]}, area={self.total_area:.4g})"

    def sample(self, points: torch.Tensor, u: torch.Tensor) -> LightSample:
        """Uniform point on the emitters from ``u (N, 3)``; pdf converted to solid angle."""
        face = torch.searchsorted(self.cdf, u[:, 0].contiguous(), right=True).clamp_max(
            self.cdf.shape[0] - 1
        )
        su = u[:, 1].sqrt()
        b0, b1 = 1.0 - su, u[:, 2] * su
        tri = self.triangles[face]
        y = b0[:, None] * tri[:, 0] + b1[:, None] * tri[:, 1] + (1.0 - b0 - b1)[:, None] * tri[:, 2]
        offset = y - points
        dist = offset.norm(dim=-1).clamp_min(1e-12)
        wi = offset / dist[:, None]
        cos_l = dot(self.normals[face], wi).abs()
        pdf = self.pdf_from(dist, cos_l)
        value = self.emission[face] / pdf.clamp_min(1e-300)[:, None]
        value = torch.where((pdf > 0)[:, None], value, 0.0)
        return LightSample(wi, dist, value, pdf)

    def pdf_from(self, distance: torch.Tensor, cos_light: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf ``r^2 / (|cos_l| A)`` of a point at ``distance`` seen at ``cos_light``."""
        pdf = distance * distance / (cos_light.clamp_min(1e-12) * self.total_area)
        return torch.where(cos_light > 1e-12, pdf, 0.0)
