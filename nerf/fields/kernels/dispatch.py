"""Which pass of the NeRF MLP a call runs: the one switch ``field.mlp.kernel``.

``kernel`` (:attr:`~nerf.fields.mlp.NeRFFieldOptions.kernel`) is one of :data:`KERNELS`; a call
runs one of four passes:

* ``module``: the field's plain ``nn.Module`` code (autograd through every op);
* ``torch``: the fused pass (:mod:`~nerf.fields.kernels.fused`), one autograd node, with
  PyTorch elementwise ops;
* ``native``: the same fused pass with the native C elementwise kernels
  (:mod:`~nerf.fields.kernels.native`), layer by layer;
* ``amx``: the whole network tile by tile on AMX (:mod:`~nerf.fields.kernels.tiled`).

The field runs ``module`` whenever the fused passes do not apply (an input needs a gradient, a
parameter is not float32 on the CPU, no points; see
:func:`~nerf.fields.kernels.fused.fused_available`); otherwise :func:`fused_pass` picks.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from nerf.errors import ConfigError
from nerf.fields.kernels import native

__all__ = ["AUTO_MAX_WIDTH", "KERNELS", "check_kernel", "fused_pass", "upgrade_legacy_kernel_keys"]

KERNELS = ("auto", "module", "torch", "native", "amx")
"""The values of ``field.mlp.kernel``."""

AUTO_MAX_WIDTH = 128
"""``kernel: auto`` takes the AMX tiles for networks whose widest layer (``width`` or
``head_width``) is at most this wide. A tile's recomputed activations cost arithmetic that grows
with the width squared while the memory traffic they save grows with the width, so past some
width the layer-by-layer pass wins (``nerf-bench`` compares the two)."""


def check_kernel(kernel: str) -> None:
    """Raise :class:`ValueError` unless ``kernel`` is one of :data:`KERNELS`."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}; got {kernel!r}")


def fused_pass(kernel: str, widest: int, dtype: torch.dtype) -> str:
    """The pass (``torch``, ``native`` or ``amx``) of a call the fused passes apply to.

    Args:
        kernel: ``field.mlp.kernel``, not ``module``.
        widest: the network's widest layer (``max(width, head_width)``).
        dtype: the compute dtype (:func:`~nerf.fields.kernels.fused.compute_dtype`).

    Returns the pass that runs: ``torch`` for ``torch``; ``amx`` under bf16 where the tiles can
    run (:func:`~nerf.fields.kernels.native.amx_available`), for ``amx`` at any width and for
    ``auto`` up to :data:`AUTO_MAX_WIDTH`; otherwise (``native``, and ``auto`` / ``amx`` in
    float32, without AMX or, for ``auto``, wider) the fused pass layer by layer: ``native`` where
    the native kernels compiled, else ``torch``.
    """
    if kernel == "torch":
        return "torch"
    if kernel not in ("auto", "native", "amx"):
        check_kernel(kernel)
        raise ValueError(f"fused_pass takes no kernel {kernel!r}")
    wants_tiles = kernel == "amx" or (kernel == "auto" and widest <= AUTO_MAX_WIDTH)
    if dtype == torch.bfloat16 and wants_tiles and native.amx_available():
        return "amx"
    return "native" if native.available() else "torch"


_LEGACY_TILED = {"auto": "auto", "always": "amx", "never": "native"}
"""``field.mlp.tiled`` of configs written before ``field.mlp.kernel`` -> the kernel it meant."""


def upgrade_legacy_kernel_keys(data: Any) -> Any:
    """Run folders written before ``field.mlp.kernel`` hold ``field.mlp.fused`` (bool) and
    ``field.mlp.tiled`` (``auto | always | never``): the same choice in two keys. They are read
    as the kernel they selected (``fused: false`` -> ``module``), so old runs still evaluate and
    resume; a config that also sets ``kernel`` keeps it. Anything else is left to the loader."""
    field_section = data.get("field") if isinstance(data, Mapping) else None
    mlp = field_section.get("mlp") if isinstance(field_section, Mapping) else None
    if not isinstance(mlp, Mapping) or not ({"fused", "tiled"} & set(mlp)):
        return data
    mlp = dict(mlp)
    fused, tiled = mlp.pop("fused", True), mlp.pop("tiled", "auto")
    if fused not in (True, False) or tiled not in _LEGACY_TILED:
        raise ConfigError(
            "field.mlp.fused / field.mlp.tiled (old configs) must be true/false and "
            f"auto/always/never, got {fused!r} / {tiled!r}; use field.mlp.kernel"
        )
    mlp.setdefault("kernel", _LEGACY_TILED[tiled] if fused else "module")
    return {**data, "field": {**field_section, "mlp": mlp}}
