"""The path tracer's wavefront for scenes without media, in compiled code between Embree calls.

Where a scene has surfaces only (no media, no guiding) and both the native surface kernels
(:mod:`nerf.reference.native_surfaces`) and Embree are available, :func:`trace_batch` replaces
the general loop of :mod:`nerf.reference.path_tracing` for a batch of paths. Each bounce is

1. Embree's first faces of the live rays (written by the previous bounce's kernel in Embree's
   float32 frame, so trimesh's per-call conversions are skipped);
2. ``nerf_surface_hits``: the distances (float64, from the faces' planes), the environment and
   area lights found by the continuations with their MIS weights, the rows that hit;
3. the textures of the textured surfaces hit (PyTorch callables, once per vertex), unless
   every texture is a solid checker (``native_checker``), which the kernel evaluates itself;
4. ``nerf_surface_scatter``: next-event estimation, BSDF sampling and Russian roulette of every
   hit, the continuing paths and the shadow rays written compacted; its uniform numbers come
   from a splitmix64 stream per path, seeded per bounce from the render's generator;
5. Embree's first faces of the shadow rays and ``nerf_shadow_add``: the unoccluded ones' light.

It is the general loop's estimator, step for step (the same MIS weights, offsets, shadow-ray
distances and roulette); ``tests/test_reference_native_surfaces.py`` z-tests the two per pixel.
"""

from __future__ import annotations

import torch

from . import native_surfaces
from .vertices import shading_point, surface_albedo

__all__ = ["applies", "trace_batch"]

_F64 = torch.float64


def applies(scene, settings) -> bool:
    """Whether :func:`trace_batch` can trace ``scene`` with these settings."""
    return (
        scene.majorant is None
        and settings.walk is None
        and scene.intersector is not None
        and scene.intersector.has_embree_faces
        and native_surfaces.available()
    )


def trace_batch(scene, origins, directions, settings, first_face=None) -> tuple[torch.Tensor, int]:
    """One batch of paths from the rays ``origins, directions (B, 3)``: their radiance
    ``(B, 3)`` and the number of scattering vertices (``first_face``: Embree's first faces of
    these rays, when known)."""
    b = origins.shape[0]
    radiance = torch.zeros(b, 3, dtype=_F64)
    origin = origins.to(_F64).contiguous()
    direction = directions.to(_F64).contiguous()
    throughput = torch.ones(b, 3, dtype=_F64)
    prev_pdf = torch.zeros(b, dtype=_F64)
    index = torch.arange(b)
    intersector, generator = scene.intersector, settings.generator
    textured = bool(native_surfaces.python_textures(scene))  # checkers are evaluated in C
    # The kernels write the next rays in Embree's own frame too: no per-call conversions.
    in_frame = intersector.embree_frame is not None
    embree_rays = None
    vertices = 0
    for depth in range(settings.max_depth + 1):
        if index.numel() == 0:
            break
        if depth == 0 and first_face is not None:
            face = first_face.to(torch.int64).clone()
        elif depth > 0 and in_frame:
            face = intersector.embree_faces_in_frame(embree_rays)
        else:
            face = intersector.embree_faces(origin, direction)
        t, face, rows = native_surfaces.hits(
            scene, origin, direction, throughput, prev_pdf, index, face, radiance
        )
        if depth == settings.max_depth or rows.numel() == 0:
            break
        vertices += rows.numel()
        albedo = None
        if textured:
            albedo = _albedo(scene, origin[rows], direction[rows], t[rows], face[rows])
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        roulette = depth + 1 >= settings.rr_depth
        paths, shadow = native_surfaces.scatter(
            scene, rows, origin, direction, throughput, index, t, face, albedo, seed,
            settings.eps, roulette,
        )  # fmt: skip
        origin, direction, throughput, prev_pdf, index, embree_rays = paths
        if shadow[0].shape[0]:
            if in_frame:
                shadow_face = intersector.embree_faces_in_frame(shadow[5])
            else:
                shadow_face = intersector.embree_faces(shadow[0], shadow[1])
            native_surfaces.shadow_add(scene, shadow_face, *shadow[:5], radiance)
    return radiance, vertices


def _albedo(scene, origin, direction, t, face) -> torch.Tensor:
    """Reflectance ``(m, 3)`` of the hits (textures evaluated at the points with the shading
    normals, as the general loop's :func:`~nerf.reference.vertices.surface_albedo`)."""
    intersector = scene.intersector
    points, normal = shading_point(origin, direction, t, intersector.face_normals[face])
    surface = intersector.face_surface[face]
    return surface_albedo(scene, surface, points, normal).to(_F64).contiguous()
