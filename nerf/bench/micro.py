"""Micro-benchmarks: the matmul roofline, field forward + backward throughput, and the matrix
products of a NeRF MLP's training pass (what the roofline is measured at).

Timings come from :class:`torch.utils.benchmark.Timer` (``blocked_autorange``, at the current
thread count); every record keeps the median and the best time per call. The best is the figure
least disturbed by other processes on a shared machine, the median the typical one.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils import benchmark

from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.kernels import native
from nerf.fields.mlp import NeRFField, NeRFFieldOptions

__all__ = [
    "field_throughput",
    "linear_flops",
    "matmul_roofline",
    "micro_benchmarks",
    "mlp_kernels",
    "time_call",
    "training_matmuls",
]


def time_call(fn: Callable[[], object], min_run_time: float) -> dict[str, float]:
    """Seconds per call of ``fn``: :meth:`torch.utils.benchmark.Timer.blocked_autorange`
    (which warms up while it sizes its blocks) at the current torch thread count.

    Args:
        fn: the call to time.
        min_run_time: seconds of measurement at least (at least one block is timed).

    Returns:
        ``{"median": s, "min": s, "runs": n}``: the median and the best time per call over the
        ``n`` timed blocks.
    """
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    measurement = timer.blocked_autorange(min_run_time=min_run_time)
    return {
        "median": measurement.median,
        "min": min(measurement.times),
        "runs": len(measurement.times),
    }


def matmul_roofline(
    shapes: Sequence[tuple[int, int, int]], min_run_time: float = 0.3
) -> list[dict[str, Any]]:
    """GFLOP/s of ``(M, K) @ (K, N)`` in fp32 and bf16 (oneDNN; AMX tiles where available).

    Args:
        shapes: ``(M, K, N)`` triples.
        min_run_time: seconds of measurement per shape and dtype.

    Returns:
        One record per shape: ``fp32_gflops`` and ``bf16_gflops`` (from the best time) and
        ``*_gflops_median`` (from the median time).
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
            record[f"{name}_gflops"] = flops / t["min"] / 1e9
            record[f"{name}_gflops_median"] = flops / t["median"] / 1e9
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
        ``seconds`` (median) and ``seconds_min`` (best) per pass, ``points_per_second`` (from the
        median), ``linear_gflops``, and for a NeRF MLP its ``kernel`` option.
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
        flops = sum(2.0 * m * k * n for m, k, n in training_matmuls(field_module, n_points))
    else:
        flops = 3 * linear_flops(field_module, n_points)[0]
    return {
        "n_points": n_points,
        "bf16": bf16,
        "kernel": field_module.options.kernel if isinstance(field_module, NeRFField) else None,
        "seconds": t["median"],
        "seconds_min": t["min"],
        "runs": t["runs"],
        "points_per_second": n_points / t["median"],
        "linear_gflops": flops / t["median"] / 1e9 if flops else None,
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


def micro_benchmarks(
    quick: bool, mlp_options: dict[str, NeRFFieldOptions] | None = None
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The roofline at every matrix product the MLPs' training pass runs, and field timings.

    Args:
        quick: tiny sizes and short measurements (for the test suite).
        mlp_options: the MLPs to time, by name (default: the networks of the ``paper`` and
            ``cpu`` training presets; a tiny one when ``quick``).

    Returns:
        ``(roofline, fields)``: the records of :func:`matmul_roofline` and of
        :func:`field_throughput` (each with its ``name``; MLP records also with the time of their
        matrix products at the bf16 roofline and its fraction of the measured time).
    """
    n = 4096 if quick else 65536
    if mlp_options is None and quick:
        mlp_options = {"mlp 2x32": NeRFFieldOptions(depth=2, width=32, skips=[], head_width=16)}
    elif mlp_options is None:
        from nerf.config import load_config

        mlp_options = {}
        for preset in ("paper", "cpu"):
            options = load_config(preset).field.mlp
            mlp_options[f"mlp {options.depth}x{options.width} ({preset})"] = options
    matmul_time = 0.02 if quick else 0.3
    field_time = 0.02 if quick else 2.0
    products = {}
    for name, options in mlp_options.items():
        products[name] = training_matmuls(NeRFField(dataclasses.replace(options)), n)
    shapes = sorted({shape for shapes_ in products.values() for shape in shapes_})
    roofline_before = matmul_roofline(shapes, matmul_time)
    fields = []
    for name, options in mlp_options.items():
        for bf16, kernel in mlp_kernels():
            torch.manual_seed(0)  # the same weights for every variant
            module = NeRFField(dataclasses.replace(options, kernel=kernel))
            record = field_throughput(module, n, bf16=bf16, min_run_time=field_time)
            fields.append({"name": name, **record})
    res = 24 if quick else 128
    grid = GridField(GridFieldOptions(initial_resolution=res, resolution=res, upsample_steps=[]))
    for bf16 in (False, True):
        record = field_throughput(grid, n, bf16=bf16, min_run_time=field_time)
        fields.append({"name": f"grid {res}^3", **record})
    # The roofline is measured twice, around the field timings, and each shape keeps its best
    # rate: on a shared machine one measurement window can be much slower than the next, which
    # would flatter the fractions below.
    roofline = matmul_roofline(shapes, matmul_time)
    for record, again in zip(roofline, roofline_before, strict=True):
        for key in ("fp32_gflops", "bf16_gflops", "fp32_gflops_median", "bf16_gflops_median"):
            record[key] = max(record[key], again[key])
    best = {tuple(r["shape"]): r["bf16_gflops"] for r in roofline}
    for record in fields:
        if record["name"] in products:
            # The roofline time of the pass: every product at the best bf16 rate of its shape.
            seconds = sum(
                2.0 * m * k * n_ / (best[(m, k, n_)] * 1e9) for m, k, n_ in products[record["name"]]
            )
            record["roofline_seconds"] = seconds
            record["roofline_fraction"] = seconds / record["seconds"]
            record["roofline_fraction_best"] = seconds / record["seconds_min"]
    return roofline, fields
