"""The C kernels' ABI, read from the built library and checked before anything calls it.

``csrc/mlp_kernels.c`` is the one declaration of its ABI (the comment above its
``NERF_EXPORTS`` table says how). This module declares none of it by hand:

* :func:`bind` checks the library's ``nerf_abi_version`` against :data:`ABI_VERSION`, parses the
  function table ``nerf_abi_functions`` exports (``return|name|(arguments)`` lines) and sets every
  function's ctypes ``restype`` and ``argtypes`` from it;
* then checks the ctypes mirrors of the C structures (:class:`AmxBuffer`, :class:`AmxLayer`) and
  the status codes Python tells apart (:data:`CONSTANTS`) against the ``sizeof``, ``offsetof`` and
  values ``nerf_abi_layout`` exports. A mirror that disagrees would let C read or write memory
  that is not where Python put it, so any disagreement raises :class:`RuntimeError` naming the
  structure and field, and the caller does not use that library.

Only the two bootstrap functions, ``nerf_abi_version`` and ``nerf_abi_functions``, are declared
here: the C file keeps their signatures in every ABI version.
"""

from __future__ import annotations

import ctypes
import itertools

__all__ = [
    "ABI_VERSION",
    "CONSTANTS",
    "FUNCTIONS",
    "MIRRORS",
    "AmxBuffer",
    "AmxLayer",
    "bind",
    "check_layout",
    "layout",
    "parse_functions",
]

ABI_VERSION = 1
"""The ``NERF_ABI_VERSION`` of ``csrc/mlp_kernels.c`` this module's mirrors describe."""

FUNCTIONS = frozenset(
    {
        "nerf_abi_layout",
        "nerf_relu_grad_colsum_partial_floats",
        "nerf_relu_grad_colsum_bf16",
        "nerf_relu_grad_colsum_f32",
        "nerf_relu_bf16",
        "nerf_row_dot_bf16",
        "nerf_frequency_encode",
        "nerf_amx_init",
        "nerf_amx_forward",
        "nerf_amx_backward",
        "nerf_hash_encode_f32",
        "nerf_hash_encode_f64",
        "nerf_hash_encode_backward_f32",
        "nerf_hash_encode_backward_f64",
        "nerf_vm_products_f32",
        "nerf_vm_products_f64",
        "nerf_vm_products_backward_f32",
        "nerf_vm_products_backward_f64",
        "nerf_row_sparse_adam_f32",
    }
)
"""The functions Python calls; the library's table must declare every one of them."""

AMX_MAX_INPUTS = 2  # inputs per layer of a tiled network (the arrays in AmxLayer)

CONSTANTS = {"AMX_MAX_INPUTS": AMX_MAX_INPUTS, "AMX_OUT_OF_MEMORY": -1, "AMX_BAD_TABLE": -2}
"""Constants of the C file Python relies on, and their values."""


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
        ("inputs", ctypes.c_int32 * AMX_MAX_INPUTS),
        ("wf", ctypes.c_void_p * AMX_MAX_INPUTS),
        ("wb", ctypes.c_void_p * AMX_MAX_INPUTS),
        ("bias", ctypes.c_void_p),
        ("grad_w", ctypes.c_void_p * AMX_MAX_INPUTS),
        ("grad_b", ctypes.c_void_p),
    ]


MIRRORS: dict[str, type[ctypes.Structure]] = {
    "nerf_amx_buffer": AmxBuffer,
    "nerf_amx_layer": AmxLayer,
}
"""The C structure each ctypes mirror stands for."""

# C field names that are Python keywords or builtins get another name in the mirror.
_RENAMED = {("nerf_amx_layer", "in"): "inputs"}

_SCALARS = {
    "int": ctypes.c_int,
    "int32_t": ctypes.c_int32,
    "int64_t": ctypes.c_int64,
    "float": ctypes.c_float,
    "double": ctypes.c_double,
}


def _ctype(text: str, result: bool):
    """The ctypes type of a C type as the function table spells it: every pointer is a
    ``c_void_p`` (callers pass addresses), except a returned ``const char *`` (text)."""
    spelled = " ".join(text.replace("*", " * ").split())
    if "*" in spelled:
        return ctypes.c_char_p if result and spelled == "const char *" else ctypes.c_void_p
    base = spelled.removeprefix("const ")
    if result and base == "void":
        return None
    if base not in _SCALARS:
        raise RuntimeError(f"the kernels' function table uses a C type this loader lacks: {text!r}")
    return _SCALARS[base]


def parse_functions(table: str) -> dict[str, tuple[object, list]]:
    """``{name: (restype, argtypes)}`` from the text of ``nerf_abi_functions``."""
    functions = {}
    for line in filter(None, table.splitlines()):
        try:
            result, name, arguments = line.split("|")
        except ValueError:
            raise RuntimeError(f"malformed line in the kernels' function table: {line!r}") from None
        arguments = arguments.strip()
        if not (arguments.startswith("(") and arguments.endswith(")")):
            raise RuntimeError(f"malformed arguments in the kernels' function table: {line!r}")
        types = [a.strip() for a in arguments[1:-1].split(",")]
        if types == ["void"]:
            types = []
        functions[name.strip()] = (
            _ctype(result, result=True),
            [_ctype(t, result=False) for t in types],
        )
    return functions


def layout(library: ctypes.CDLL) -> dict[str, dict[str, tuple[int, int]]]:
    """The library's layout table: ``{structure: {field: (offset, size)}}`` in field order, with
    the structure's ``sizeof`` under ``""``, and ``{"constant": {name: (value, 0)}}``."""
    group, name = ctypes.c_char_p(), ctypes.c_char_p()
    value, size = ctypes.c_int64(), ctypes.c_int64()
    table: dict[str, dict[str, tuple[int, int]]] = {}
    index = 0
    while (
        library.nerf_abi_layout(
            index,
            ctypes.addressof(group),
            ctypes.addressof(name),
            ctypes.addressof(value),
            ctypes.addressof(size),
        )
        == 0
    ):
        table.setdefault(group.value.decode(), {})[name.value.decode()] = (value.value, size.value)
        index += 1
    return table


def check_layout(
    table: dict[str, dict[str, tuple[int, int]]],
    mirrors: dict[str, type[ctypes.Structure]] = MIRRORS,
    constants: dict[str, int] = CONSTANTS,
) -> None:
    """Raise :class:`RuntimeError` naming the structure and field (or constant) where the
    ctypes ``mirrors`` or ``constants`` disagree with the C ``table`` (:func:`layout`)."""
    for struct, mirror in mirrors.items():
        fields = dict(table.get(struct, {}))
        if "" not in fields:
            raise RuntimeError(f"the kernels export no layout of struct {struct}")
        c_size = fields.pop("")[0]
        c_names = [_RENAMED.get((struct, f), f) for f in fields]
        py_names = [f[0] for f in mirror._fields_]
        if c_names != py_names:
            c_name, py_name = next(
                pair for pair in itertools.zip_longest(c_names, py_names) if pair[0] != pair[1]
            )
            raise RuntimeError(
                f"struct {struct}: field {c_name or '(none)'} in C where the ctypes mirror "
                f"{mirror.__name__} has {py_name or '(none)'}"
            )
        for (c_field, (offset, size)), py_name in zip(fields.items(), py_names, strict=True):
            descriptor = getattr(mirror, py_name)
            if (descriptor.offset, descriptor.size) != (offset, size):
                raise RuntimeError(
                    f"struct {struct}: field {c_field} at offset {offset}, size {size} in C but "
                    f"{descriptor.offset}, {descriptor.size} in {mirror.__name__}"
                )
        if ctypes.sizeof(mirror) != c_size:
            raise RuntimeError(
                f"struct {struct}: sizeof {c_size} in C but {ctypes.sizeof(mirror)} in "
                f"{mirror.__name__}"
            )
    exported = table.get("constant", {})
    for name, expected in constants.items():
        if name not in exported or exported[name][0] != expected:
            got = exported[name][0] if name in exported else "missing"
            raise RuntimeError(f"constant {name}: {got} in C but {expected} in Python")


def bind(library: ctypes.CDLL) -> None:
    """Check ``library``'s ABI version and layout and declare its functions from its table.

    Raises:
        RuntimeError: another ABI version, a function Python calls missing from the table, a
            type the table uses that ctypes is not told about, or a mirror or constant that
            disagrees with the C file (the message names the structure and field).
    """
    try:
        version_of = library.nerf_abi_version
        table_of = library.nerf_abi_functions
    except AttributeError:
        raise RuntimeError("the library exports no ABI description") from None
    version_of.restype, version_of.argtypes = ctypes.c_int, []
    table_of.restype, table_of.argtypes = ctypes.c_char_p, []
    version = version_of()
    if version != ABI_VERSION:
        raise RuntimeError(f"ABI version {version} in C but {ABI_VERSION} in Python")
    functions = parse_functions(table_of().decode())
    missing = sorted(FUNCTIONS - functions.keys())
    if missing:
        raise RuntimeError(f"the kernels' function table lacks {', '.join(missing)}")
    for name, (restype, argtypes) in functions.items():
        try:
            function = getattr(library, name)
        except AttributeError:
            raise RuntimeError(f"{name} is in the function table but not exported") from None
        function.restype, function.argtypes = restype, argtypes
    check_layout(layout(library), MIRRORS, CONSTANTS)
