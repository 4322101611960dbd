"""The reference renderer's native volume walks: the Python side of ``csrc/volume_kernels.c``.

Two routines of the renderer walk a ray cell by cell, and in PyTorch each cell costs every
unfinished ray a few dozen small tensor operations (the per-operation overhead that dominated the
profile of volumetric scenes). Here a ray walks its cells in compiled scalar code:

* :func:`march`: :meth:`MajorantGrid.march <nerf.reference.majorant.MajorantGrid.march>`, the DDA
  of free-flight sampling, ratio tracking and majorant optical depths, for every medium kind and
  tracker (it only reads the scene's majorant grid);
* :func:`grid_primary`: :func:`~nerf.reference.integrators.exact_primary` where the scene's only
  medium is a :class:`~nerf.reference.grid.GridMedium` (the baked clouds): the exact alpha and
  the expected depth of the primary rays, the cubic of each cell integrated in closed form;
* :func:`flights` and :func:`ratio_tracking`: delta, spectral and decomposition tracking and
  ratio tracking of :mod:`nerf.reference.tracking` where every medium has a C form (homogeneous
  media, grids);
* :func:`gradient_noise`: the procedural textures' Perlin noise, bit for bit.

The library is compiled on first use into the kernels' cache (as
:func:`nerf.fields.kernels.build.compile_library` does for the MLP kernels), without
``-ffast-math`` and without fused multiply-adds. Where it cannot be built (no C compiler), or where ``NERF_NATIVE_REFERENCE=0``,
:func:`available` is false, a one-line warning says why (once), and the callers use their
PyTorch code, which computes the same values (``tests/test_reference_native.py``).
"""

from __future__ import annotations

import ctypes
import itertools
import os
import threading
import warnings
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from nerf.fields.kernels import build

__all__ = [
    "SOURCE",
    "available",
    "disabled",
    "flights",
    "gradient_noise",
    "grid_primary",
    "load_library",
    "march",
    "ratio_tracking",
]

SOURCE = Path(__file__).with_name("csrc") / "volume_kernels.c"
_ABI = 4

_lock = threading.Lock()
_libraries: dict[str, ctypes.CDLL | None] = {}  # by stem: loaded, or None after a failure
_off = 0  # nesting depth of `disabled()`

_P = ctypes.c_void_p
_I = ctypes.c_int64
_D = ctypes.c_double


def _declare(library: ctypes.CDLL) -> None:
    library.nerf_volume_abi.restype = _I
    library.nerf_volume_abi.argtypes = []
    if library.nerf_volume_abi() != _ABI:
        raise build.BuildError(f"ABI {library.nerf_volume_abi()} in C but {_ABI} in Python")
    library.nerf_march.restype = _I
    library.nerf_march.argtypes = [_I, *[_P] * 10]
    library.nerf_grid_primary.restype = _I
    library.nerf_grid_primary.argtypes = [_I, *[_P] * 6, _I, *[_P] * 6]
    library.nerf_flights.restype = _I
    library.nerf_flights.argtypes = [_I, *[_P] * 5, _I, _I, ctypes.c_uint64, *[_P] * 5, _I]
    library.nerf_flights.argtypes += [_P] * 5
    library.nerf_gradient_noise.restype = None
    library.nerf_gradient_noise.argtypes = [_I, _P, _P, _P]
    library.nerf_ratio_tracking.restype = _I
    library.nerf_ratio_tracking.argtypes = [_I, *[_P] * 3, ctypes.c_uint64, _P, _P, _P, _I, _P]


class _Rates(ctypes.Structure):
    """The C ``Rates``: a majorant grid's cell rates, box and DDA settings."""

    _fields_ = [
        ("rate", _P),
        ("r0", _I),
        ("r1", _I),
        ("r2", _I),
        ("bbox_min", _P),
        ("bbox_max", _P),
        ("cell_size", _P),
        ("eps", _D),
        ("max_steps", _I),
    ]


def _rates(grid, rate: torch.Tensor):
    """``(struct, max_steps, tensors)`` for ``grid`` with the cell rates ``rate``; the tensors
    the struct points to must outlive the call."""
    tensors = [_f64(rate), _f64(grid.bbox_min), _f64(grid.bbox_max), _f64(grid.cell_size)]
    r0, r1, r2 = (int(r) for r in grid.resolution)
    max_steps = 4 * (r0 + r1 + r2) + 16
    pointers = [t.data_ptr() for t in tensors]
    struct = _Rates(pointers[0], r0, r1, r2, *pointers[1:], grid._eps, max_steps)
    return struct, max_steps, tensors


def load_library(source: Path, stem: str, declare) -> ctypes.CDLL | None:
    """The compiled ``source`` (built on first use into the kernels' cache as ``stem``, then
    checked by ``declare(library)``), or ``None`` where it cannot be built, within
    :func:`disabled` or with ``NERF_NATIVE_REFERENCE=0``. One warning names the reason."""
    if _off:
        return None
    if stem in _libraries:
        return _libraries[stem]
    with _lock:
        if stem not in _libraries:
            library = None
            if os.environ.get("NERF_NATIVE_REFERENCE", "1") != "0":
                try:
                    with warnings.catch_warnings():  # the build's own (MLP-worded) warnings
                        warnings.simplefilter("ignore")
                        library, _ = build.compile_library(
                            source, stem, ("-fno-fast-math", "-ffp-contract=off")
                        )
                    declare(library)
                except build.BuildError as error:
                    library = None
                    warnings.warn(
                        f"native {stem.replace('_', ' ')} unavailable ({error}); using PyTorch ops",
                        RuntimeWarning,
                        stacklevel=4,
                    )
            _libraries[stem] = library
    return _libraries[stem]


def _get() -> ctypes.CDLL | None:
    return load_library(SOURCE, "volume_kernels", _declare)


def available() -> bool:
    """Whether the kernels are loaded (compiling them on the first call) and not switched off by
    ``NERF_NATIVE_REFERENCE=0``."""
    return _get() is not None


@contextmanager
def disabled() -> Iterator[None]:
    """Within the block the callers use their PyTorch code (for comparisons and benchmarks)."""
    global _off
    _off += 1
    try:
        yield
    finally:
        _off -= 1


def _f64(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float64).contiguous()


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def march(grid, origins, directions, t_start, t_end, tau, rate: torch.Tensor):
    """``(t_hit, hit, cell, optical_depth)`` of :meth:`MajorantGrid.march` through the cell
    rates ``rate (R0, R1, R2)``; ``None`` where the kernels are not available."""
    library = _get()
    if library is None:
        return None
    o, d = _f64(origins), _f64(directions)
    start, end, target = _f64(t_start), _f64(t_end), _f64(tau)
    rates, max_steps, _keep = _rates(grid, rate)
    n = o.shape[0]
    t_hit = torch.empty(n, dtype=torch.float64)
    hit = torch.empty(n, dtype=torch.uint8)
    cell = torch.empty(n, dtype=torch.int64)
    depth = torch.empty(n, dtype=torch.float64)
    failed = library.nerf_march(
        n, *map(_ptr, (o, d, start, end, target)), ctypes.byref(rates),
        *map(_ptr, (t_hit, hit, cell, depth)),
    )  # fmt: skip
    if failed:
        raise RuntimeError(f"DDA did not finish after {max_steps} cells for {failed} rays")
    return t_hit, hit.bool(), cell, depth


class _Medium(ctypes.Structure):
    """The C ``Medium`` (``csrc/volume_kernels.c`` documents the fields)."""

    _fields_ = [
        ("kind", _I),
        ("lo", _D * 3),
        ("hi", _D * 3),
        ("values", _D * 9),
        ("shape", _I * 7),
        ("data", _P),
    ]


_MAX_MEDIA = 64
_packed: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""Scene -> its packed media (or ``None``), for as long as the scene lives."""


def _pack_media(scene):
    """The scene's media as a C array (cached per scene, with the node tensors it points to),
    or ``None`` when a medium has no C form (``native_form() is None``: Gaussian mixtures) or
    there are too many."""
    if scene in _packed:
        return _packed[scene]
    media = scene.media
    forms = [m.native_form() for m in media] if 0 < len(media) <= _MAX_MEDIA else [None]
    result = None
    if all(f is not None for f in forms):
        packed = (_Medium * len(media))()
        keep = []
        for c, m, (kind, values, shape, data) in zip(packed, media, forms, strict=True):
            c.kind = kind
            c.lo[:], c.hi[:] = m.bbox_min.tolist(), m.bbox_max.tolist()
            c.values[:] = [float(v) for v in values]
            if data is not None:
                c.shape[:] = [int(v) for v in shape]
                c.data = data.data_ptr()
                keep.append(data)
        result = (packed, keep)
    _packed[scene] = result
    return result


def _scene_walk(scene, origins, directions, t_max):
    """What a walk through the scene's media passes to C: ``(library, media, (o, d, t_max),
    rates, max_steps, tensors to keep alive)``, or ``None`` where there is no native walk."""
    library = _get()
    media = _pack_media(scene) if library is not None else None
    if media is None:
        return None
    rays = (_f64(origins), _f64(directions), _f64(t_max))
    rates, max_steps, keep = _rates(scene.majorant, scene.majorant.majorant)
    return library, media[0], rays, rates, max_steps, keep


def _seed(generator) -> int:
    return int(torch.randint(0, 2**62, (1,), generator=generator))


_MODES = {"delta": 0, "spectral": 1, "decomposition": 2}


def flights(scene, origins, directions, t_max, hero, throughput, mode, absorb_by_weight, generator):
    """``(t, event, weight, emitted, phase_weights)`` of :func:`~nerf.reference.tracking.
    sample_flight` (``mode``: delta, spectral or decomposition tracking; ``throughput (N, 3)``
    is the paths' own, spectral tracking's history); ``None`` where the kernels or the scene's
    media have no native form."""
    walk = _scene_walk(scene, origins, directions, t_max)
    if walk is None:
        return None
    library, packed, (o, d, limit), rates, max_steps, keep = walk
    grid = scene.majorant
    heroes = None if hero is None else hero.to(torch.int64).contiguous()
    history = None
    if mode == "spectral":
        history = torch.ones_like(o) if throughput is None else _f64(throughput)
    control = None
    if mode == "decomposition":  # the residual is marched; the control collision comes first
        rates, max_steps, residual_tensors = _rates(grid, grid.residual)
        control, _, control_tensors = _rates(grid, grid.minorant)
        keep = [*keep, *residual_tensors, *control_tensors]
    majorant, minorant = _f64(grid.majorant), _f64(grid.minorant)
    n, k = o.shape[0], len(scene.media)
    t = torch.empty(n, dtype=torch.float64)
    event = torch.empty(n, dtype=torch.int64)
    weight = torch.empty(n, 3, dtype=torch.float64)
    emitted = torch.empty(n, 3, dtype=torch.float64)
    phase_weights = torch.empty(n, k, dtype=torch.float64)
    failed = library.nerf_flights(
        n, o.data_ptr(), d.data_ptr(), limit.data_ptr(),
        None if heroes is None else heroes.data_ptr(),
        None if history is None else history.data_ptr(),
        _MODES[mode], int(absorb_by_weight), _seed(generator), ctypes.byref(rates),
        None if control is None else ctypes.byref(control), majorant.data_ptr(),
        minorant.data_ptr(), ctypes.addressof(packed), k,
        *map(_ptr, (t, event, weight, emitted, phase_weights)),
    )  # fmt: skip
    if failed:
        raise RuntimeError(f"DDA did not finish after {max_steps} cells for {failed} flights")
    return t, event, weight, emitted, phase_weights


def ratio_tracking(scene, origins, directions, t_max, generator, start=None, residual=False):
    """``(N, 3)`` transmittance of :func:`~nerf.reference.tracking.transmittance` by ratio
    tracking against the full majorant, or (``residual``) decomposition tracking's residual
    ``mu - sigma_c`` with ``sigma_t - sigma_c`` per collision, times ``start (N, 3)`` (default
    1); ``None`` as :func:`flights`."""
    walk = _scene_walk(scene, origins, directions, t_max)
    if walk is None:
        return None
    library, packed, (o, d, limit), rates, max_steps, _keep = walk
    grid = scene.majorant
    control = None
    if residual:
        rates, max_steps, _keep = _rates(grid, grid.residual)
        control = _f64(grid.minorant)
    result = torch.ones(o.shape[0], 3, dtype=torch.float64) if start is None else _f64(start)
    result = result.clone()
    failed = library.nerf_ratio_tracking(
        o.shape[0], o.data_ptr(), d.data_ptr(), limit.data_ptr(), _seed(generator),
        ctypes.byref(rates), None if control is None else control.data_ptr(),
        ctypes.addressof(packed), len(scene.media), result.data_ptr(),
    )  # fmt: skip
    if failed:
        raise RuntimeError(f"DDA did not finish after {max_steps} cells for {failed} shadow rays")
    return result


def gradient_noise(points: torch.Tensor, permutation: torch.Tensor) -> torch.Tensor | None:
    """:func:`nerf.scene.procedural.gradient_noise` (float64, bit for bit) of ``points (..., 3)``
    with the doubled permutation table ``(512,)``; ``None`` where the kernels are not available."""
    library = _get()
    if library is None:
        return None
    flat = _f64(points).reshape(-1, 3).contiguous()
    perm = permutation.to(torch.int64).contiguous()
    out = torch.empty(flat.shape[0], dtype=torch.float64)
    library.nerf_gradient_noise(flat.shape[0], flat.data_ptr(), perm.data_ptr(), out.data_ptr())
    return out.reshape(points.shape[:-1])


_occupancies: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


_BLOCK = 4
"""Cells per axis of the kernel's empty-space blocks (``BLOCK`` in the C source)."""


def _occupancy(medium, nodes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cells, blocks)``: one bit per cell of the grid ``nodes (nx, ny, nz, channels)``, set
    where any of the cell's 8 corners is non-zero in any channel, and one per block of
    ``_BLOCK``^3 cells (the last ones cut at the grid's end), set where any of its cells is
    (x-major, little-endian bits); kept per medium."""
    kept = _occupancies.get(medium)
    if kept is not None and kept[0] is nodes:
        return kept[1]
    nonzero = (nodes != 0).any(-1)
    cx, cy, cz = (s - 1 for s in nonzero.shape)
    cell = torch.zeros(cx, cy, cz, dtype=torch.bool)
    for dx, dy, dz in itertools.product((0, 1), repeat=3):
        cell |= nonzero[dx : dx + cx, dy : dy + cy, dz : dz + cz]
    pad = [(-n) % _BLOCK for n in (cz, cy, cx)]
    padded = torch.nn.functional.pad(cell, (0, pad[0], 0, pad[1], 0, pad[2]))
    bx, by, bz = (s // _BLOCK for s in padded.shape)
    block = padded.reshape(bx, _BLOCK, by, _BLOCK, bz, _BLOCK).any(5).any(3).any(1)

    def pack(bits: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(np.packbits(bits.reshape(-1).numpy(), bitorder="little"))

    packed = pack(cell), pack(block)
    _occupancies[medium] = (nodes, packed)
    return packed


def grid_primary(medium, origins, directions, t0, t1, depth: bool = True, skip_blocks=True):
    """``(transmittance (N, 3), depth_num (N,))`` of :func:`exact_primary` for a scene whose one
    medium is the grid ``medium`` (``depth_num`` ``None`` with ``depth=False``: the
    transmittance alone, in about 40 % of the time); ``None`` where the kernels are not
    available. ``skip_blocks=False`` walks empty blocks cell by cell (for tests)."""
    library = _get()
    if library is None:
        return None
    nodes = medium.extinction_nodes()
    occupied, blocks = _occupancy(medium, nodes)
    if not skip_blocks:
        blocks = torch.full_like(blocks, 255)
    o, d, a, b = _f64(origins), _f64(directions), _f64(t0), _f64(t1)
    shape = torch.tensor(nodes.shape[:3], dtype=torch.int64)
    lo, hi = _f64(medium.bbox_min), _f64(medium.bbox_max)
    n = o.shape[0]
    trans = torch.empty(n, 3, dtype=torch.float64)
    depth_num = torch.empty(n, dtype=torch.float64) if depth else None
    failed = library.nerf_grid_primary(
        n,
        *map(_ptr, (o, d, a, b, nodes, shape)),
        nodes.shape[3],
        *map(_ptr, (lo, hi, occupied, blocks, trans)),
        None if depth_num is None else depth_num.data_ptr(),
    )
    if failed:
        raise RuntimeError(f"the grid walk did not finish for {failed} primary rays")
    return trans, depth_num
