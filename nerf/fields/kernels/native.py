"""Native CPU kernels for the fused MLP: the Python side of ``csrc/mlp_kernels.c``.

The fused NeRF MLP (:mod:`nerf.fields.kernels.fused`) spends its time outside the matrix
products in a few elementwise passes that PyTorch runs as several passes over memory in bfloat16
(a threshold, a cast, a reduction). The C file does that work in one pass each:

* :func:`relu_grad_colsum`: the ReLU backward, in place, and the bias gradient (column sums),
  optionally with a one-output head's gradient folded in;
* :func:`frequency_encode`: the positional encoding written straight into a bfloat16 matrix;
* :func:`relu_` and :func:`row_dot`: an in-place bfloat16 ReLU and a one-output linear layer;
* :func:`amx_run`: a whole MLP, forward or backward, tile by tile on AMX
  (:mod:`nerf.fields.kernels.tiled`), where the CPU has AMX-BF16.

The library is compiled on first use (:mod:`nerf.fields.kernels.build`) and its ABI checked
against the C file's own declaration (:mod:`nerf.fields.kernels.abi`). Where it is not available
(:func:`available` is false) every function here returns ``None`` or does the work with PyTorch
ops, which compute the same values (``tests/test_native.py``). Which pass of the MLP uses these
kernels is ``field.mlp.kernel`` (:class:`~nerf.fields.mlp.NeRFFieldOptions`), not a switch here.
"""

from __future__ import annotations

import ctypes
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
    "relu_",
    "relu_grad_colsum",
    "row_dot",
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


_amx_ready: bool | None = None


def amx_available() -> bool:
    """Whether the tiled AMX network pass (:mod:`nerf.fields.kernels.tiled`) can run: the
    kernels are loaded, were compiled for a CPU with AMX-BF16, and the Linux kernel grants the
    tile state."""
    global _amx_ready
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
