"""The NeRF MLP tile by tile on AMX: the whole network, forward and backward, in two native calls.

The layer-at-a-time pass (:mod:`~nerf.fields.kernels.fused`) runs each product at oneDNN's rate
for its shape, but at NeRF's widths every product reads and writes a matrix far larger than the
caches, so memory traffic, not the matrix units, sets its speed. ``nerf_amx_forward`` /
``nerf_amx_backward`` (``csrc/mlp_kernels.c``) instead take :data:`TILE_ROWS` rows at a time
through every layer while they sit in L2, on the CPU's AMX tiles. The forward pass writes only the
network's outputs; the backward pass recomputes a tile's hidden activations where it needs them,
then takes its gradients from the outputs down to the encoding without leaving L2. The trade:
the matrix units have arithmetic to spare, memory bandwidth has not, so recomputing the forward
pass costs less than storing and re-reading the activations for narrow networks (for wide ones
the recomputation dominates; :data:`~nerf.fields.kernels.dispatch.AUTO_MAX_WIDTH`).

It computes what the fused pass computes under bf16 autocast -- bf16 products accumulated in
float32, activations and gradients rounded to bf16 between layers, the density head and the
colour logits in float32 -- for any width, depth and skip layers (widths are zero-padded to
multiples of 32 inside, rows to a multiple of 32). :class:`~nerf.fields.mlp.NeRFField` runs it for
``field.mlp.kernel`` ``amx`` / ``auto`` (:mod:`~nerf.fields.kernels.dispatch`) where
:func:`~nerf.fields.kernels.native.amx_available` (an AMX-BF16 CPU, the native kernels
compiled); ``tests/test_tiled.py`` checks it against float64 module code.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch.autograd.function import once_differentiable

from nerf.fields.kernels import native
from nerf.fields.kernels.layers import density_derivative, linear_layers, parameters

if TYPE_CHECKING:
    from nerf.fields.mlp import NeRFField

__all__ = ["TILE_ROWS", "tiled_density", "tiled_forward"]

TILE_ROWS = 128
"""Rows per tile (a multiple of 32): small enough that one tile's activations, gradients and
weight-gradient partials of a CPU-sized network stay in a core's L2, large enough that the
matrix units see long products (``nerf-bench`` measures the choice)."""

_ALIGN = 32  # AMX tiles: 16 rows x 32 bf16; two tiles per block of output columns


def _padded(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _pack_forward(w: torch.Tensor) -> torch.Tensor:
    """``w`` (N, K) as AMX's B operand of ``x w^T``: ``[N/16][K/32][16][16][2]`` bf16."""
    n, k = w.shape
    return w.view(n // 16, 16, k // 32, 16, 2).permute(0, 2, 3, 1, 4).contiguous()


def _pack_backward(w: torch.Tensor) -> torch.Tensor:
    """``w`` (N, K) as AMX's B operand of ``g w``: ``[K/16][N/32][16][16][2]`` bf16."""
    n, k = w.shape
    return w.view(n // 32, 16, 2, k // 16, 16).permute(3, 0, 1, 4, 2).contiguous()


def _layers(field: NeRFField, density_only: bool = False):
    """The network as ``(output buffer, module, relu, [(input buffer, weight columns)])`` in
    forward order."""
    o = field.options
    enc = field.position_encoding.out_dim
    layers = []
    for i, module in enumerate(field.trunk):
        if i == 0:
            inputs = [("position", slice(0, enc))]
        elif i in field.skips:
            inputs = [(f"h{i - 1}", slice(0, o.width)), ("position", slice(o.width, None))]
        else:
            inputs = [(f"h{i - 1}", slice(None))]
        layers.append((f"h{i}", module, True, inputs))
    last = f"h{o.depth - 1}"
    layers.append(("density", field.density_head, False, [(last, slice(None))]))
    if density_only:
        return layers
    if o.view_dependent:
        layers.append(("feature", field.feature, False, [(last, slice(None))]))
        layers.append(
            (
                "color",
                field.color_hidden,
                True,
                [("feature", slice(0, o.width)), ("direction", slice(o.width, None))],
            )
        )
        layers.append(("logits", field.color_out, False, [("color", slice(None))]))
    else:
        layers.append(("logits", field.color_out, False, [(last, slice(None))]))
    return layers


_OUTPUTS = {"density": 1, "logits": 3}  # float32 network outputs and their columns


class _Network:
    """One call's buffers, packed weights and the ctypes tables that describe them to C."""

    def __init__(self, field: NeRFField, rows: int, density_only: bool = False) -> None:
        self.library = native.amx_library()  # the backward runs what the forward ran
        if self.library is None:
            raise RuntimeError("the tiled AMX pass is not available here")
        self.rows = rows
        self.spec = _layers(field, density_only)
        o = field.options
        widths = {"position": _padded(field.position_encoding.out_dim)}
        if o.view_dependent and not density_only:
            widths["direction"] = _padded(field.direction_encoding.out_dim)
        for name, module, _, _ in self.spec:
            widths[name] = _OUTPUTS.get(name, _padded(module.out_features))
        self.names = list(widths)
        self.index = {name: i for i, name in enumerate(self.names)}
        self.data: dict[str, torch.Tensor | None] = {}
        self.buffers = (native.AmxBuffer * len(self.names))()
        for i, name in enumerate(self.names):
            is_f32 = name in _OUTPUTS
            # Network outputs in memory; encodings filled by encode(); hidden activations in
            # per-thread tile scratch, recomputed tile by tile in the backward pass.
            tensor = torch.empty(rows, widths[name]) if is_f32 else None
            self.data[name] = tensor
            self.buffers[i].width = widths[name]
            self.buffers[i].is_f32 = int(is_f32)
            self.buffers[i].data = None if tensor is None else tensor.data_ptr()
        self.widths = widths
        self.keep: list[torch.Tensor] = []  # packed weights and biases, alive while C reads them
        self.layers = (native.AmxLayer * len(self.spec))()
        for layer, (name, module, relu, inputs) in zip(self.layers, self.spec, strict=True):
            n_out = _padded(module.out_features)
            layer.out, layer.n_out, layer.relu, layer.n_in = (
                self.index[name],
                n_out,
                relu,
                len(inputs),
            )
            weight = module.weight.detach()
            bias = torch.zeros(n_out)
            bias[: module.out_features] = module.bias.detach()
            self.keep.append(bias)
            layer.bias = bias.data_ptr()
            for s, (source, columns) in enumerate(inputs):
                block = weight[:, columns]
                padded = torch.zeros(n_out, widths[source], dtype=torch.bfloat16)
                padded[: block.shape[0], : block.shape[1]] = block
                wf = _pack_forward(padded)
                self.keep.append(wf)
                layer.inputs[s] = self.index[source]
                layer.wf[s] = wf.data_ptr()
                if source not in ("position", "direction"):
                    wb = _pack_backward(padded)
                    self.keep.append(wb)
                    layer.wb[s] = wb.data_ptr()

    def encode(
        self, field: NeRFField, positions: torch.Tensor, directions: torch.Tensor | None
    ) -> bool:
        pairs = [("position", field.position_encoding, positions)]
        if directions is not None and "direction" in self.index:
            pairs.append(("direction", field.direction_encoding, directions))
        for name, encoding, x in pairs:
            encoded = native.frequency_encode(
                x, encoding.frequencies, encoding.include_input, torch.bfloat16, self.widths[name]
            )
            if encoded is None:
                return False
            self.data[name] = encoded
            self.buffers[self.index[name]].data = encoded.data_ptr()
        return True

    def _run(self, backward: bool) -> None:
        status = native.amx_run(
            self.library, backward, self.buffers, self.layers, self.rows, TILE_ROWS
        )
        if status == native.AMX_OUT_OF_MEMORY:
            raise MemoryError("the tiled AMX pass could not allocate its scratch memory")
        if status != 0:
            raise RuntimeError(f"the tiled AMX kernel declined its layer table (status {status})")

    def forward(self) -> None:
        self._run(backward=False)

    def backward(self, grads: dict[str, torch.Tensor]) -> dict[torch.nn.Module, tuple]:
        """``{module: (weight gradient, bias gradient)}`` from the outputs' gradients
        ``{"density": (rows, 1), "logits": (rows, 3)}`` (float32, contiguous)."""
        for name, grad in grads.items():
            self.buffers[self.index[name]].grad = grad.data_ptr()
        grad_w, grad_b = [], []  # per call: a graph can be back-propagated more than once
        for layer, (_, _, _, inputs) in zip(self.layers, self.spec, strict=True):
            parts = [torch.zeros(layer.n_out, self.widths[source]) for source, _ in inputs]
            for s, part in enumerate(parts):
                layer.grad_w[s] = part.data_ptr()
            bias = torch.zeros(layer.n_out)
            layer.grad_b = bias.data_ptr()
            grad_w.append(parts)
            grad_b.append(bias)
        self._run(backward=True)
        out = {}
        for (_, module, _, inputs), parts, bias in zip(self.spec, grad_w, grad_b, strict=True):
            columns = [range(module.in_features)[c] for _, c in inputs]
            weight = torch.cat(
                [p[: module.out_features, : len(c)] for p, c in zip(parts, columns, strict=True)],
                dim=1,
            )
            out[module] = (weight, bias[: module.out_features])
        return out


def _pad_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    x = x.reshape(-1, 3).float().contiguous()
    if x.shape[0] == rows:
        return x
    return torch.cat([x, x.new_zeros(rows - x.shape[0], 3)])


class _TiledNeRF(torch.autograd.Function):
    @staticmethod
    def forward(ctx, positions, directions, field, *params):
        n = positions.shape[0]
        rows = _padded(max(n, 1))
        with torch.autocast("cpu", enabled=False):
            net = _Network(field, rows)
            if not net.encode(field, _pad_rows(positions, rows), _pad_rows(directions, rows)):
                raise MemoryError("the positional encoding could not allocate its tiles")
            net.forward()
            raw = net.data["density"][:n, 0]
            sigma = field.activate_density(raw)
            rgb = torch.sigmoid(net.data["logits"][:n])
        ctx.set_materialize_grads(False)
        ctx.field, ctx.net = field, net
        ctx.save_for_backward(raw, rgb)
        return rgb, sigma

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_rgb, grad_sigma):
        field, net = ctx.field, ctx.net
        raw, rgb = ctx.saved_tensors
        if grad_rgb is None and grad_sigma is None:
            return (None, None, None, *[None] * len(parameters(field)))
        n = raw.shape[0]
        grads = {"density": torch.zeros(net.rows, 1), "logits": torch.zeros(net.rows, 3)}
        unused = set()  # parameters that feed only an output nobody reads get no gradient
        if grad_sigma is None:
            unused.add(field.density_head)
        else:
            grads["density"][:n, 0] = grad_sigma * density_derivative(
                raw, field.options.density_bias, field.options.density_activation
            )
        color = [field.feature, field.color_hidden] if field.options.view_dependent else []
        color.append(field.color_out)
        if grad_rgb is None:
            unused.update(color)
        else:
            grads["logits"][:n] = grad_rgb * rgb * (1.0 - rgb)
        by_module = net.backward(grads)
        params = []
        for module in linear_layers(field):  # the order of parameters(field)
            params += [None, None] if module in unused else list(by_module[module])
        return (None, None, None, *params)


def tiled_forward(
    field: NeRFField, positions: torch.Tensor, directions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``field(positions, directions)`` in bf16 on AMX: ``(rgb, sigma)`` in float32, with
    gradients for the field's parameters (none for the inputs, which must not need them).

    Args:
        field: a float32 :class:`~nerf.fields.mlp.NeRFField` on the CPU.
        positions: ``(..., 3)`` points.
        directions: ``(..., 3)`` unit view directions, one per point.
    """
    if positions.shape[-1:] != (3,) or directions.shape != positions.shape:
        raise ValueError(
            f"positions and directions must both be (..., 3) of one shape, got "
            f"{tuple(positions.shape)} and {tuple(directions.shape)}"
        )
    if positions.requires_grad or directions.requires_grad:
        raise ValueError("the tiled pass gives no gradient for its inputs; use the module code")
    shape = positions.shape[:-1]
    rgb, sigma = _TiledNeRF.apply(
        positions.reshape(-1, 3), directions.reshape(-1, 3), field, *parameters(field)
    )
    return rgb.reshape(*shape, 3), sigma.reshape(shape)


def tiled_density(field: NeRFField, positions: torch.Tensor) -> torch.Tensor | None:
    """``field.density(positions)`` in bf16 on AMX, without gradients (hidden layers in per-tile
    scratch: memory grows with the points only through the encoding and the output), or
    ``None`` where the pass could not run."""
    if positions.shape[-1:] != (3,):
        raise ValueError(f"positions must be (..., 3), got {tuple(positions.shape)}")
    x = positions.reshape(-1, 3)
    n = x.shape[0]
    rows = _padded(max(n, 1))
    with torch.no_grad(), torch.autocast("cpu", enabled=False):
        net = _Network(field, rows, density_only=True)
        if not net.encode(field, _pad_rows(x, rows), None):
            return None
        try:
            net.forward()
        except MemoryError:
            return None
        raw = net.data["density"][:n, 0]
        return field.activate_density(raw).reshape(positions.shape[:-1])
