"""The reference renderer's native surface vertices: the Python side of ``csrc/surface_kernels.c``.

A surface vertex of the path tracer (the shading frame, one light sample with its BSDF value
and MIS weight, one BSDF sample) costs PyTorch about two hundred small tensor operations on
every live path, and on surface scenes that was most of a view's time once Embree had been
asked for first faces only. :func:`surface_vertex` computes in one compiled pass what
:func:`nerf.reference.vertices.surface_vertex` computes in PyTorch, from the same uniform
numbers (``tests/test_reference_native_surfaces.py`` holds the two to each other). Occlusion
(Embree) and the media's transmittance of the shadow rays stay with the caller.

The library is built on first use like the volume kernels (:func:`nerf.reference.native.
load_library`), switched off with them (``NERF_NATIVE_REFERENCE=0``,
:func:`nerf.reference.native.disabled`).
"""

from __future__ import annotations

import ctypes
import weakref
from pathlib import Path

import torch

from . import native

__all__ = [
    "SOURCE",
    "available",
    "embree_rays",
    "first_hits",
    "hits",
    "medium_vertex",
    "medium_vertex_applies",
    "python_textures",
    "scatter",
    "shadow_add",
    "surface_vertex",
]

SOURCE = Path(__file__).with_name("csrc") / "surface_kernels.c"
_ABI = 2
_KINDS = {"PointLight": 0, "DirectionalLight": 1, "EnvironmentLight": 2, "AreaLights": 3}

_P = ctypes.c_void_p
_I = ctypes.c_int64
_D = ctypes.c_double
_F64 = torch.float64
_packs: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # scene -> its packed structs
_meshes: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # intersector -> its Mesh


class _Lights(ctypes.Structure):
    """The C ``Lights``: the light groups in ``Scene.light_groups()`` order."""

    _fields_ = [
        ("n_groups", _I),
        ("kind", _P),
        ("param", _P),
        ("n_area", _I),
        ("triangles", _P),
        ("cdf", _P),
        ("normals", _P),
        ("emission", _P),
        ("total_area", _D),
    ]


class _Materials(ctypes.Structure):
    """The C ``Materials``: per-surface lobe parameters, constant albedos and checkers."""

    _fields_ = [("specular", _P), ("alpha", _P), ("albedo", _P), ("checker", _P)]


class _Mesh(ctypes.Structure):
    """The C ``Mesh``: the scene's faces (first vertex, normal, surface, emission) and sky."""

    _fields_ = [
        ("triangles", _P),
        ("normals", _P),
        ("surface", _P),
        ("emission", _P),
        ("has_env", _I),
        ("env_top", _D * 3),
        ("env_bottom", _D * 3),
        ("frame_origin", _D * 3),
        ("frame_scale", _D),
    ]


def _declare(library: ctypes.CDLL) -> None:
    library.nerf_surface_abi.restype = _I
    library.nerf_surface_abi.argtypes = []
    if library.nerf_surface_abi() != _ABI:
        raise native.build.BuildError(f"ABI {library.nerf_surface_abi()} in C but {_ABI} in Python")
    library.nerf_surface_vertex.restype = None
    library.nerf_surface_vertex.argtypes = [_I, *[_P] * 7, _D, _P, _P, *[_P] * 8]
    library.nerf_surface_hits.restype = _I
    library.nerf_surface_hits.argtypes = [_I, *[_P] * 11]
    library.nerf_surface_scatter.restype = _I
    library.nerf_surface_scatter.argtypes = [_I, *[_P] * 12, ctypes.c_uint64, _D, _I]
    library.nerf_surface_scatter.argtypes += [_P] * 13
    library.nerf_shadow_add.restype = None
    library.nerf_shadow_add.argtypes = [_I, *[_P] * 8]
    library.nerf_embree_rays.restype = None
    library.nerf_embree_rays.argtypes = [_I, *[_P] * 4]
    library.nerf_first_hits.restype = None
    library.nerf_first_hits.argtypes = [_I, *[_P] * 7]
    library.nerf_medium_vertex.restype = None
    library.nerf_medium_vertex.argtypes = [_I, *[_P] * 3, _I, *[_P] * 9]
    # Embree called from here (native_embree): its EmbreeApi struct comes first.
    library.nerf_embree_scene.restype = _P
    library.nerf_embree_scene.argtypes = [_P, _I, _P, _I, _P, _P]
    library.nerf_embree_faces.restype = None
    library.nerf_embree_faces.argtypes = [_P, _P, _I, _P, _P]
    library.nerf_embree_release.restype = None
    library.nerf_embree_release.argtypes = [_P, _P, _P]


def _get() -> ctypes.CDLL | None:
    return native.load_library(SOURCE, "surface_kernels", _declare)


def available() -> bool:
    """Whether the surface kernels are loaded (compiling them on the first call)."""
    return _get() is not None


def _f64(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(_F64).contiguous()


def _packed(scene):
    """``(lights, materials, tensors)`` of ``scene``, built once per scene and kept on it (the
    tensors the structs point to live as long as the scene)."""
    packed = _packs.get(scene)
    if packed is not None:
        return packed
    groups = scene.light_groups()
    kind = torch.tensor([_KINDS[type(g).__name__] for g in groups], dtype=torch.int64)
    param = torch.zeros(max(len(groups), 1), 6, dtype=_F64)
    for j, light in enumerate(groups):
        name = type(light).__name__
        if name == "PointLight":
            param[j] = torch.cat([light.position, light.intensity])
        elif name == "DirectionalLight":
            param[j] = torch.cat([-light.direction, light.irradiance])
        elif name == "EnvironmentLight":
            param[j] = torch.cat([light.top, light.bottom])
    area = scene.area_lights
    empty = torch.zeros(1, dtype=_F64)
    if area is not None:
        area_tensors = [
            _f64(area.triangles.reshape(-1, 9)), _f64(area.cdf), _f64(area.normals),
            _f64(area.emission),
        ]  # fmt: skip
    else:
        area_tensors = [empty] * 4
    tables = [_f64(scene.surface_specular), _f64(scene.surface_alpha), _f64(scene.surface_albedo)]
    checker = torch.zeros(max(len(scene.surfaces), 1), 7, dtype=_F64)
    for k, surface in enumerate(scene.surfaces):
        spec = getattr(surface.material.albedo, "native_checker", None)
        if spec is not None:
            scale, color_a, color_b = spec
            checker[k] = torch.tensor([scale, *color_a, *color_b], dtype=_F64)
    if not tables[0].numel():  # a scene without surfaces has no hits either
        tables = [empty, empty, torch.zeros(3, dtype=_F64)]
    tables.append(checker)
    tensors = [kind, param, *area_tensors, *tables]
    lights = _Lights(
        len(groups), kind.data_ptr(), param.data_ptr(),
        0 if area is None else int(area.triangles.shape[0]),
        *(t.data_ptr() for t in area_tensors),
        0.0 if area is None else float(area.total_area),
    )  # fmt: skip
    materials = _Materials(*(t.data_ptr() for t in tables))
    mesh = None
    if scene.intersector is not None:
        ix = scene.intersector
        faces = [_f64(ix.triangles), _f64(ix.face_normals), ix.face_surface.to(torch.int64)]
        faces[2] = faces[2].contiguous()
        emission = None if area is None else _f64(area.face_emission)
        tensors += faces + ([] if emission is None else [emission])
        mesh = _mesh(ix, faces, emission, scene.environment)
    packed = (lights, materials, mesh, tensors)
    _packs[scene] = packed
    return packed


def _mesh(intersector, faces, emission=None, env=None) -> _Mesh:
    """The C ``Mesh`` of ``intersector``'s faces ``[triangles, normals, surface]`` (float64,
    float64, int64), with the area lights' ``emission`` and the environment ``env`` if any."""
    top = (0.0, 0.0, 0.0) if env is None else tuple(float(x) for x in env.top)
    bottom = (0.0, 0.0, 0.0) if env is None else tuple(float(x) for x in env.bottom)
    frame_origin, frame_scale = intersector.embree_frame or ((0.0, 0.0, 0.0), 1.0)
    return _Mesh(
        *(t.data_ptr() for t in faces), None if emission is None else emission.data_ptr(),
        int(env is not None), (_D * 3)(*top), (_D * 3)(*bottom),
        (_D * 3)(*frame_origin), frame_scale,
    )  # fmt: skip


def _intersector_mesh(intersector) -> _Mesh:
    """The C ``Mesh`` of ``intersector``'s faces alone, built once and kept on it."""
    packed = _meshes.get(intersector)
    if packed is None:
        faces = [
            _f64(intersector.triangles), _f64(intersector.face_normals),
            intersector.face_surface.to(torch.int64).contiguous(),
        ]  # fmt: skip
        packed = _meshes[intersector] = (_mesh(intersector, faces), faces)
    return packed[0]


def embree_rays(intersector, origin, direction) -> torch.Tensor | None:
    """``(n, 6)`` float32: the rays ``origin, direction (n, 3)`` (float64, contiguous) in the
    frame of ``intersector``'s Embree scene, as trimesh converts them; ``None`` where the kernels
    are not available."""
    library = _get()
    if library is None:
        return None
    out = torch.empty(origin.shape[0], 6, dtype=torch.float32)
    mesh = _intersector_mesh(intersector)
    library.nerf_embree_rays(
        origin.shape[0], _ptr(origin), _ptr(direction), ctypes.byref(mesh), _ptr(out)
    )
    return out


def first_hits(intersector, origin, direction, face):
    """``(t, normal, surface)`` of the rays ``origin, direction (n, 3)`` (float64, contiguous)
    whose first faces Embree found, ``face (n,)`` int64 (set to -1 in place where a ray grazes
    its face's plane): the float64 distance from the face's plane (``inf`` on a miss), the
    face's normal (0 on a miss) and surface index (-1 on a miss)."""
    library = _get()
    n = origin.shape[0]
    t = torch.empty(n, dtype=_F64)
    normal = torch.empty(n, 3, dtype=_F64)
    surface = torch.empty(n, dtype=torch.int64)
    library.nerf_first_hits(
        n, _ptr(origin), _ptr(direction), _ptr(face), ctypes.byref(_intersector_mesh(intersector)),
        _ptr(t), _ptr(normal), _ptr(surface),
    )  # fmt: skip
    return t, normal, surface


def medium_vertex_applies(scene) -> bool:
    """Whether :func:`medium_vertex` computes the medium vertices of ``scene``: the kernels are
    available and every medium's phase function is Henyey-Greenstein."""
    from .phase import HenyeyGreenstein

    media = scene.media
    return bool(media) and available() and all(type(m.phase) is HenyeyGreenstein for m in media)


def medium_vertex(scene, points, wo, weights, u_light, u_phase):
    """The next-event light samples and phase-sampled continuations of medium collisions at
    ``points (n, 3)`` with ``wo`` back along the arriving rays and the media's lobe ``weights
    (n, M)``, from the uniforms ``u_light (n, 4)`` and ``u_phase (n, 3)`` (either may be
    ``None``: its outputs are 0): ``(light_wi, light_distance, contribution, wi, pdf)``, what
    :func:`~nerf.reference.vertices.light_samples` with the phase function and
    :meth:`Scene.phase_sample <nerf.reference.scene.Scene.phase_sample>` give from the same
    numbers (where :func:`medium_vertex_applies`)."""
    library = _get()
    lights = _packed(scene)[0]
    n, m = points.shape[0], len(scene.media)
    g = torch.tensor([medium.phase.g for medium in scene.media], dtype=_F64)
    inputs = [_f64(points), _f64(wo), _f64(weights.reshape(n, m))]
    u_l = None if u_light is None else _f64(u_light)
    u_p = None if u_phase is None else _f64(u_phase)
    outputs = [torch.zeros(n, k, dtype=_F64) for k in (3, 1, 3, 3, 1)]
    library.nerf_medium_vertex(
        n, *map(_ptr, inputs), m, _ptr(g), _ptr(u_l), _ptr(u_p), ctypes.byref(lights),
        *map(_ptr, outputs),
    )  # fmt: skip
    light_wi, distance, contribution, wi, pdf = outputs
    return light_wi, distance[:, 0], contribution, wi, pdf[:, 0]


def surface_vertex(scene, origin, direction, t, normal, surface, albedo, u, eps: float):
    """:func:`nerf.reference.vertices.surface_vertex` in compiled code (``normal`` may be the
    geometric or the shading normal; ``albedo (n, 3)`` the hits' reflectance, or ``None`` for
    the materials' constants): the fields of a :class:`~nerf.reference.vertices.SurfaceVertex`
    in their order, or ``None`` where the kernels are not available."""
    library = _get()
    if library is None:
        return None
    lights, materials, _mesh, _keep = _packed(scene)
    n = origin.shape[0]
    inputs = [_f64(origin), _f64(direction), _f64(t), _f64(normal)]
    surface = surface.to(torch.int64).contiguous()
    rho = None if albedo is None else _f64(albedo)
    uniforms = _f64(u)
    outputs = [torch.empty(n, k, dtype=_F64) for k in (3, 3, 1, 3, 3, 3, 3, 1)]
    library.nerf_surface_vertex(
        n, *(x.data_ptr() for x in inputs), surface.data_ptr(),
        None if rho is None else rho.data_ptr(), uniforms.data_ptr(), float(eps),
        ctypes.byref(materials), ctypes.byref(lights), *(x.data_ptr() for x in outputs),
    )  # fmt: skip
    shadow_o, shadow_d, shadow_t, contribution, next_o, next_d, weight, pdf = outputs
    return shadow_o, shadow_d, shadow_t[:, 0], contribution, next_o, next_d, weight, pdf[:, 0]


# -- the wavefront of a scene without media (nerf.reference.surface_walk) ----------------------


def _ptr(t: torch.Tensor | None):
    return None if t is None else t.data_ptr()


def hits(scene, origin, direction, throughput, prev_pdf, index, face, radiance):
    """``nerf_surface_hits``: adds the light the continuations found to ``radiance (B, 3)``
    (float64, contiguous) and returns ``(t, face, rows)``: distances, faces (-1 on a miss) and
    the rows that hit a surface. ``face``: Embree's first faces (int64, modified in place)."""
    library = _get()
    lights, _materials, mesh, _keep = _packed(scene)
    n = origin.shape[0]
    t = torch.empty(n, dtype=_F64)
    rows = torch.empty(n, dtype=torch.int64)
    count = library.nerf_surface_hits(
        n, *map(_ptr, (origin, direction, throughput, prev_pdf, index, face)),
        ctypes.byref(mesh), ctypes.byref(lights), _ptr(radiance), _ptr(t), _ptr(rows),
    )  # fmt: skip
    return t, face, rows[:count]


def python_textures(scene) -> list[int]:
    """The textured surfaces whose albedo the kernels do not evaluate themselves (all but the
    checkers: a texture exposing ``native_checker = (scale, color_a, color_b)``)."""
    return [
        k for k in scene.textured_surfaces
        if getattr(scene.surfaces[k].material.albedo, "native_checker", None) is None
    ]  # fmt: skip


def scatter(
    scene, rows, origin, direction, throughput, index, t, face, albedo, seed, eps, roulette
):
    """``nerf_surface_scatter``: the vertices of the hit ``rows``, the uniform numbers from a
    stream per path (from ``seed`` and the path's index); returns ``(next, shadow)``: the
    continuing paths ``(origin, direction, throughput, prev_pdf, index, embree)`` and the
    shadow rays ``(origin, direction, t_max, contribution, index, embree)``, ``embree (k, 6)``
    the rays in Embree's frame (:meth:`MeshIntersector.embree_frame`)."""
    library = _get()
    lights, materials, mesh, _keep = _packed(scene)
    m = rows.shape[0]
    nxt = [torch.empty(m, k, dtype=_F64) for k in (3, 3, 3)] + [torch.empty(m, dtype=_F64)]
    nxt += [torch.empty(m, dtype=torch.int64), torch.empty(m, 6, dtype=torch.float32)]
    shadow = [torch.empty(m, k, dtype=_F64) for k in (3, 3)] + [torch.empty(m, dtype=_F64)]
    shadow += [torch.empty(m, 3, dtype=_F64), torch.empty(m, dtype=torch.int64)]
    shadow.append(torch.empty(m, 6, dtype=torch.float32))
    n_shadow = ctypes.c_int64(0)
    kept = library.nerf_surface_scatter(
        m, *map(_ptr, (rows, origin, direction, throughput, index, t, face)),
        ctypes.byref(mesh), ctypes.byref(materials), ctypes.byref(lights), _ptr(albedo),
        None, int(seed), float(eps), int(roulette), *map(_ptr, nxt), *map(_ptr, shadow),
        ctypes.byref(n_shadow),
    )  # fmt: skip
    return [x[:kept] for x in nxt], [x[: n_shadow.value] for x in shadow]


def shadow_add(scene, face, origin, direction, t_max, contribution, index, radiance) -> None:
    """``nerf_shadow_add``: the unoccluded shadow rays' contributions added to ``radiance``."""
    library = _get()
    _lights, _materials, mesh, _keep = _packed(scene)
    library.nerf_shadow_add(
        face.shape[0], *map(_ptr, (face, origin, direction, t_max, contribution, index)),
        ctypes.byref(mesh), _ptr(radiance),
    )  # fmt: skip
