"""Micro-benchmarks: PyTorch's matmul rates, field forward + backward throughput, and the
matrix products of a NeRF MLP's training pass (what the roofline counts).

Timings come from :class:`torch.utils.benchmark.Timer` (``blocked_autorange`` after its warm-up,
at the current thread count, at least :data:`~nerf.bench.repeat.MIN_REPETITIONS` blocks); every
record keeps the median, best and worst time per call. :mod:`nerf.bench.rounds` repeats them in
fresh processes and holds them against the machine's ceilings (:mod:`nerf.bench.roofline`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils import benchmark

from nerf.bench.repeat import MIN_REPETITIONS, spread
from nerf.fields.kernels import native
from nerf.fields.mlp import NeRFField

__all__ = [
    "field_throughput",
    "linear_flops",
    "matmul_rates",
    "mlp_kernels",
    "time_call",
    "training_matmuls",
]


def time_call(
    fn: Callable[[], object], min_run_time: float, repetitions: int = MIN_REPETITIONS
) -> dict[str, float]:
    """Seconds per call of ``fn``: :meth:`torch.utils.benchmark.Timer.blocked_autorange`
    (which warms up while it sizes its blocks) at the current thread count, then more blocks of
    the same size until there are ``repetitions``.

    Args:
        fn: the call to time.
        min_run_time: seconds of measurement at least (at least ``repetitions`` blocks).
        repetitions: timed blocks at least.

    Returns:
        ``{"median", "min", "max": s, "runs": n}``: the median, best and worst time per call
        over the ``n`` timed blocks.
    """
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    measurement = timer.blocked_autorange(min_run_time=min_run_time)
    times = list(measurement.times)
    while len(times) < repetitions:
        times += timer.timeit(measurement.number_per_run).times
    return {**spread(times), "runs": len(times)}


def matmul_rates(
    shapes: Sequence[tuple[int, int, int]], min_run_time: float = 0.3
) -> list[dict[str, Any]]:
    """PyTorch's GFLOP/s of ``(M, K) @ (K, N)`` in fp32 and bf16 (oneDNN; AMX tiles where
    available): the library's speed, a separate figure from the machine's ceiling.

    Args:
        shapes: ``(M, K, N)`` triples.
        min_run_time: seconds of measurement per shape and dtype.

    Returns:
        One record per shape: ``shape`` and per dtype ``fp32_seconds`` / ``bf16_seconds`` (the
        :func:`time_call` spread) and ``fp32_gflops`` / ``bf16_gflops`` (from the median time).
    """
    records = []
    for m, k, n in shapes:
        if min(m, k, n) < 1:
            raise ValueError(f"matmul shapes must be positive, got {(m, k, n)}")
        flops = 2.0 * m * k * n
        record: dict[str, Any] = {"shape": [m, k, n]}
        for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
            a = torch.randn(m, k).to(dtype)
            b = torch.randn(k, n).to(dtype)
            out = torch.empty(m, n, dtype=dtype)
            t = time_call(lambda a=a, b=b, out=out: torch.mm(a, b, out=out), min_run_time)
            record[f"{name}_seconds"] = t
            record[f"{name}_gflops"] = flops / t["median"] / 1e9
        records.append(record)
    return records


def linear_flops(module: nn.Module, n_points: int) -> tuple[float, list[tuple[int, int, int]]]:
    """Forward FLOPs of the ``nn.Linear`` layers of ``module`` on ``n_points`` rows, and their
    ``(M, K, N)`` shapes (each layer counted once: fields call each layer once per point)."""
    shapes = [
        (n_points, m.in_features, m.out_features)
        for m in module.modules()
        if isinstance(m, nn.Linear)
    ]
    return float(sum(2 * m * k * n for m, k, n in shapes)), shapes


def training_matmuls(field: NeRFField, n_points: int) -> list[tuple[int, int, int]]:
    """The ``(M, K, N)`` matrix products of one forward + backward pass of a NeRF MLP over
    ``n_points`` points: per layer the forward ``X W^T`` ``(n, in, out)``, the weight gradient
    ``G^T X`` ``(out, n, in)`` and the input gradient ``G W`` ``(n, out, hidden)`` -- the latter
    only for the hidden-state part of the input, since the encodings need no gradient."""
    width = field.options.width
    layers = []  # (linear, hidden part of its input)
    for i, layer in enumerate(field.trunk):
        layers.append((layer, 0 if i == 0 else width))
    layers.append((field.density_head, width))
    if field.options.view_dependent:
        layers += [(field.feature, width), (field.color_hidden, width)]
        layers.append((field.color_out, field.color_out.in_features))
    else:
        layers.append((field.color_out, width))
    shapes = []
    for layer, hidden in layers:
        k, n = layer.in_features, layer.out_features
        shapes += [(n_points, k, n), (n, n_points, k)]
        if hidden:
            shapes.append((n_points, n, hidden))
    return shapes


def field_throughput(
    field_module: nn.Module,
    n_points: int = 65536,
    *,
    bf16: bool = False,
    min_run_time: float = 2.0,
    aabb: Sequence[float] = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5),
) -> dict[str, Any]:
    """Forward + backward time of a field on ``n_points`` random points and its linear FLOP/s.

    The FLOPs counted are those of the matrix products the pass needs: for a NeRF MLP the
    products of :func:`training_matmuls`, otherwise ``3x`` the forward FLOPs of the linear
    layers (forward, input and weight gradients).

    Args:
        field_module: the field, ``(positions (n, 3), directions (n, 3)) -> (rgb (n, 3),
            sigma (n,))``.
        n_points: points per pass.
        bf16: run the forward under bf16 autocast (as ``train.bf16`` does).
        min_run_time: seconds of measurement (see :func:`time_call`).
        aabb: the box the points are drawn from, ``[x0, y0, z0, x1, y1, z1]``.

    Returns:
        ``seconds`` (the :func:`time_call` spread per pass), ``points_per_second`` and
        ``linear_gflops`` (from the median), ``products`` (the ``(M, K, N)`` products counted),
        and for a NeRF MLP its ``kernel`` option.
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(aabb[:3]), torch.tensor(aabb[3:])
    positions = lo + (hi - lo) * torch.rand(n_points, 3, generator=g)
    directions = F.normalize(torch.randn(n_points, 3, generator=g), dim=-1)

    def step():
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        with autocast:
            rgb, sigma = field_module(positions, directions)
        loss = rgb.float().square().mean() + sigma.float().mean()
        loss.backward()
        field_module.zero_grad(set_to_none=True)

    t = time_call(step, min_run_time)
    if isinstance(field_module, NeRFField):
        products = training_matmuls(field_module, n_points)
    else:  # forward X W^T, weight gradient G^T X, input gradient G W of every layer
        products = [
            shape
            for m, k, n in linear_flops(field_module, n_points)[1]
            for shape in ((m, k, n), (n, m, k), (m, n, k))
        ]
    flops = sum(2.0 * m * k * n for m, k, n in products)
    return {
        "n_points": n_points,
        "bf16": bf16,
        "kernel": field_module.options.kernel if isinstance(field_module, NeRFField) else None,
        "seconds": t,
        "points_per_second": n_points / t["median"],
        "linear_gflops": flops / t["median"] / 1e9 if flops else None,
        "products": [list(shape) for shape in products],
    }


def mlp_kernels() -> list[tuple[bool, str]]:
    """The ``(bf16, field.mlp.kernel)`` variants the field benchmark times on this machine:
    fp32 and bf16 module code, the fused pass with PyTorch's elementwise ops, with the native
    C kernels (where they build) and tile by tile on AMX (where the CPU has it)."""
    variants = [(False, "module"), (True, "module"), (True, "torch")]
    if native.available():
        variants.append((True, "native"))
        if native.amx_available():
            variants.append((True, "amx"))
    return variants
