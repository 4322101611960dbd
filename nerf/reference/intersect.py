"""Ray–mesh intersection for all surfaces of a scene, through trimesh.

Backends (``backend=``):

* ``"embree"``: ``trimesh.ray.ray_pyembree.RayMeshIntersector`` (needs ``embreex``).
* ``"triangle"``: trimesh's pure-numpy ``ray_triangle.RayMeshIntersector`` (needs ``rtree``).
* ``"torch"``: a brute-force vectorised Möller–Trumbore test in this module (no dependency;
  ``O(rays x faces)``, fine for the small meshes of tests).
* ``"auto"``: embree when it imports, else torch.

Embree traverses a BVH in compiled code; trimesh's ``ray_triangle`` tests each ray against its
rtree candidates one at a time, and the torch brute force tests every ray against every face, so
both fallbacks are orders of magnitude slower: install ``embreex``. Without it they only suit
tiny meshes and test images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from . import native_embree, native_surfaces
from .surfaces import Surface
from .vectors import dot

__all__ = ["Hit", "MeshIntersector", "embree_available"]

_F64 = torch.float64


def embree_available() -> bool:
    try:
        import embreex  # noqa: F401
        from trimesh.ray import ray_pyembree  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class Hit:
    """First hits of ``N`` rays.

    Attributes:
        t: ``(N,)`` distance (``inf`` for a miss).
        hit: ``(N,)`` whether the ray hit a surface.
        face: ``(N,)`` index into the scene's concatenated faces (-1 on a miss).
        normal: ``(N, 3)`` unit geometric normal of the hit face (0 on a miss), not flipped.
        surface: ``(N,)`` index of the :class:`Surface` (-1 on a miss).
    """

    t: torch.Tensor
    hit: torch.Tensor
    face: torch.Tensor
    normal: torch.Tensor
    surface: torch.Tensor

    def take(self, rows: torch.Tensor) -> Hit:
        """The hits of the rays ``rows`` (an index tensor or a slice)."""
        return Hit(
            self.t[rows], self.hit[rows], self.face[rows], self.normal[rows], self.surface[rows]
        )


class MeshIntersector:
    """All surfaces concatenated into one mesh, with one intersection backend."""

    def __init__(self, surfaces: list[Surface], backend: str = "auto") -> None:
        if backend not in ("auto", "embree", "triangle", "torch"):
            raise ValueError(f"unknown backend {backend!r}")
        if backend == "auto":
            backend = "embree" if embree_available() else "torch"
        if backend == "embree" and not embree_available():
            raise ValueError("backend='embree' needs the embreex package (pip install embreex)")
        self.backend = backend
        meshes = [s.mesh for s in surfaces]
        self.mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0].copy()
        self.face_surface = torch.cat(
            [torch.full((len(m.faces),), i, dtype=torch.long) for i, m in enumerate(meshes)]
        )
        self.triangles = torch.as_tensor(np.array(self.mesh.triangles), dtype=_F64)
        normals = torch.linalg.cross(
            self.triangles[:, 1] - self.triangles[:, 0], self.triangles[:, 2] - self.triangles[:, 0]
        )
        self.areas = 0.5 * normals.norm(dim=-1)
        self.face_normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        self.scale = float(self.mesh.scale)
        if backend == "embree":
            from trimesh.ray import ray_pyembree

            self._impl = ray_pyembree.RayMeshIntersector(self.mesh)
        elif backend == "triangle":
            from trimesh.ray import ray_triangle

            self._impl = ray_triangle.RayMeshIntersector(self.mesh)
        # trimesh's wrapper of the embree scene, queried for first faces alone where it has one:
        # its ``intersects_id`` adds per-call work (copies, re-normalising, locations) that
        # cost as much as the traversal.
        self._embree = getattr(getattr(self, "_impl", None), "_scene", None)
        if not callable(getattr(self._embree, "run", None)):
            self._embree = None
        # The same Embree traced from compiled code, where it can be (the same faces).
        self._direct = None if self._embree is None else native_embree.build(self)

    def intersect(self, origins: torch.Tensor, directions: torch.Tensor) -> Hit:
        """First hit along rays ``(N, 3)`` (unit directions)."""
        n = origins.shape[0]
        t = torch.full((n,), float("inf"), dtype=_F64)
        face = torch.full((n,), -1, dtype=torch.long)
        if n > 0:
            if self.backend == "torch":
                t, face = self._brute_force(origins, directions)
            elif self._embree is not None:
                hit = self._native_first_hits(origins, directions)
                if hit is not None:
                    return hit
                t, face = self._first_faces(origins, directions)
            else:
                o = origins.detach().cpu().numpy().astype(np.float64)
                d = directions.detach().cpu().numpy().astype(np.float64)
                tri, ray, loc = self._impl.intersects_id(
                    o, d, multiple_hits=False, return_locations=True
                )
                if len(ray):
                    ray_t = torch.as_tensor(ray, dtype=torch.long)
                    dist = (
                        (torch.as_tensor(loc, dtype=_F64) - origins[ray_t]) * directions[ray_t]
                    ).sum(-1)
                    t[ray_t] = dist
                    face[ray_t] = torch.as_tensor(tri, dtype=torch.long)
                bad = t <= 0
                t[bad], face[bad] = float("inf"), -1
        hit = face >= 0
        safe = face.clamp_min(0)
        normal = torch.where(hit[:, None], self.face_normals[safe], 0.0)
        surface = torch.where(hit, self.face_surface[safe], -1)
        return Hit(t, hit, face, normal, surface)

    @property
    def has_embree_faces(self) -> bool:
        """Whether :meth:`embree_faces` is available (the Embree backend)."""
        return self._embree is not None

    @property
    def embree_frame(self) -> tuple[tuple[float, float, float], float] | None:
        """``(origin, scale)`` of the frame trimesh builds the Embree scene in (its vertices
        ``(v - origin) * scale`` in float32), where its wrapper exposes it; ``None`` otherwise.
        Rays already in that frame go to :meth:`embree_faces_in_frame`."""
        origin = getattr(self._embree, "origin", None)
        scale = getattr(self._embree, "scale", None)
        scene = getattr(self._embree, "scene", None)
        if origin is None or scale is None or not callable(getattr(scene, "run", None)):
            return None
        return tuple(float(x) for x in np.asarray(origin, np.float64)), float(scale)

    def embree_faces_in_frame(self, rays: torch.Tensor) -> torch.Tensor:
        """Embree's first faces ``(N,)`` int64 of ``rays (N, 6)`` float32 (origin, direction)
        already in :attr:`embree_frame`: what :meth:`embree_faces` returns for them, without
        trimesh's per-call conversions."""
        if self._direct is not None and native_surfaces.available():
            return self._direct.faces(rays)
        array = rays.numpy()
        faces = self._embree.scene.run(array[:, :3], array[:, 3:])
        return torch.from_numpy(np.asarray(faces, np.int64))

    def embree_faces(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Embree's first face per ray ``(N,)`` int64 (-1 for a miss), nothing else: the
        callers recompute the distance in float64 from the face's plane."""
        o = origins.detach().to(_F64)
        d = directions.detach().to(_F64)
        frame = self.embree_frame
        if frame is None:
            return torch.from_numpy(np.asarray(self._embree.run(o.numpy(), d.numpy()), np.int64))
        # trimesh's conversion, in fewer copies: float32 of (o - origin) * scale and of d.
        origin, scale = frame
        rays = torch.cat([(o - torch.tensor(origin, dtype=_F64)) * scale, d], 1).to(torch.float32)
        return self.embree_faces_in_frame(rays)

    def _native_first_hits(self, origins: torch.Tensor, directions: torch.Tensor) -> Hit | None:
        """:meth:`intersect` by Embree's first faces, the rays converted to its frame and the
        hits completed (distance from the face's plane, normal, surface) in compiled code;
        ``None`` where the native kernels or Embree's frame are not available."""
        if self.embree_frame is None or not native_surfaces.available():
            return None
        o = origins.detach().to(_F64).contiguous()
        d = directions.detach().to(_F64).contiguous()
        face = self.embree_faces_in_frame(native_surfaces.embree_rays(self, o, d))
        t, normal, surface = native_surfaces.first_hits(self, o, d, face)
        return Hit(t, face >= 0, face, normal, surface)

    def _first_faces(self, origins: torch.Tensor, directions: torch.Tensor):
        """Embree's first face per ray, the distance in float64 from the face's plane (as
        trimesh's own ``planes_lines``); ``(t, face)``, ``inf`` and -1 for a miss."""
        o = origins.detach().to(_F64)
        d = directions.detach().to(_F64)
        face = self.embree_faces(o, d)
        t = torch.full(face.shape, float("inf"), dtype=_F64)
        rows = torch.nonzero(face >= 0).squeeze(1)
        f = face[rows]
        normal = self.face_normals[f]
        cos = dot(d[rows], normal)
        dist = dot(self.triangles[f, 0] - o[rows], normal) / torch.where(
            cos.abs() > 1e-12, cos, 1.0
        )
        grazing = cos.abs() <= 1e-12  # no point on the plane (trimesh drops these too)
        t[rows] = torch.where(grazing, float("inf"), dist)
        face[rows[grazing]] = -1
        return t, face

    def _brute_force(self, origins, directions, chunk_elems: int = 1 << 22):
        """Möller–Trumbore against every face, in chunks of rays; returns ``(t, face)``."""
        v0 = self.triangles[:, 0]
        e1 = self.triangles[:, 1] - v0
        e2 = self.triangles[:, 2] - v0
        n = origins.shape[0]
        t_best = torch.full((n,), float("inf"), dtype=_F64)
        face = torch.full((n,), -1, dtype=torch.long)
        step = max(1, chunk_elems // max(1, v0.shape[0]))
        for start in range(0, n, step):
            o = origins[start : start + step, None]  # (n, 1, 3)
            d = directions[start : start + step, None]
            p = torch.linalg.cross(d.expand(-1, e2.shape[0], 3), e2[None].expand(d.shape[0], -1, 3))
            det = dot(e1, p)  # (n, F)
            inv = 1.0 / torch.where(det.abs() < 1e-14, 1e-14, det)
            s = o - v0
            u = dot(s, p) * inv
            q = torch.linalg.cross(s, e1[None].expand_as(s))
            v = dot(d, q) * inv
            t = dot(e2, q) * inv
            ok = (det.abs() >= 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
            t = torch.where(ok, t, float("inf"))
            best, idx = t.min(-1)
            t_best[start : start + step] = best
            face[start : start + step] = torch.where(torch.isfinite(best), idx, -1)
        return t_best, face

    def occluded(
        self, origins: torch.Tensor, directions: torch.Tensor, t_max: torch.Tensor
    ) -> torch.Tensor:
        """``(N,)`` whether a surface lies on the ray before ``t_max`` (may be ``inf``)."""
        hit = self.intersect(origins, directions)
        return hit.hit & (hit.t < t_max)
