"""Compiling and loading the native kernels (``csrc/mlp_kernels.c``).

The C file is compiled once per machine (C compiler, flags, CPU features and source hash) into a
cache folder -- ``$NERF_CACHE_DIR``, else ``$XDG_CACHE_HOME/nerf``, else ``~/.cache/nerf`` -- with
``-O3 -march=native`` (AVX-512 where the CPU has it) and GCC's OpenMP runtime (libgomp), which
resolves to the one PyTorch already loaded, so both share one thread pool. GCC links it with
``-fopenmp``; clang with ``-fopenmp=libgomp`` (its own runtime, libomp, would be a second pool
whose spinning workers compete with PyTorch's). ``$CC`` picks the compiler (default: ``gcc``,
else ``cc``). The compiled library is written atomically, and a cache entry that does not load is
built again. Before anything calls it, :func:`nerf.fields.kernels.abi.bind` checks its ABI
against the Python side.

Where there is no C compiler, no OpenMP PyTorch, the compilation fails (e.g. a clang without
GCC's ``omp.h``) or the ABI disagrees, :func:`load` returns ``None`` with a one-line
:class:`RuntimeWarning` saying why, and callers use PyTorch ops.

:func:`compile_library` is the same build for another C file of the package (the benchmark's
hardware ceilings, ``nerf/bench/csrc/peaks.c``), and :func:`compiler_accepts` asks the compiler
whether it takes a snippet with given flags (e.g. the AMX targets) before a file relies on them.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

from nerf.fields.kernels import abi
from nerf.runtime import cpu_flags

__all__ = ["SOURCE", "BuildError", "compile_library", "compiler_accepts", "load"]

SOURCE = Path(__file__).with_name("csrc") / "mlp_kernels.c"
"""The C source of the kernels."""


def _cache_dir() -> Path:
    if os.environ.get("NERF_CACHE_DIR"):
        return Path(os.environ["NERF_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"  # RuntimeError: no home
    return Path(base) / "nerf"


def _openmp_pytorch() -> bool:
    return "OpenMP" in torch.__config__.parallel_info().split("ATen parallel backend:")[-1]


def _openmp_flag(clang: bool) -> str:
    """GCC's OpenMP runtime, the one PyTorch loads, from either compiler."""
    return "-fopenmp=libgomp" if clang else "-fopenmp"


def _compile_flags(clang: bool = False) -> list[str]:
    # On x86, -march=native brings AVX-512 where the CPU has it; GCC then still prefers 256-bit
    # vectors unless told otherwise.
    x86 = platform.machine() in ("x86_64", "AMD64")
    arch = ["-march=native", "-mprefer-vector-width=512"] if x86 else []
    return ["-O3", *arch, _openmp_flag(clang), "-fPIC", "-ffast-math"]


def _link_flags(clang: bool = False) -> list[str]:
    return ["-shared", _openmp_flag(clang), "-lm"]


def _compile(
    compiler: list[str], source: Path, target: Path, clang: bool, defines: Sequence[str] = ()
) -> None:
    """Compile, then link without ``-ffast-math`` (linking with it would set flush-to-zero for
    the whole process); the object is built with it so that ``sinf``/``cosf`` vectorise."""
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        obj, lib = Path(tmp) / "kernels.o", Path(tmp) / "kernels.so"
        subprocess.run(
            [*compiler, *_compile_flags(clang), *defines, "-c", str(source), "-o", str(obj)],
            check=True,
            capture_output=True,
        )
        subprocess.run(
            [*compiler, str(obj), "-o", str(lib), *_link_flags(clang)],
            check=True,
            capture_output=True,
        )
        os.replace(lib, target)  # atomic: concurrent processes never load a half-written file


def _warn(reason: str) -> None:
    warnings.warn(
        f"native MLP kernels unavailable ({reason}); using PyTorch ops",
        RuntimeWarning,
        stacklevel=5,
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


def _cache_key(
    compiler: list[str],
    version: str,
    clang: bool = False,
    source: Path = SOURCE,
    defines: Sequence[str] = (),
) -> str:
    flags = " ".join(sorted(cpu_flags())) or platform.processor()
    build = [*_compile_flags(clang), *_link_flags(clang), *defines]
    headers = [h.read_text() for h in sorted(source.parent.glob("*.h"))]  # its includes
    parts = [source.read_text(), *headers, *compiler, version, *build, flags]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


class BuildError(RuntimeError):
    """A C file of the package cannot be compiled or loaded here; the message is one line."""


def compiler_accepts(code: str, flags: Sequence[str] = ()) -> bool:
    """Whether the C compiler compiles ``code`` (an object file, thrown away) with ``flags``."""
    found = _compiler()
    if found is None:
        return False
    command, version = found
    clang = "clang" in version.lower()
    with tempfile.TemporaryDirectory() as tmp:
        src, obj = Path(tmp) / "probe.c", Path(tmp) / "probe.o"
        src.write_text(code)
        done = subprocess.run(
            [*command, *_compile_flags(clang), *flags, "-c", str(src), "-o", str(obj)],
            capture_output=True,
        )
    return done.returncode == 0


def compile_library(
    source: Path, stem: str, defines: Sequence[str] = ()
) -> tuple[ctypes.CDLL, Path]:
    """Compile ``source`` once per cache key (as :func:`load` does, ``defines`` such as
    ``-DNAME=1`` added) into ``<cache>/<stem>-<key>.so`` and load it.

    Raises:
        BuildError: no C compiler, no OpenMP PyTorch, no cache folder, or the compilation
            failed (the compiler's last line of output).
    """
    if not _openmp_pytorch():
        raise BuildError("PyTorch is not built with OpenMP")
    found = _compiler()
    if found is None:
        raise BuildError("no C compiler (set CC)")
    compiler, version = found
    clang = "clang" in version.lower()  # also Apple's cc, which is clang
    try:
        key = _cache_key(compiler, version, clang, source, defines)
        target = _cache_dir() / f"{stem}-{key}.so"
    except RuntimeError as error:  # no home directory and no cache variable
        raise BuildError(f"no cache folder: {error}; set NERF_CACHE_DIR") from None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            _compile(compiler, source, target, clang, defines)
        try:
            return ctypes.CDLL(str(target)), target
        except OSError:  # a damaged cache entry: build it once more
            _compile(compiler, source, target, clang, defines)
            return ctypes.CDLL(str(target)), target
    except (OSError, subprocess.CalledProcessError) as error:
        detail = getattr(error, "stderr", b"") or b""
        detail = detail.decode(errors="replace").strip().splitlines()
        raise BuildError(detail[-1] if detail else str(error)) from None


def load() -> ctypes.CDLL | None:
    """Compile (once per cache key) and load the kernels, their ABI checked and their functions
    declared; ``None`` (with a one-line warning where something is wrong) where they cannot be
    used."""
    if not _openmp_pytorch() or not SOURCE.exists():
        return None
    found = _compiler()
    if found is None:
        return None
    try:
        library, target = compile_library(SOURCE, "mlp_kernels")
    except BuildError as error:
        _warn(str(error))
        return None
    try:
        abi.bind(library)
    except RuntimeError as error:
        _warn(f"ABI mismatch with {target.name}: {error}")
        return None
    return library
