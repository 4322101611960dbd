"""A scene: media, surfaces, lights and an environment, behind one combined medium interface.

Overlapping media add: ``sigma_a = sum_k sigma_a_k``, ``sigma_s = sum_k sigma_s_k``, source
``sum_k sigma_a_k L_e_k``. Where media with different phase functions overlap, the scene's phase
function is their mixture weighted by each medium's channel-mean ``sigma_s`` (which is exact
whenever at most one scattering medium is present at a point, or all share their ``g``).
The scene's majorant grid bounds the summed extinction: a medium's own grid when there is one
medium, else :meth:`MajorantGrid.combine` of all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .intersect import Hit, MeshIntersector
from .lights import AreaLights, DirectionalLight, EnvironmentLight, PointLight
from .majorant import MajorantGrid
from .media import Medium
from .surfaces import Surface
from .vectors import channel_mean

__all__ = ["MediumCoefficients", "Scene"]

_F64 = torch.float64


@dataclass
class MediumCoefficients:
    """The combined medium at ``N`` points: ``(N, 3)`` coefficients and ``(N, K)`` phase weights."""

    sigma_a: torch.Tensor
    sigma_s: torch.Tensor
    source: torch.Tensor
    """``sum_k sigma_a_k L_e_k``, the emission term of the RTE."""
    phase_weights: torch.Tensor

    @property
    def sigma_t(self) -> torch.Tensor:
        return self.sigma_a + self.sigma_s


class Scene:
    """Everything the reference renderer needs.

    Args:
        media: participating media (their coefficients add where they overlap).
        surfaces: opaque meshes; emissive ones are area lights.
        lights: :class:`PointLight` and :class:`DirectionalLight` instances.
        environment: radiance from infinity, or ``None`` (black).
        bbox: optional ``(min, max)`` of the scene (default: the union of media and meshes).
        majorant_resolution: cells per axis of the combined majorant grid (several media only).
        intersector: ray–mesh backend, see :mod:`nerf.reference.intersect`.
    """

    def __init__(
        self,
        media: Sequence[Medium] = (),
        surfaces: Sequence[Surface] = (),
        lights: Sequence[PointLight | DirectionalLight] = (),
        environment: EnvironmentLight | None = None,
        bbox=None,
        majorant_resolution: int = 24,
        intersector: str = "auto",
    ) -> None:
        self.media = list(media)
        self.surfaces = list(surfaces)
        self.lights = list(lights)
        self.environment = environment
        for m in self.media:
            if not isinstance(m, Medium):
                raise ValueError(f"media must be Medium instances, got {type(m).__name__}")
        for s in self.surfaces:
            if not isinstance(s, Surface):
                raise ValueError(f"surfaces must be Surface instances, got {type(s).__name__}")
        for light in self.lights:
            if not isinstance(light, PointLight | DirectionalLight):
                raise ValueError(
                    f"lights must be PointLight or DirectionalLight (area lights are emissive "
                    f"surfaces, the environment is `environment=`), got {type(light).__name__}"
                )
        if environment is not None and not isinstance(environment, EnvironmentLight):
            raise ValueError(f"environment must be an EnvironmentLight, got {environment!r}")
        self.majorant: MajorantGrid | None = None
        if len(self.media) == 1:
            self.majorant = self.media[0].majorant_grid()
        elif self.media:
            self.majorant = MajorantGrid.combine(
                [m.majorant_grid() for m in self.media], majorant_resolution
            )
        self.is_gray = all(m.is_gray for m in self.media)
        self.intersector = MeshIntersector(self.surfaces, intersector) if self.surfaces else None
        self._material_tables()
        self.area_lights = self._area_lights()
        self.bbox = self._bbox(bbox)

    def __repr__(self) -> str:
        return (
            f"Scene(media={self.media}, surfaces={self.surfaces}, lights={self.lights}, "
            f"environment={self.environment})"
        )

    def _material_tables(self) -> None:
        """Per-surface tables the path tracer gathers by surface index: ``surface_specular``
        and ``surface_alpha`` (K,) of the materials' lobes, ``surface_albedo`` (K, 3) of the
        constant albedos (0 for textures) and ``textured_surfaces`` (the indices with one)."""
        materials = [s.material for s in self.surfaces]
        self.surface_specular = torch.tensor([m.specular for m in materials], dtype=_F64)
        self.surface_alpha = torch.tensor([m.alpha for m in materials], dtype=_F64)
        self.textured_surfaces = [k for k, m in enumerate(materials) if callable(m.albedo)]
        self.surface_albedo = torch.zeros(len(materials), 3, dtype=_F64)
        for k, m in enumerate(materials):
            if not callable(m.albedo):
                self.surface_albedo[k] = m.albedo

    def _area_lights(self) -> AreaLights | None:
        if self.intersector is None:
            return None
        emission = torch.stack([s.material.emission for s in self.surfaces])
        per_face = emission[self.intersector.face_surface]  # (F, 3)
        emissive = (per_face > 0).any(-1)
        if not bool(emissive.any()):
            return None
        ids = torch.nonzero(emissive).squeeze(1)
        return AreaLights(self.intersector.triangles[ids], per_face[ids], ids, per_face.shape[0])

    def _bbox(self, bbox) -> tuple[torch.Tensor, torch.Tensor]:
        if bbox is not None:
            lo, hi = (torch.as_tensor(b, dtype=_F64) for b in bbox)
            return lo, hi
        los, his = [], []
        if self.majorant is not None:
            los.append(self.majorant.bbox_min)
            his.append(self.majorant.bbox_max)
        if self.intersector is not None:
            bounds = torch.tensor(np.array(self.intersector.mesh.bounds), dtype=_F64)
            los.append(bounds[0])
            his.append(bounds[1])
        if not los:
            return -torch.ones(3, dtype=_F64), torch.ones(3, dtype=_F64)
        return torch.stack(los).amin(0), torch.stack(his).amax(0)

    @property
    def scale(self) -> float:
        """Diagonal of the scene box (sets ray offsets)."""
        return float((self.bbox[1] - self.bbox[0]).norm())

    @property
    def has_analytic_optical_depth(self) -> bool:
        return bool(self.media) and all(m.has_analytic_optical_depth for m in self.media)

    # -- the combined medium ------------------------------------------------------------------

    def medium_coefficients(self, points: torch.Tensor) -> MediumCoefficients:
        """Summed coefficients of all media at ``points (N, 3)``."""
        n = points.shape[0]
        sigma_a = torch.zeros(n, 3, dtype=_F64)
        sigma_s = torch.zeros(n, 3, dtype=_F64)
        source = torch.zeros(n, 3, dtype=_F64)
        weights = torch.zeros(n, max(1, len(self.media)), dtype=_F64)
        for k, m in enumerate(self.media):
            inside = torch.nonzero(((points >= m.bbox_min) & (points <= m.bbox_max)).all(-1))
            idx = inside.squeeze(1)
            if idx.numel() == 0:
                continue
            a, s, e = m.coefficients(points[idx])
            sigma_a[idx] += a
            sigma_s[idx] += s
            source[idx] += a * e
            weights[idx, k] = channel_mean(s)
        weights = weights / weights.sum(-1, keepdim=True).clamp_min(1e-300)
        return MediumCoefficients(sigma_a, sigma_s, source, weights)

    def extinction(self, points: torch.Tensor) -> torch.Tensor:
        """Summed ``sigma_t (N, 3)`` of all media at ``points (N, 3)`` (no other coefficients)."""
        if len(self.media) == 1:
            return self.media[0].sigma_t(points)  # zero outside its box
        sigma_t = torch.zeros(points.shape[0], 3, dtype=_F64)
        for m in self.media:
            inside = torch.nonzero(((points >= m.bbox_min) & (points <= m.bbox_max)).all(-1))
            idx = inside.squeeze(1)
            if idx.numel():
                sigma_t[idx] += m.sigma_t(points[idx])
        return sigma_t

    def phase_eval(self, weights: torch.Tensor, wo: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """Mixture phase function ``sum_k w_k p_k(wo, wi)`` (= its pdf), ``(N,)``."""
        if len(self.media) == 1:
            return self.media[0].phase.eval(wo, wi)
        return sum(weights[:, k] * m.phase.eval(wo, wi) for k, m in enumerate(self.media))

    def phase_sample(
        self, weights: torch.Tensor, wo: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample the mixture phase function with ``u (N, 3)``: ``(wi, pdf)``."""
        if len(self.media) == 1:
            return self.media[0].phase.sample(wo, u[:, :2])
        cdf = torch.cumsum(weights, -1)
        choice = (u[:, 2:3] >= cdf).sum(-1).clamp_max(len(self.media) - 1)
        wi = torch.zeros_like(wo)
        for k, m in enumerate(self.media):
            sel = choice == k
            if bool(sel.any()):
                wi[sel] = m.phase.sample(wo[sel], u[sel, :2])[0]
        return wi, self.phase_eval(weights, wo, wi)

    def optical_depth(
        self, origins: torch.Tensor, directions: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor
    ) -> torch.Tensor:
        """Exact optical depth ``(N, M, 3)`` when every medium has a closed form."""
        tau = torch.zeros(*t1.shape, 3, dtype=_F64)
        for m in self.media:
            tau = tau + m.optical_depth(origins, directions, t0, t1)
        return tau

    # -- surfaces and lights ------------------------------------------------------------------

    def intersect(self, origins: torch.Tensor, directions: torch.Tensor) -> Hit:
        """First surface hit (all misses when the scene has no surfaces)."""
        if self.intersector is not None:
            return self.intersector.intersect(origins, directions)
        n = origins.shape[0]
        return Hit(
            torch.full((n,), float("inf"), dtype=_F64),
            torch.zeros(n, dtype=torch.bool),
            torch.full((n,), -1, dtype=torch.long),
            torch.zeros(n, 3, dtype=_F64),
            torch.full((n,), -1, dtype=torch.long),
        )

    def light_groups(self) -> list:
        """The lights next-event estimation chooses among (uniformly): delta lights, then the
        area lights as one group, then the environment."""
        groups: list = list(self.lights)
        if self.area_lights is not None:
            groups.append(self.area_lights)
        if self.environment is not None:
            groups.append(self.environment)
        return groups

    def environment_radiance(self, directions: torch.Tensor) -> torch.Tensor:
        if self.environment is None:
            return torch.zeros(directions.shape[0], 3, dtype=_F64)
        return self.environment.radiance(directions)
