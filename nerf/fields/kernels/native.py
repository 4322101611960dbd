"""Native CPU kernels for the fused MLP, compiled from C on first use.

The fused NeRF MLP (:mod:`nerf.fused`) spends its time outside the matrix products in a few
elementwise passes that PyTorch runs slowly in bfloat16 (measured on 65,536 x 128, 2 cores: 2.6 ms
for ``threshold_backward`` in isolation, 4-8 ms inside a training step, against 0.75 ms to copy
the same tensor). ``csrc/mlp_kernels.c`` does that work in one pass each:

* :func:`relu_grad_colsum`: the ReLU backward, in place, and the bias gradient (column sums),
  optionally with a one-output head's gradient folded in;
* :func:`frequency_encode`: the positional encoding written straight into a bfloat16 matrix;
* :func:`relu_` and :func:`row_dot`: an in-place bfloat16 ReLU and a one-output linear layer;
* :func:`amx_run`: a whole MLP, forward or backward, tile by tile on AMX (:mod:`nerf.tiled`),
  where the CPU has AMX-BF16 (``NERF_AMX=0`` switches it off).

The C file is compiled once per machine (C compiler, flags, CPU and source hash) into a cache
folder -- ``$NERF_CACHE_DIR``, else ``$XDG_CACHE_HOME/nerf``, else ``~/.cache/nerf`` -- with
``-O3 -march=native`` (AVX-512 where the CPU has it) and GCC's OpenMP, whose runtime (libgomp)
resolves to the one PyTorch already loaded, so both share one thread pool. Where there is no GCC
(clang links a second OpenMP runtime, whose spinning workers would compete with PyTorch's), no
OpenMP PyTorch, or ``NERF_NATIVE=0`` is set, :func:`available` is false and callers use PyTorch
ops, which compute the same values (``tests/test_native.py``).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = [
    "AmxBuffer",
    "AmxLayer",
    "amx_available",
    "amx_enabled",
    "amx_library",
    "amx_run",
    "available",
    "enabled",
    "frequency_encode",
    "relu_",
    "relu_grad_colsum",
    "row_dot",
]

_SOURCE = Path(__file__).with_name("csrc") / "mlp_kernels.c"
_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_tried = False


def _cache_dir() -> Path:
    if os.environ.get("NERF_CACHE_DIR"):
        return Path(os.environ["NERF_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"  # RuntimeError: no home
    return Path(base) / "nerf"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _openmp_pytorch() -> bool:
    return "OpenMP" in torch.__config__.parallel_info().split("ATen parallel backend:")[-1]


def _compile_flags() -> list[str]:
    # On x86, -march=native brings AVX-512 where the CPU has it; GCC then still prefers 256-bit
    # vectors unless told otherwise.
    x86 = platform.machine() in ("x86_64", "AMD64")
    arch = ["-march=native", "-mprefer-vector-width=512"] if x86 else []
    return ["-O3", *arch, "-fopenmp", "-fPIC", "-ffast-math"]


_LINK_FLAGS = ["-shared", "-fopenmp", "-lm"]


def _compile(compiler: list[str], target: Path) -> None:
    """Compile, then link without ``-ffast-math`` (linking with it would set flush-to-zero for
    the whole process); the object is built with it so that ``sinf``/``cosf`` vectorise."""
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        obj, lib = Path(tmp) / "kernels.o", Path(tmp) / "kernels.so"
        subprocess.run(
            [*compiler, *_compile_flags(), "-c", str(_SOURCE), "-o", str(obj)],
            check=True,
            capture_output=True,
        )
        subprocess.run(
            [*compiler, str(obj), "-o", str(lib), *_LINK_FLAGS], check=True, capture_output=True
        )
        os.replace(lib, target)  # atomic: concurrent processes never load a half-written file


def _warn(reason: str) -> None:
    warnings.warn(
        f"native MLP kernels unavailable ({reason}); using PyTorch ops",
        RuntimeWarning,
        stacklevel=4,
    )


def _compiler() -> tuple[list[str], str] | None:
    """The C compiler's command (``$CC`` may carry arguments, e.g. ``ccache gcc``) and its
    ``--version`` text; ``None`` where there is none that works."""
    command = shlex.split(os.environ.get("CC", ""))
    if not command:
        found = shutil.which("gcc") or shutil.which("cc")
        if found is None:
            return None
        command = [found]
    try:
        version = subprocess.run(
            [*command, "--version"], capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        _warn(f"C compiler {' '.join(command)!r} does not run: {error}")
        return None
    return command, version


def _load() -> ctypes.CDLL | None:
    if os.environ.get("NERF_NATIVE", "1") == "0" or not _openmp_pytorch():
        return None
    found = _compiler()
    if found is None or not _SOURCE.exists():
        return None
    compiler, version = found
    if "clang" in version.lower():
        _warn(f"{' '.join(compiler)} is clang, whose OpenMP runtime is not PyTorch's; set CC=gcc")
        return None
    key = hashlib.sha256(
        "\0".join(
            [_SOURCE.read_text(), *compiler, version, *_compile_flags(), *_LINK_FLAGS, _cpu_flags()]
        ).encode()
    ).hexdigest()[:16]
    try:
        target = _cache_dir() / f"mlp_kernels-{key}.so"
    except RuntimeError as error:  # no home directory and no cache variable
        _warn(f"no cache folder: {error}; set NERF_CACHE_DIR")
        return None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            _compile(compiler, target)
        try:
            library = ctypes.CDLL(str(target))
        except OSError:  # a damaged cache entry: build it once more
            _compile(compiler, target)
            library = ctypes.CDLL(str(target))
    except (OSError, subprocess.CalledProcessError) as error:
        detail = getattr(error, "stderr", b"") or b""
        detail = detail.decode(errors="replace").strip().splitlines()
        _warn(detail[-1] if detail else str(error))
        return None
    i64, i32, ptr = ctypes.c_int64, ctypes.c_int, ctypes.c_void_p
    for name in ("nerf_relu_grad_colsum_bf16", "nerf_relu_grad_colsum_f32"):
        getattr(library, name).argtypes = [ptr, ptr, ptr, i64, i64, i32, ptr, ptr, ptr]
        getattr(library, name).restype = i32
    library.nerf_relu_bf16.argtypes = [ptr, i64, i32]
    library.nerf_row_dot_bf16.argtypes = [ptr, ptr, ctypes.c_float, ptr, i64, i64, i32]
    library.nerf_frequency_encode.argtypes = [ptr, ptr, ptr, i64, i64, i64, i32, i32, i64, i32]
    library.nerf_frequency_encode.restype = i32
    library.nerf_amx_init.restype = i32
    for name in ("nerf_amx_forward", "nerf_amx_backward"):
        getattr(library, name).argtypes = [ptr, i32, ptr, i32, i64, i64, i32]
        getattr(library, name).restype = i32
    return library


def _get() -> ctypes.CDLL | None:
    global _library, _tried
    if _off["native"]:
        return None
    if not _tried:
        with _lock:
            if not _tried:
                _library = _load()
                _tried = True
    return _library


_off = {"native": False, "amx": False}  # switched off by enabled() / amx_enabled()


@contextlib.contextmanager
def _switch(name: str, flag: bool):
    before, _off[name] = _off[name], not flag
    try:
        yield
    finally:
        _off[name] = before


def enabled(flag: bool):
    """Use the native kernels (where available) inside the block, or PyTorch ops only."""
    return _switch("native", flag)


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
    partial = torch.zeros(threads, c)
    r = w = head_partial = None
    if head is not None:
        r = head[0].detach().float().reshape(n).contiguous()
        w = head[1].detach().float().reshape(c).contiguous()
        head_partial = torch.zeros(threads, c)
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
    return grad, partial.sum(0), None if head_partial is None else head_partial.sum(0)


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
    of ``dtype`` (``i = include_input``; layout of :class:`~nerf.encoding.PositionalEncoding`),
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


class AmxBuffer(ctypes.Structure):
    """One matrix of a tiled network (``nerf_amx_buffer`` in ``csrc/mlp_kernels.c``)."""

    _fields_ = [
        ("width", ctypes.c_int32),
        ("is_f32", ctypes.c_int32),
        ("data", ctypes.c_void_p),
        ("grad", ctypes.c_void_p),
    ]


class AmxLayer(ctypes.Structure):
    """One linear layer of a tiled network (``nerf_amx_layer`` in ``csrc/mlp_kernels.c``)."""

    _fields_ = [
        ("out", ctypes.c_int32),
        ("n_out", ctypes.c_int32),
        ("relu", ctypes.c_int32),
        ("n_in", ctypes.c_int32),
        ("inputs", ctypes.c_int32 * 2),
        ("wf", ctypes.c_void_p * 2),
        ("wb", ctypes.c_void_p * 2),
        ("bias", ctypes.c_void_p),
        ("grad_w", ctypes.c_void_p * 2),
        ("grad_b", ctypes.c_void_p),
    ]


_amx_ready: bool | None = None


def amx_enabled(flag: bool):
    """Use the tiled AMX pass (where available) inside the block, or the layer-at-a-time one."""
    return _switch("amx", flag)


def amx_available() -> bool:
    """Whether the tiled AMX network pass (:mod:`nerf.tiled`) can run: the kernels are loaded,
    were compiled for a CPU with AMX-BF16, the Linux kernel grants the tile state, and
    ``NERF_AMX`` is not ``0``."""
    global _amx_ready
    library = _get()
    if library is None or _off["amx"] or os.environ.get("NERF_AMX", "1") == "0":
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


AMX_OUT_OF_MEMORY, AMX_BAD_TABLE = -1, -2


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
