"""Embree called from compiled code: the first faces of a batch of rays without embreex's loop.

embreex's ``EmbreeScene.run`` sets up and traces one ray at a time in Cython; the same Embree
(the ``libembree4`` library embreex ships) called from ``csrc/surface_kernels.c`` traces the same
rays about a quarter faster. :class:`EmbreeFaces` builds its own Embree scene of the mesh in the
frame trimesh builds embreex's in (float32 ``(v - origin) * scale``, the same robust flag), so
the faces are those of :meth:`MeshIntersector.embree_faces_in_frame
<nerf.reference.intersect.MeshIntersector.embree_faces_in_frame>` (held to them by
``tests/test_reference_native_surfaces.py``). Where the library is not Embree 4 from embreex's
wheel, or the kernels are not available, :func:`build` returns ``None`` and embreex traces
(``NERF_EMBREE_DIRECT=0`` asks for that).

The scene is built with the intersector, in the process that builds the scene (the dataset
writer's parent, before its render workers fork); the workers only trace.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import weakref

import numpy as np
import torch

from . import native_surfaces

__all__ = ["EmbreeFaces", "build"]

_P = ctypes.c_void_p
_FUNCTIONS = (
    "rtcNewDevice", "rtcNewScene", "rtcSetSceneFlags", "rtcNewGeometry",
    "rtcSetNewGeometryBuffer", "rtcCommitGeometry", "rtcAttachGeometry", "rtcReleaseGeometry",
    "rtcCommitScene", "rtcIntersect1", "rtcReleaseScene", "rtcReleaseDevice", "rtcGetDeviceError",
)  # fmt: skip
_VERSION_MAJOR = 1  # RTC_DEVICE_PROPERTY_VERSION_MAJOR


class _Api(ctypes.Structure):
    """The C ``EmbreeApi``: Embree's functions, in the struct's order."""

    _fields_ = [(name, _P) for name in _FUNCTIONS]


def _library() -> ctypes.CDLL | None:
    """embreex's own ``libembree4`` (already loaded by embreex), or ``None``."""
    try:
        import embreex
    except ImportError:
        return None
    folder = os.path.join(os.path.dirname(os.path.dirname(embreex.__file__)), "embreex.libs")
    found = sorted(glob.glob(os.path.join(folder, "libembree4*.so*")))
    if len(found) != 1:
        return None
    try:
        return ctypes.CDLL(found[0])
    except OSError:
        return None


def _major_version(library: ctypes.CDLL) -> int | None:
    """The major version the library reports of itself (a device made and released)."""
    library.rtcNewDevice.restype = _P
    library.rtcNewDevice.argtypes = [ctypes.c_char_p]
    library.rtcGetDeviceProperty.restype = ctypes.c_ssize_t
    library.rtcGetDeviceProperty.argtypes = [_P, ctypes.c_int]
    library.rtcReleaseDevice.argtypes = [_P]
    device = library.rtcNewDevice(None)
    if not device:
        return None
    try:
        return int(library.rtcGetDeviceProperty(device, _VERSION_MAJOR))
    finally:
        library.rtcReleaseDevice(device)


@functools.cache
def _api() -> _Api | None:
    """The C ``EmbreeApi`` of embreex's library where it is Embree 4 (whose ray structs and
    ``rtcIntersect1`` the kernels are written for), else ``None``."""
    library = _library()
    names = (*_FUNCTIONS, "rtcGetDeviceProperty")
    if library is None or not all(hasattr(library, name) for name in names):
        return None
    if _major_version(library) != 4:
        return None
    return _Api(*(ctypes.cast(getattr(library, name), _P).value for name in _FUNCTIONS))


class EmbreeFaces:
    """An Embree scene of ``vertices (V, 3)`` float32 (already in Embree's frame) and ``faces
    (F, 3)``, traced from compiled code; :attr:`scene` is ``None`` where it could not be
    built."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._kernels = native_surfaces._get()
        self._api, self.scene = _api(), None
        if self._kernels is None or self._api is None:
            return
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        device = _P()
        scene = self._kernels.nerf_embree_scene(
            ctypes.byref(self._api), len(v), v.ctypes.data, len(f), f.ctypes.data,
            ctypes.byref(device),
        )  # fmt: skip
        self.scene = scene
        if scene is not None:  # released with the intersector (the system frees it at exit)
            release = weakref.finalize(
                self, _release, self._kernels, self._api, scene, device.value
            )
            release.atexit = False

    def faces(self, rays: torch.Tensor) -> torch.Tensor:
        """First faces ``(N,)`` int64 (-1 for none) of ``rays (N, 6)`` float32 in the frame."""
        if rays.ndim != 2 or rays.shape[1] != 6 or rays.device.type != "cpu":
            raise ValueError(
                f"rays must be (N, 6) on the CPU, got {tuple(rays.shape)} on {rays.device}"
            )
        rays = rays.to(torch.float32).contiguous()
        face = torch.empty(rays.shape[0], dtype=torch.int64)
        self._kernels.nerf_embree_faces(
            ctypes.byref(self._api), self.scene, rays.shape[0], rays.data_ptr(), face.data_ptr()
        )
        return face


def _release(kernels, api, scene, device) -> None:
    kernels.nerf_embree_release(ctypes.byref(api), scene, device)


def build(intersector) -> EmbreeFaces | None:
    """An :class:`EmbreeFaces` of ``intersector``'s mesh in its Embree frame, or ``None`` where
    that is not available (no frame, no kernels, not embreex's Embree 4, or
    ``NERF_EMBREE_DIRECT=0``). Called where the intersector is built, so that render workers
    forked afterwards only trace."""
    frame = intersector.embree_frame
    if os.environ.get("NERF_EMBREE_DIRECT", "1") == "0" or frame is None:
        return None
    if not native_surfaces.available() or _api() is None:
        return None
    origin, scale = frame
    mesh = intersector.mesh
    v = (np.asarray(mesh.vertices, np.float64) - np.asarray(origin, np.float64)) * scale
    built = EmbreeFaces(v.astype(np.float32), np.asarray(mesh.faces, np.int64))
    return built if built.scene is not None else None
