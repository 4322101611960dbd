"""Opaque surfaces: triangle meshes with a diffuse or glossy material; emissive ones are area lights.

BSDF conventions follow :mod:`nerf.reference.phase`: ``wo`` points to the viewer, ``wi`` to the
light, both away from the surface. Surfaces are two-sided: the shading normal ``n`` passed to a
material is the geometric normal flipped to the side of ``wo``; light is reflected, never
transmitted (``f = 0`` when ``wi`` is below ``n``). Emission is two-sided too.

The glossy BRDF is a convex blend of a Lambertian lobe and a GGX microfacet lobe,

    f(wo, wi) = (1 - s) albedo / pi + s D(h) G2(wo, wi) / (4 cos_o cos_i),

with ``s = specular``, GGX ``alpha = roughness^2``, ``D`` the GGX distribution and ``G2`` the
height-correlated Smith masking-shadowing term. Without the Fresnel factor the microfacet lobe
reflects at most all energy, so the blend is energy conserving (directional albedo <= 1) and
reciprocal, and the GGX lobe gives view-dependent highlights.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import trimesh

from .media import rgb_coefficient
from .phase import frame_from_axis
from .vectors import channel_mean, dot

__all__ = ["Material", "Surface", "lobes_eval", "lobes_sample"]

_F64 = torch.float64

AlbedoFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``(points (N, 3), normals (N, 3)) -> albedo (N, 3)``: spatially varying reflectance."""


def _cosine_hemisphere(n: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted directions about unit normals ``n (N, 3)``; pdf ``cos / pi``."""
    s, t = frame_from_axis(n)
    r = u[:, 0].sqrt()
    phi = 2.0 * math.pi * u[:, 1]
    z = (1.0 - u[:, 0]).clamp_min(0.0).sqrt()
    return (r * torch.cos(phi))[:, None] * s + (r * torch.sin(phi))[:, None] * t + z[:, None] * n


class Material:
    """A diffuse or glossy opaque material (see the module docstring for the BRDF).

    Args:
        kind: ``"diffuse"`` (Lambertian) or ``"glossy"`` (Lambertian + GGX).
        albedo: RGB reflectance in [0, 1], or a callable ``(points, normals) -> (N, 3)``.
        specular: weight ``s`` of the GGX lobe (glossy only).
        roughness: perceptual roughness; GGX ``alpha = roughness^2`` (glossy only).
        emission: emitted radiance ``L_e`` (RGB); non-zero makes the surface an area light.
    """

    def __init__(
        self,
        kind: str = "diffuse",
        albedo: tuple[float, float, float] | AlbedoFn = (0.8, 0.8, 0.8),
        specular: float = 0.04,
        roughness: float = 0.3,
        emission=(0.0, 0.0, 0.0),
    ) -> None:
        if kind not in ("diffuse", "glossy"):
            raise ValueError(f"material kind must be 'diffuse' or 'glossy', got {kind!r}")
        if not 0.0 <= specular <= 1.0:
            raise ValueError(f"specular must be in [0, 1], got {specular}")
        if not 0.0 < roughness <= 1.0:
            raise ValueError(f"roughness must be in (0, 1], got {roughness}")
        self.kind = kind
        self.albedo = albedo if callable(albedo) else rgb_coefficient(albedo, "albedo")
        if not callable(albedo) and bool(((self.albedo < 0) | (self.albedo > 1)).any()):
            raise ValueError(f"albedo must be in [0, 1], got {self.albedo.tolist()}")
        self.specular = float(specular) if kind == "glossy" else 0.0
        self.roughness = float(roughness)
        self.alpha = max(self.roughness**2, 1e-3)
        self.emission = rgb_coefficient(emission, "emission")

    def __repr__(self) -> str:
        return f"Material(kind={self.kind!r}, specular={self.specular}, roughness={self.roughness})"

    @property
    def is_emissive(self) -> bool:
        return bool((self.emission > 0).any())

    def albedo_at(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """Reflectance ``(N, 3)`` at surface points."""
        if callable(self.albedo):
            value = torch.as_tensor(self.albedo(points, normals), dtype=_F64)
            if value.shape != points.shape:
                raise ValueError(f"albedo callable returned {tuple(value.shape)}, not (N, 3)")
            return value.clamp(0.0, 1.0)
        return self.albedo.expand(points.shape[0], 3)

    def eval(self, wo, wi, n, points, albedo=None) -> tuple[torch.Tensor, torch.Tensor]:
        """BRDF and sampling pdf.

        Args:
            wo, wi: ``(N, 3)`` unit directions (see module docstring); n: ``(N, 3)`` shading normal
                on the side of ``wo``; points: ``(N, 3)`` surface points.
            albedo: ``(N, 3)`` :meth:`albedo_at` of ``points`` when the caller has it already (a
                texture is the costliest part of a vertex; evaluate it once per vertex).

        Returns:
            ``(f (N, 3), pdf (N,))``: the BRDF (without the cosine) and the solid-angle pdf with
            which :meth:`sample` would have produced ``wi``.
        """
        if albedo is None:
            albedo = self.albedo_at(points, n)
        return lobes_eval(wo, wi, n, albedo, self.specular, self.alpha)

    def sample(
        self, wo, n, points, u, albedo=None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample ``wi`` from the lobe mixture with uniform ``u (N, 3)`` (``albedo`` as in
        :meth:`eval`).

        Returns:
            ``(wi (N, 3), weight (N, 3), pdf (N,))`` where ``weight = f cos_i / pdf`` (0 when the
            sample falls below the surface).
        """
        if albedo is None:
            albedo = self.albedo_at(points, n)
        return lobes_sample(wo, n, u, albedo, self.specular, self.alpha)


Parameter = float | torch.Tensor
"""A lobe parameter: one value for every row, or one per row ``(N,)``."""


def _specular_probability(albedo: torch.Tensor, specular: Parameter) -> torch.Tensor:
    """The probability of sampling the GGX lobe: its share of the blend's directional albedo
    (0 for diffuse rows)."""
    diffuse = (1.0 - specular) * channel_mean(albedo)
    if isinstance(specular, float):
        if specular == 0.0:
            return torch.zeros(albedo.shape[0], dtype=_F64)
        return specular / (specular + diffuse)
    return torch.where(specular > 0, specular / (specular + diffuse).clamp_min(1e-300), 0.0)


def _ggx(n, wo, wi, alpha: Parameter):
    """``(D G2 / (4 cos_o cos_i), pdf of wi from the half-vector sampler)``, each ``(N,)``."""
    a2 = alpha**2
    h = wo + wi
    h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos_h = dot(h, n).clamp_min(0.0)
    cos_o = dot(wo, n).clamp_min(1e-9)
    cos_i = dot(wi, n).clamp_min(1e-9)
    d = a2 / (math.pi * ((cos_h * cos_h) * (a2 - 1.0) + 1.0) ** 2)

    def lam(c):
        tan2 = (1.0 - c * c).clamp_min(0.0) / (c * c)
        return 0.5 * (-1.0 + (1.0 + a2 * tan2).sqrt())

    g2 = 1.0 / (1.0 + lam(cos_o) + lam(cos_i))
    value = d * g2 / (4.0 * cos_o * cos_i)
    pdf = d * cos_h / (4.0 * dot(wo, h).abs().clamp_min(1e-12))
    return value, pdf


def _has_gloss(specular: Parameter) -> bool:
    return specular > 0 if isinstance(specular, float) else bool((specular > 0).any())


def lobes_eval(wo, wi, n, albedo, specular: Parameter, alpha: Parameter):
    """The blend's ``(f (N, 3), pdf (N,))`` (:meth:`Material.eval`) for rows of any materials:
    ``specular`` and GGX ``alpha`` per row (``specular = 0``: Lambertian) or one for all."""
    cos_i = dot(wi, n)
    upper = (cos_i > 0) & (dot(wo, n) > 0)
    diffuse = albedo / math.pi
    p_spec = _specular_probability(albedo, specular)
    pdf = (1.0 - p_spec) * cos_i.clamp_min(0.0) / math.pi
    if _has_gloss(specular):
        spec, spec_pdf = _ggx(n, wo, wi, alpha)
        weight = specular if isinstance(specular, float) else specular[:, None]
        f = (1.0 - weight) * diffuse + weight * spec[:, None]
        pdf = pdf + p_spec * spec_pdf
    else:
        f = diffuse
    return f * upper[:, None], pdf * upper


def lobes_sample(wo, n, u, albedo, specular: Parameter, alpha: Parameter):
    """:meth:`Material.sample` for rows of any materials (parameters as :func:`lobes_eval`)."""
    p_spec = _specular_probability(albedo, specular)
    wi = _cosine_hemisphere(n, u[:, :2])
    if _has_gloss(specular):
        a2 = alpha**2
        cos2 = (1.0 - u[:, 0]) / (1.0 + (a2 - 1.0) * u[:, 0])
        phi = 2.0 * math.pi * u[:, 1]
        s, t = frame_from_axis(n)
        sin = (1.0 - cos2).clamp_min(0.0).sqrt()
        h = (sin * torch.cos(phi))[:, None] * s + (sin * torch.sin(phi))[:, None] * t
        h = h + cos2.sqrt()[:, None] * n
        reflected = 2.0 * dot(wo, h)[:, None] * h - wo
        wi = torch.where((u[:, 2] < p_spec)[:, None], reflected, wi)
    f, pdf = lobes_eval(wo, wi, n, albedo, specular, alpha)
    cos_i = dot(wi, n).clamp_min(0.0)
    weight = f * (cos_i / pdf.clamp_min(1e-300))[:, None]
    weight = torch.where((pdf > 0)[:, None], weight, 0.0)
    return wi, weight, pdf


class Surface:
    """A triangle mesh with a material.

    Args:
        mesh: a ``trimesh.Trimesh`` in world space.
        material: its :class:`Material`; an emissive material makes the mesh an area light.
    """

    def __init__(self, mesh: trimesh.Trimesh, material: Material | None = None) -> None:
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(
                f"Surface needs a non-empty trimesh.Trimesh, got {type(mesh).__name__}"
            )
        self.mesh = mesh
        self.material = material if material is not None else Material()

    def __repr__(self) -> str:
        return f"Surface(faces={len(self.mesh.faces)}, material={self.material})"
