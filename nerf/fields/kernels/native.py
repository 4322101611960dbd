"""Native CPU kernels for the fused MLP: the Python side of ``csrc/mlp_kernels.c``.

The fused NeRF MLP (:mod:`nerf.fields.kernels.fused`) spends its time outside the matrix
products in a few elementwise passes that PyTorch runs as several passes over memory in bfloat16
(a threshold, a cast, a reduction). The C file does that work in one pass each:

* :func:`relu_grad_colsum`: the ReLU backward, in place, and the bias gradient (column sums),
  optionally with a one-output head's gradient folded in;
* :func:`frequency_encode`: the positional encoding written straight into a bfloat16 matrix;
* :func:`relu_` and :func:`row_dot`: an in-place bfloat16 ReLU and a one-output linear layer;
* :func:`amx_run`: a whole MLP, forward or backward, tile by tile on AMX
  (:mod:`nerf.fields.kernels.tiled`), where the CPU has AMX-BF16 (and ``NERF_AMX`` is not ``0``);
* :func:`hash_encode` and :func:`hash_encode_backward`: the multiresolution hash encoding of
  :mod:`nerf.fields.hashgrid`, without index tensors;
* :func:`vm_products` and :func:`vm_products_backward`: TensoRF's plane-line products of
  :mod:`nerf.fields.factors`, without index tensors;
* :func:`row_sparse_adam_`: lazy Adam over the touched rows of a table in one pass
  (:class:`nerf.train.optim.RowSparseAdam`).

The library is compiled on first use (:mod:`nerf.fields.kernels.build`) and its ABI checked
against the C file's own declaration (:mod:`nerf.fields.kernels.abi`). Where it is not available
(:func:`available` is false) every function here returns ``None`` or does the work with PyTorch
ops, which compute the same values (``tests/test_native.py``). Which pass of the MLP uses these
kernels is ``field.mlp.kernel`` (:class:`~nerf.fields.mlp.NeRFFieldOptions`), not a switch here.
"""

from __future__ import annotations

import ctypes
import os
import threading

import torch

from nerf.fields.kernels import abi, build
from nerf.fields.kernels.abi import AmxBuffer, AmxLayer

__all__ = [
    "AMX_BAD_TABLE",
    "AMX_OUT_OF_MEMORY",
    "AmxBuffer",
    "AmxLayer",
    "amx_available",
    "amx_library",
    "amx_run",
    "available",
    "frequency_encode",
    "hash_encode",
    "hash_encode_backward",
    "relu_",
    "relu_grad_colsum",
    "row_dot",
    "row_sparse_adam_",
    "vm_products",
    "vm_products_backward",
]

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_tried = False


def _get() -> ctypes.CDLL | None:
    global _library, _tried
    if not _tried:
        with _lock:
            if not _tried:
                _library = build.load()
                _tried = True
    return _library


def available() -> bool:
    """Whether the native kernels are compiled and loaded (compiling them on the first call)."""
    return _get() is not None


def _plain(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and t.is_contiguous() and not t.requires_grad


def relu_grad_colsum(
    grad: torch.Tensor,
    output: torch.Tensor | None,
    head: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None:
    """The ReLU backward and the bias gradient of a linear layer in one pass.

    Args:
        grad: ``(n, c)`` contiguous gradient of the layer's output (after the ReLU), bfloat16 or
            float32. Overwritten with the gradient before the ReLU.
        output: ``(n, c)`` the ReLU's output (same dtype), or ``None`` for a layer without ReLU.
        head: ``(r, w)``, float32 ``(n,)`` and ``(c,)``: a one-output linear head reads this
            layer's output with weight ``w`` and receives the gradient ``r``. Its share
            ``r w^T`` is added to ``grad`` before the ReLU, and its weight gradient
            ``r^T output`` is computed in the same pass. Needs ``output``.

    Returns:
        ``(grad_pre, bias_grad, head_weight_grad)``: ``grad`` itself, now the gradient before the
        ReLU; its column sums in float32; ``r^T output`` in float32 (``None`` without ``head``).
        ``None`` (and ``grad`` untouched) where the native kernel does not apply.
    """
    library = _get()
    dtype = grad.dtype
    if not (
        library is not None
        and grad.dim() == 2
        and dtype in (torch.bfloat16, torch.float32)
        and grad.shape[1] > 0
        and _plain(grad)
        and (
            output is None
            or (output.shape == grad.shape and output.dtype == dtype and _plain(output))
        )
        and (head is None or (output is not None and all(t.device.type == "cpu" for t in head)))
    ):
        return None
    n, c = grad.shape
    threads = torch.get_num_threads()
    floats = library.nerf_relu_grad_colsum_partial_floats(c, threads)  # the kernel's layout
    if floats < 0:
        return None
    partial = torch.zeros(floats)
    r = w = head_partial = None
    if head is not None:
        r = head[0].detach().float().reshape(n).contiguous()
        w = head[1].detach().float().reshape(c).contiguous()
        head_partial = torch.zeros(floats)
    kernel = (
        library.nerf_relu_grad_colsum_bf16
        if dtype == torch.bfloat16
        else library.nerf_relu_grad_colsum_f32
    )
    status = kernel(
        grad.data_ptr(),
        None if output is None else output.data_ptr(),
        partial.data_ptr(),
        n,
        c,
        threads,
        *(None, None, None)
        if head is None
        else (r.data_ptr(), w.data_ptr(), head_partial.data_ptr()),
    )
    if status != 0:  # out of memory for the scratch rows, before anything was written
        return None
    # (threads, c) per-thread sums, added here in the order PyTorch adds rows.
    bias = partial.view(-1, c).sum(0)
    return grad, bias, None if head_partial is None else head_partial.view(-1, c).sum(0)


def relu_(x: torch.Tensor) -> torch.Tensor:
    """In-place ReLU; one native pass for contiguous bfloat16 tensors."""
    library = _get()
    if library is None or x.dtype != torch.bfloat16 or not _plain(x):
        return x.relu_()
    library.nerf_relu_bf16(x.data_ptr(), x.numel(), torch.get_num_threads())
    return x


def row_dot(h: torch.Tensor, w: torch.Tensor, bias: torch.Tensor) -> torch.Tensor | None:
    """``h @ w + bias`` in float32 for a bfloat16 ``(n, c)`` ``h``, a ``(c,)`` ``w`` and a
    one-element ``bias`` (a one-output linear layer), or ``None`` where the kernel does not
    apply."""
    library = _get()
    if library is None or h.dtype != torch.bfloat16 or h.dim() != 2 or not _plain(h):
        return None
    n, c = h.shape
    w = w.detach().float().reshape(c).contiguous()
    out = torch.empty(n)
    library.nerf_row_dot_bf16(
        h.data_ptr(),
        w.data_ptr(),
        float(bias.reshape(())),
        out.data_ptr(),
        n,
        c,
        torch.get_num_threads(),
    )
    return out


def frequency_encode(
    x: torch.Tensor,
    frequencies: torch.Tensor,
    include_input: bool,
    dtype: torch.dtype,
    columns: int | None = None,
) -> torch.Tensor | None:
    """NeRF's positional encoding of ``(n, d)`` float32 points as an ``(n, d (i + 2 L))`` matrix
    of ``dtype`` (``i = include_input``; layout of :class:`~nerf.fields.encoding.PositionalEncoding`),
    followed by zero columns up to ``columns`` where given, or ``None`` where the native kernel
    does not apply."""
    library = _get()
    if (
        library is None
        or x.dim() != 2
        or x.dtype != torch.float32
        or dtype not in (torch.bfloat16, torch.float32)
        or not _plain(x)
    ):
        return None
    freqs = frequencies.detach().float().contiguous()
    n, d = x.shape
    width = d * (int(include_input) + 2 * freqs.numel())
    if columns is not None and columns < width:
        return None
    out = torch.empty(n, columns or width, dtype=dtype)
    status = library.nerf_frequency_encode(
        x.data_ptr(),
        out.data_ptr(),
        freqs.data_ptr(),
        n,
        d,
        freqs.numel(),
        int(include_input),
        int(dtype == torch.bfloat16),
        columns or width,
        torch.get_num_threads(),
    )
    return out if status == 0 else None  # out of memory for the kernel's tiles


_HASH_DTYPES = {torch.float32: "f32", torch.float64: "f64"}


def hash_encode(
    unit: torch.Tensor, table: torch.Tensor, levels: torch.Tensor
) -> torch.Tensor | None:
    """The multiresolution hash encoding of ``(n, 3)`` points in the unit cube: ``(n, L F)``
    (level-major), or ``None`` where the native kernel does not apply.

    Args:
        unit: ``(n, 3)`` contiguous points in ``[0, 1]^3``, the table's dtype.
        table: ``(rows, F)`` contiguous feature table (float32 or float64).
        levels: ``(L, 3)`` int64: cells a side, rows and first row of each level's table
            (:class:`nerf.fields.hashgrid.HashEncoding` gives the layout).
    """
    library = _get()
    suffix = _HASH_DTYPES.get(table.dtype)
    if library is None or suffix is None or not _hash_inputs_plain(unit, table, levels):
        return None
    n, n_levels, n_features = unit.shape[0], levels.shape[0], table.shape[1]
    out = torch.empty(n, n_levels * n_features, dtype=table.dtype)
    status = getattr(library, f"nerf_hash_encode_{suffix}")(
        unit.data_ptr(),
        table.data_ptr(),
        out.data_ptr(),
        n,
        levels.data_ptr(),
        n_levels,
        n_features,
        torch.get_num_threads(),
    )
    return out if status == 0 else None


def hash_encode_backward(
    unit: torch.Tensor,
    grad_out: torch.Tensor,
    grad_table: torch.Tensor,
    touched: torch.Tensor | None,
    levels: torch.Tensor,
) -> bool:
    """``grad_table += d(encoding)/d(table)^T grad_out`` in place, and ``touched[rows] = True``
    for every row read (``touched``: ``(rows,)`` bool, or ``None``). Returns whether the native
    kernel ran (``False``: nothing written)."""
    library = _get()
    suffix = _HASH_DTYPES.get(grad_table.dtype)
    if (
        library is None
        or suffix is None
        or not _hash_inputs_plain(unit, grad_table, levels)
        or grad_out.dtype != grad_table.dtype
        or not _plain(grad_out)
        or grad_out.shape != (unit.shape[0], levels.shape[0] * grad_table.shape[1])
        or (touched is not None and (touched.dtype != torch.bool or not _plain(touched)))
    ):
        return False
    status = getattr(library, f"nerf_hash_encode_backward_{suffix}")(
        unit.data_ptr(),
        grad_out.data_ptr(),
        grad_table.data_ptr(),
        None if touched is None else touched.data_ptr(),
        unit.shape[0],
        levels.data_ptr(),
        levels.shape[0],
        grad_table.shape[1],
        torch.get_num_threads(),
    )
    return status == 0


def _vm_inputs_plain(coords, planes, lines, resolution) -> bool:
    tables = (planes, lines)
    return (
        coords.dim() == 2
        and coords.shape[1] == 3
        and _plain(coords)
        and resolution >= 2
        and all(t.dtype == coords.dtype and t.dim() == 2 and _plain(t.detach()) for t in tables)
        and planes.shape == (3 * resolution**2, lines.shape[1])
        and lines.shape[0] == 3 * resolution
    )


def vm_products(
    coords: torch.Tensor, planes: torch.Tensor, lines: torch.Tensor, resolution: int, summed: bool
) -> torch.Tensor | None:
    """TensoRF's plane-line products at points: ``(n, 3, C)``, or with ``summed`` their sum
    ``(n,)``; ``None`` where the native kernel does not apply.

    Args:
        coords: ``(n, 3)`` contiguous points in vertex units, in ``[0, R - 1]`` (the tables'
            dtype, float32 or float64).
        planes: ``(3 R^2, C)`` and lines ``(3 R, C)`` contiguous tables
            (:class:`nerf.fields.factors.VectorMatrixFactors` gives the layout).
        resolution: ``R``.
    """
    library = _get()
    suffix = _HASH_DTYPES.get(planes.dtype)
    if library is None or suffix is None or not _vm_inputs_plain(coords, planes, lines, resolution):
        return None
    n, channels = coords.shape[0], planes.shape[1]
    out = torch.empty((n,) if summed else (n, 3, channels), dtype=planes.dtype)
    pointers = (t.data_ptr() for t in (coords, planes, lines, out))
    status = getattr(library, f"nerf_vm_products_{suffix}")(
        *pointers, n, resolution, channels, int(summed), torch.get_num_threads()
    )
    return out if status == 0 else None


def vm_products_backward(
    coords: torch.Tensor,
    planes: torch.Tensor,
    lines: torch.Tensor,
    grad_out: torch.Tensor,
    grads: tuple[torch.Tensor, torch.Tensor],
    touched: tuple[torch.Tensor, torch.Tensor] | None,
    resolution: int,
    summed: bool,
) -> bool:
    """``grads[0] += d/d planes``, ``grads[1] += d/d lines`` of ``<grad_out, products>`` in
    place, and ``touched[0]`` / ``touched[1]`` (``(rows,)`` bool, or ``None``) set at every row
    read. Returns whether the native kernel ran (``False``: nothing written)."""
    library = _get()
    suffix = _HASH_DTYPES.get(planes.dtype)
    n, channels = coords.shape[0], planes.shape[1]
    tables = (planes, lines)
    if (
        library is None
        or suffix is None
        or not _vm_inputs_plain(coords, planes, lines, resolution)
        or not (grad_out.dtype == planes.dtype and _plain(grad_out))
        or grad_out.shape != ((n,) if summed else (n, 3, channels))
        or not all(
            g.shape == t.shape and g.dtype == t.dtype and _plain(g)
            for g, t in zip(grads, tables, strict=True)
        )
        or not all(
            m.dtype == torch.bool and m.shape == t.shape[:1] and _plain(m)
            for m, t in zip(touched or (), tables, strict=False)
        )
    ):
        return False
    marks = (None, None) if touched is None else (m.data_ptr() for m in touched)
    pointers = (t.data_ptr() for t in (coords, planes, lines, grad_out, *grads))
    status = getattr(library, f"nerf_vm_products_backward_{suffix}")(
        *pointers, *marks, n, resolution, channels, int(summed), torch.get_num_threads()
    )
    return status == 0


def row_sparse_adam_(
    param: torch.Tensor,
    grad: torch.Tensor,
    exp_avg: torch.Tensor,
    exp_avg_sq: torch.Tensor,
    touched: torch.Tensor,
    *,
    step_size: float,
    betas: tuple[float, float],
    eps: float,
    bias2: float,
    weight_decay: float,
) -> bool:
    """Lazy Adam in place on the rows of ``(rows, C)`` float32 tables marked in ``touched``
    (``(rows,)`` bool), their gradient rows and marks zeroed: :class:`RowSparseAdam`'s update
    with ``step_size = lr / (1 - b1^t)`` and ``bias2 = 1 - b2^t``. Returns whether the native
    kernel ran (``False``: nothing written)."""
    library = _get()
    tables = (param, grad, exp_avg, exp_avg_sq)
    if (
        library is None
        or param.dim() != 2
        or touched.dtype != torch.bool
        or touched.shape != param.shape[:1]
        or not touched.is_contiguous()
        or any(
            t.dtype != torch.float32
            or t.shape != param.shape
            or t.device.type != "cpu"
            or not t.is_contiguous()
            for t in tables
        )
    ):
        return False
    hyper = torch.tensor([step_size, *betas, eps, bias2, weight_decay], dtype=torch.float32)
    status = library.nerf_row_sparse_adam_f32(
        *(t.data_ptr() for t in tables),
        touched.data_ptr(),
        param.shape[0],
        param.shape[1],
        hyper.data_ptr(),
        torch.get_num_threads(),
    )
    return status == 0


def _hash_inputs_plain(unit: torch.Tensor, table: torch.Tensor, levels: torch.Tensor) -> bool:
    return (
        unit.dim() == 2
        and unit.shape[1] == 3
        and unit.dtype == table.dtype
        and table.dim() == 2
        and levels.dtype == torch.int64
        and levels.dim() == 2
        and levels.shape[1] == 3
        and _plain(unit)
        and table.device.type == "cpu"
        and table.is_contiguous()
        and _plain(levels)
    )


_amx_ready: bool | None = None


def amx_available() -> bool:
    """Whether the tiled AMX network pass (:mod:`nerf.fields.kernels.tiled`) can run: the
    kernels are loaded, were compiled for a CPU with AMX-BF16, the Linux kernel grants the
    tile state, and the environment does not switch it off (``NERF_AMX=0``, e.g. to stand in
    for a CPU without AMX)."""
    global _amx_ready
    if os.environ.get("NERF_AMX", "").strip() == "0":
        return False
    library = _get()
    if library is None:
        return False
    if _amx_ready is None:
        with _lock:
            if _amx_ready is None:
                _amx_ready = library.nerf_amx_init() == 0
    return _amx_ready


def amx_library() -> ctypes.CDLL | None:
    """The loaded kernels where the tiled AMX pass can run (:func:`amx_available`), else
    ``None``. A pass holds on to it, so that its backward runs what its forward ran."""
    return _get() if amx_available() else None


AMX_OUT_OF_MEMORY = abi.CONSTANTS["AMX_OUT_OF_MEMORY"]
"""Status of :func:`amx_run`: out of memory for its scratch, nothing written."""
AMX_BAD_TABLE = abi.CONSTANTS["AMX_BAD_TABLE"]
"""Status of :func:`amx_run`: the buffer / layer table was declined."""


def amx_run(
    library: ctypes.CDLL,
    backward: bool,
    buffers,
    layers,
    rows: int,
    tile_rows: int,
    threads: int | None = None,
) -> int:
    """Run ``nerf_amx_forward`` / ``nerf_amx_backward`` of ``library`` (:func:`amx_library`) on
    ctypes arrays of :class:`AmxBuffer` and :class:`AmxLayer`. Returns 0,
    :data:`AMX_OUT_OF_MEMORY` (nothing written) or :data:`AMX_BAD_TABLE` (declined)."""
    kernel = library.nerf_amx_backward if backward else library.nerf_amx_forward
    return kernel(
        ctypes.addressof(buffers),
        len(buffers),
        ctypes.addressof(layers),
        len(layers),
        rows,
        tile_rows,
        threads or torch.get_num_threads(),
    )
