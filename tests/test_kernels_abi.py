"""The native kernels' ABI: declared once in the C file, read and checked when it loads; and
the fallback to PyTorch ops when there is no library to load."""

import ctypes
import json
import os
import shutil
import subprocess
import sys
import warnings

import pytest

from nerf.fields.kernels import abi, build, native

needs_kernels = pytest.mark.skipif(not native.available(), reason="no C compiler / OpenMP torch")


@needs_kernels
def test_every_function_is_declared_from_the_c_table():
    library = native._get()
    table = abi.parse_functions(library.nerf_abi_functions().decode())
    assert abi.FUNCTIONS <= table.keys()
    for name, (restype, argtypes) in table.items():
        function = getattr(library, name)
        assert function.restype is restype and function.argtypes == argtypes, name
    # What the table says of two signatures, as the C file declares them.
    pointer, i64 = ctypes.c_void_p, ctypes.c_int64
    row_dot = [pointer, pointer, ctypes.c_float, pointer, i64, i64, ctypes.c_int]
    assert table["nerf_row_dot_bf16"] == (ctypes.c_int, row_dot)
    assert table["nerf_amx_init"] == (ctypes.c_int, [])


def test_the_function_table_parser():
    text = "int64_t|f|(const float *, int64_t, int)\nvoid|g|(void)\nconst char *|h|(double)\n"
    assert abi.parse_functions(text) == {
        "f": (ctypes.c_int64, [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int]),
        "g": (None, []),
        "h": (ctypes.c_char_p, [ctypes.c_double]),
    }
    with pytest.raises(RuntimeError, match="C type"):
        abi.parse_functions("int|f|(size_t)")
    with pytest.raises(RuntimeError, match="malformed"):
        abi.parse_functions("int f (int)")


@needs_kernels
def test_the_mirrors_match_the_c_layout_and_a_drift_is_named():
    table = abi.layout(native._get())
    abi.check_layout(table, abi.MIRRORS, abi.CONSTANTS)  # the shipped mirrors agree
    assert table["nerf_amx_layer"][""][0] == ctypes.sizeof(abi.AmxLayer)

    class Wider(ctypes.Structure):  # width as int64: every later field moves
        _fields_ = [("width", ctypes.c_int64), *abi.AmxBuffer._fields_[1:]]

    with pytest.raises(RuntimeError, match="nerf_amx_buffer: field width"):
        abi.check_layout(table, {"nerf_amx_buffer": Wider}, {})

    class Short(ctypes.Structure):  # the last field forgotten
        _fields_ = abi.AmxLayer._fields_[:-1]

    with pytest.raises(RuntimeError, match="nerf_amx_layer: field grad_b"):
        abi.check_layout(table, {"nerf_amx_layer": Short}, {})

    class Swapped(ctypes.Structure):  # two fields of one size in the wrong order
        _fields_ = [abi.AmxBuffer._fields_[i] for i in (1, 0, 2, 3)]

    with pytest.raises(RuntimeError, match="nerf_amx_buffer: field width"):
        abi.check_layout(table, {"nerf_amx_buffer": Swapped}, {})
    with pytest.raises(RuntimeError, match="constant AMX_BAD_TABLE"):
        abi.check_layout(table, {}, {"AMX_BAD_TABLE": -3})


@needs_kernels
def test_the_scratch_size_comes_from_the_kernel():
    library = native._get()
    assert library.nerf_relu_grad_colsum_partial_floats(128, 3) == 3 * 128
    assert library.nerf_relu_grad_colsum_partial_floats(0, 3) == -1


def _load_warning(monkeypatch, **patches):
    for name, value in patches.items():
        monkeypatch.setattr(abi, name, value)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        library = build.load()
    assert library is None
    assert len(caught) == 1 and caught[0].category is RuntimeWarning
    message = str(caught[0].message)
    assert (
        message.startswith("native MLP kernels unavailable (ABI mismatch") and "\n" not in message
    )
    return message


@needs_kernels
def test_a_library_of_another_abi_is_not_used(monkeypatch):
    version = abi.ABI_VERSION
    message = _load_warning(monkeypatch, ABI_VERSION=version + 1)
    assert f"ABI version {version} in C but {version + 1} in Python" in message

    class Narrow(ctypes.Structure):
        _fields_ = [("width", ctypes.c_int16), *abi.AmxBuffer._fields_[1:]]

    message = _load_warning(monkeypatch, ABI_VERSION=version, MIRRORS={"nerf_amx_buffer": Narrow})
    assert "nerf_amx_buffer: field width" in message


# Loads the kernels (or fails to) and runs the default field; prints whether the kernels are
# available, the warnings' messages, and whether the field's outputs equal kernel: torch's.
_FALLBACK = """
import json, warnings
import torch
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from nerf.fields.kernels import native
    available = native.available()
from nerf import NeRFField, NeRFFieldOptions
field = NeRFField(NeRFFieldOptions(depth=2, width=16, skips=[], head_width=8))
x, d = torch.rand(50, 3), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
rgb, sigma = field(x, d)
field.options.kernel = "torch"
rgb_t, sigma_t = field(x, d)
same = torch.equal(rgb, rgb_t) and torch.equal(sigma, sigma_t)
print(json.dumps([available, [(w.category.__name__, str(w.message)) for w in caught], same]))
"""


def _fallback(tmp_path, compiler: str):
    env = {**os.environ, "NERF_CACHE_DIR": str(tmp_path / "cache"), "CC": compiler}
    out = subprocess.run(
        [sys.executable, "-c", _FALLBACK], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_a_missing_compiler_leaves_pytorch_ops_with_one_warning(tmp_path):
    available, caught, same = _fallback(tmp_path, "/nonexistent/cc")
    assert not available and same  # the fused pass runs on PyTorch ops, as kernel: torch does
    assert len(caught) == 1 and caught[0][0] == "RuntimeWarning"
    message = caught[0][1]
    assert "/nonexistent/cc" in message and "\n" not in message
    assert message.startswith("native MLP kernels unavailable")


def test_a_failing_compilation_leaves_pytorch_ops_with_one_warning(tmp_path):
    compiler = tmp_path / "broken-cc"
    compiler.write_text(
        "#!/bin/sh\n"
        'if [ "$1" = --version ]; then echo "gcc (broken) 1.0"; exit 0; fi\n'
        'echo "broken-cc: error: this compiler compiles nothing" >&2\n'
        "exit 1\n"
    )
    compiler.chmod(0o755)
    available, caught, same = _fallback(tmp_path, str(compiler))
    assert not available and same
    assert len(caught) == 1 and caught[0][0] == "RuntimeWarning"
    assert "this compiler compiles nothing" in caught[0][1] and "\n" not in caught[0][1]
    assert not list((tmp_path / "cache").glob("*.so"))  # nothing half-written was left


_CLANG = """
import json, warnings
import torch
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from nerf.fields.kernels import native
    available = native.available()
from nerf import NeRFField, NeRFFieldOptions
from nerf.fields.hashgrid import HashEncoding
field = NeRFField(NeRFFieldOptions(depth=2, width=16, skips=[], head_width=8))
x, d = torch.rand(50, 3), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
rgb, sigma = field(x, d)
field.options.kernel = "torch"
rgb_t, sigma_t = field(x, d)
encoding = HashEncoding(6, 2, 10, 4, 64)
native_out = encoding(x)
encoding.use_native = False
close = [
    torch.allclose(rgb, rgb_t, atol=1e-5) and torch.allclose(sigma, sigma_t, rtol=1e-4, atol=1e-5),
    torch.allclose(native_out, encoding(x), atol=1e-7),
]
print(json.dumps([available, [str(w.message) for w in caught], close]))
"""


@pytest.mark.skipif(shutil.which("clang") is None, reason="clang is not installed")
def test_the_kernels_build_with_clang_on_gccs_openmp_runtime(tmp_path):
    """CC=clang compiles and loads the kernels (``-fopenmp=libgomp``: PyTorch's runtime, not a
    second thread pool); the MLP's fused pass and the hash encoding then agree with their
    PyTorch-op paths to rounding."""
    env = {**os.environ, "NERF_CACHE_DIR": str(tmp_path / "cache"), "CC": "clang"}
    out = subprocess.run(
        [sys.executable, "-c", _CLANG], env=env, capture_output=True, text=True, check=True
    )
    available, caught, close = json.loads(out.stdout)
    assert available and caught == [] and close == [True, True]
    (library,) = (tmp_path / "cache").glob("mlp_kernels-*.so")
    linked = subprocess.run(["ldd", str(library)], capture_output=True, text=True).stdout
    assert "libgomp" in linked and "libomp." not in linked
