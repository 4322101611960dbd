"""A hand-fused forward and backward pass of the NeRF MLP: one autograd node per field call.

Under ``torch.autocast`` a CPU-sized NeRF MLP spends much of its training step outside its
matrix products, in memory traffic around them: the skip and colour-head concatenations, which
autocast promotes to float32 and casts back; bias additions and ReLUs as separate passes; and the
autograd bookkeeping of dozens of nodes (``nerf-bench`` reports the split).

This module computes the same function with the same parameters, but:

* every linear layer and its ReLU is one oneDNN call (``mkldnn._linear_pointwise``: bias and
  activation fused into the matmul epilogue); where oneDNN is missing, ``addmm`` + ``relu_``;
* the skip layer and the colour layer split their weight instead of concatenating their input
  (``W [h, e] = W_h h + W_e e``, accumulated in place);
* activations are kept in the compute dtype (bfloat16 under CPU autocast, else float32) and the
  backward pass is written out: ReLU masks from the stored outputs with the bias gradients
  ``sum(G)`` in the same pass (and the density head's gradient folded into the last trunk
  layer's), weight gradients ``G^T X`` per layer, no gradient for the inputs;
* the elementwise passes -- that ReLU backward, the positional encoding, the density head --
  run as native kernels (:mod:`~nerf.fields.kernels.native`) when the caller asks for them
  (``use_native``) and they compiled, else as PyTorch ops;
* ``sigma`` and ``rgb`` are returned in float32 (their activations run in float32).

:class:`~nerf.fields.mlp.NeRFField` runs it for ``field.mlp.kernel`` ``torch`` (``use_native``
false) and ``native`` (true), and for ``auto`` / ``amx`` where the AMX tiles do not run
(:mod:`~nerf.fields.kernels.dispatch`), when the inputs need no gradient and the tensors live on
the CPU; otherwise it runs its module code. In float32 the two agree to rounding
(``tests/test_fused.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch.autograd.function import once_differentiable

from nerf.fields.kernels import native
from nerf.fields.kernels.layers import density_derivative, parameters
from nerf.runtime import native_bf16

if TYPE_CHECKING:
    from nerf.fields.mlp import NeRFField

__all__ = ["compute_dtype", "fused_available", "fused_density", "fused_forward"]

_HAS_LINEAR_POINTWISE = torch.backends.mkldnn.is_available() and hasattr(
    torch.ops.mkldnn, "_linear_pointwise"
)
# oneDNN's bf16 inner product needs AVX-512 (or AMX) on x86: on an AVX2-only CPU it refuses to
# create the primitive, so bf16 products go through addmm there.
_BF16_LINEAR_POINTWISE = _HAS_LINEAR_POINTWISE and native_bf16()


def fused_available(
    field: NeRFField, positions: torch.Tensor, directions: torch.Tensor | None = None
) -> bool:
    """Whether :func:`fused_forward` applies: a float32 field on the CPU, inputs that need no
    gradient (the fused backward gives none), and at least one point."""
    tensors = [positions] if directions is None else [positions, directions]
    if positions.numel() == 0 or any(t.device.type != "cpu" or t.requires_grad for t in tensors):
        return False
    return all(p.dtype == torch.float32 and p.device.type == "cpu" for p in field.parameters())


def compute_dtype() -> torch.dtype:
    """bfloat16 inside a bfloat16 CPU autocast region, else float32."""
    if torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16:
        return torch.bfloat16
    return torch.float32


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> torch.Tensor:
    """``x W^T + b``, then ReLU if asked, in one oneDNN call where available."""
    if _BF16_LINEAR_POINTWISE if x.dtype == torch.bfloat16 else _HAS_LINEAR_POINTWISE:
        return torch.ops.mkldnn._linear_pointwise(
            x, weight, bias, "relu" if relu else "none", [], ""
        )
    out = torch.addmm(bias, x, weight.t())
    return out.relu_() if relu else out


def _pre_activation_grad(
    grad: torch.Tensor,
    output: torch.Tensor | None,
    head: tuple[torch.Tensor, torch.Tensor] | None,
    use_native: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The gradient before a layer's ReLU (``output`` is the ReLU's output; ``None``: no ReLU),
    its column sums (the bias gradient) and, with ``head = (r, w)`` -- a one-output head reading
    ``output`` with weight ``w`` and receiving gradient ``r`` -- that head's share ``r w`` of
    ``grad`` and its weight gradient ``r^T output``. One native pass where available (``grad`` is
    overwritten) with ``use_native``, else PyTorch ops."""
    fused = native.relu_grad_colsum(grad, output, head) if use_native else None
    if fused is not None:
        return fused
    head_grad = None
    if head is not None:
        r, w = head
        r = r.to(grad.dtype).reshape(-1, 1)
        head_grad = r.t().mm(output).float().reshape(-1)
        grad = grad.addmm_(r, w.to(grad.dtype).reshape(1, -1))
    if output is not None:
        grad = torch.ops.aten.threshold_backward(grad, output, 0)
    return grad, _column_sum(grad), head_grad


def _encode(encoding, x: torch.Tensor, dtype: torch.dtype, use_native: bool) -> torch.Tensor:
    """``encoding(x)`` in ``dtype``: one native pass with ``use_native`` where available."""
    encoded = None
    if use_native:
        encoded = native.frequency_encode(x, encoding.frequencies, encoding.include_input, dtype)
    return encoded if encoded is not None else encoding(x).to(dtype)


def _relu_(x: torch.Tensor, use_native: bool) -> torch.Tensor:
    return native.relu_(x) if use_native else x.relu_()


_SUM_BLOCKS = 256


def _column_sum(grad: torch.Tensor) -> torch.Tensor:
    """``grad.sum(0)``, reduced as blocks of rows first: PyTorch parallelises a reduction over
    the outer dimension poorly, and one over blocks of rows well."""
    rows = grad.shape[0]
    whole = rows - rows % _SUM_BLOCKS
    if whole == 0:
        return grad.sum(0)
    total = grad[:whole].view(_SUM_BLOCKS, whole // _SUM_BLOCKS, -1).sum(1).sum(0)
    return total + grad[whole:].sum(0) if whole < rows else total


_SPLIT_BLOCKS = 8
_SPLIT_MIN_ROWS = 2048


def _weight_grad(grad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``grad^T x`` (the weight gradient of a layer fed ``x``), as a sum over blocks of rows.

    A single ``mm`` of the transposed gradient runs well below oneDNN's rate at that shape when
    the gradient was just written; one batched product over blocks of rows reads each block
    where it was written. The blocks' products are added in float32."""
    rows = grad.shape[0]
    block = rows // _SPLIT_BLOCKS
    if block < _SPLIT_MIN_ROWS or not (grad.is_contiguous() and x.is_contiguous()):
        return grad.t().mm(x)
    whole = block * _SPLIT_BLOCKS
    parts = torch.bmm(
        grad[:whole].view(_SPLIT_BLOCKS, block, -1).transpose(1, 2),
        x[:whole].view(_SPLIT_BLOCKS, block, -1),
    )
    total = parts.sum(0, dtype=torch.float32)
    if whole < rows:
        total += grad[whole:].t().mm(x[whole:]).float()
    return total


class _Weights:
    """The field's parameters cast to the compute dtype, with the skip / colour weights split
    into the block that multiplies the hidden state and the block that multiplies an encoding."""

    def __init__(self, field: NeRFField, dtype: torch.dtype) -> None:
        def cast(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(dtype).contiguous()

        width = field.options.width
        self.trunk = []  # (W_h or None, W_e or None, b) per layer
        for i, layer in enumerate(field.trunk):
            w, b = cast(layer.weight), cast(layer.bias)
            if i == 0:
                self.trunk.append((None, w, b))
            elif i in field.skips:
                self.trunk.append((w[:, :width].contiguous(), w[:, width:].contiguous(), b))
            else:
                self.trunk.append((w, None, b))
        self.density = (cast(field.density_head.weight), cast(field.density_head.bias))
        self.view_dependent = field.options.view_dependent
        if self.view_dependent:
            self.feature = (cast(field.feature.weight), cast(field.feature.bias))
            w = cast(field.color_hidden.weight)
            self.color_hidden = (
                w[:, :width].contiguous(),
                w[:, width:].contiguous(),
                cast(field.color_hidden.bias),
            )
        self.color_out = (cast(field.color_out.weight), cast(field.color_out.bias))


def _trunk(weights: _Weights, encoded: torch.Tensor, use_native: bool) -> list[torch.Tensor]:
    """The ReLU outputs of every trunk layer."""
    hidden: list[torch.Tensor] = []
    for i, (w_h, w_e, b) in enumerate(weights.trunk):
        if i == 0:
            h = _linear(encoded, w_e, b, relu=True)
        elif w_e is None:
            h = _linear(hidden[-1], w_h, b, relu=True)
        else:
            h = _linear(encoded, w_e, b, relu=False).addmm_(hidden[-1], w_h.t())
            h = _relu_(h, use_native)
        hidden.append(h)
    return hidden


def _raw_density(weights: _Weights, h: torch.Tensor, use_native: bool) -> torch.Tensor:
    """The density head's output (before the density bias and activation), in float32."""
    w_d, b_d = weights.density
    raw = native.row_dot(h, w_d, b_d) if use_native else None
    return raw if raw is not None else torch.addmm(b_d, h, w_d.t())[:, 0].float()


class _FusedNeRF(torch.autograd.Function):
    @staticmethod
    def forward(ctx, positions, directions, field, dtype, use_native, *params):
        with torch.autocast("cpu", enabled=False):
            weights = _Weights(field, dtype)
            encoded = _encode(field.position_encoding, positions, dtype, use_native)
            hidden = _trunk(weights, encoded, use_native)
            h = hidden[-1]
            raw = _raw_density(weights, h, use_native)
            sigma = field.activate_density(raw)
            if weights.view_dependent:
                w_f, b_f = weights.feature
                feature = _linear(h, w_f, b_f, relu=False)
                w_cf, w_cd, b_c = weights.color_hidden
                dir_encoded = _encode(field.direction_encoding, directions, dtype, use_native)
                color = _linear(feature, w_cf, b_c, relu=False)
                _relu_(color.addmm_(dir_encoded, w_cd.t()), use_native)
                head_input = color
            else:
                feature = dir_encoded = None
                head_input = h
            w_o, b_o = weights.color_out
            rgb = torch.sigmoid(torch.addmm(b_o, head_input, w_o.t()).float())
        # Unused outputs get None, not zeros: a head nobody reads is not back-propagated.
        ctx.set_materialize_grads(False)
        ctx.field, ctx.weights, ctx.use_native = field, weights, use_native
        # Through save_for_backward (not ctx attributes): no output -> node -> output cycle, and
        # in-place edits of the outputs are caught.
        ctx.save_for_backward(raw, feature, dir_encoded, head_input, rgb, encoded, *hidden)
        return rgb, sigma

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_rgb, grad_sigma):
        field, weights, use_native = ctx.field, ctx.weights, ctx.use_native
        raw, feature, dir_encoded, head_input, rgb, encoded, *hidden = ctx.saved_tensors
        dtype = encoded.dtype
        h = hidden[-1]
        grads: list[torch.Tensor | None] = []  # in reverse parameter order, then reversed

        def linear_grads(grad_out: torch.Tensor, bias: torch.Tensor, *inputs: torch.Tensor) -> None:
            """Append ``(dL/db, dL/dW)`` (reverse order) of a layer fed ``cat(inputs)``."""
            parts = [_weight_grad(grad_out, x) for x in inputs]
            grads.append(bias)
            grads.append(parts[0] if len(parts) == 1 else torch.cat(parts, dim=1))

        grad_h = None
        if grad_rgb is not None:
            grad_logits = (grad_rgb * rgb * (1.0 - rgb)).to(dtype)
            w_o, _ = weights.color_out
            bias_logits = _pre_activation_grad(grad_logits, None, None, use_native)[1]
            linear_grads(grad_logits, bias_logits, head_input)
            grad_head = grad_logits.mm(w_o)
            if weights.view_dependent:
                grad_color, bias_color, _ = _pre_activation_grad(
                    grad_head, head_input, None, use_native
                )
                w_cf, _, _ = weights.color_hidden
                linear_grads(grad_color, bias_color, feature, dir_encoded)
                grad_feature = grad_color.mm(w_cf)
                w_f, _ = weights.feature
                bias_feature = _pre_activation_grad(grad_feature, None, None, use_native)[1]
                linear_grads(grad_feature, bias_feature, h)
                grad_h = grad_feature.mm(w_f)
            else:
                grad_h = grad_head
        elif weights.view_dependent:
            grads += [None] * 6
        else:
            grads += [None] * 2
        density_head = None  # (gradient, weight), folded into the last trunk layer's pass
        density_slot = -1
        if grad_sigma is not None:
            grad_raw = grad_sigma * density_derivative(
                raw, field.options.density_bias, field.options.density_activation
            )
            w_d, _ = weights.density
            if grad_h is not None:
                density_head = (grad_raw, w_d)  # the rounded weight the forward pass used
                grads += [grad_raw.sum().reshape(1), None]  # the weight gradient comes below
                density_slot = len(grads) - 1
            else:
                grad_raw = grad_raw.to(dtype)[:, None]
                linear_grads(grad_raw, _column_sum(grad_raw), h)
                grad_h = grad_raw.mm(w_d)
        else:
            grads += [None, None]
        for i in reversed(range(len(hidden))):
            if grad_h is None:
                grads += [None, None]
                continue
            last = i == len(hidden) - 1
            grad_pre, bias, head_grad = _pre_activation_grad(
                grad_h, hidden[i], density_head if last else None, use_native
            )
            if last and density_head is not None:
                grads[density_slot] = head_grad
            w_h, _, _ = weights.trunk[i]
            if i == 0:
                linear_grads(grad_pre, bias, encoded)
            elif i in field.skips:
                linear_grads(grad_pre, bias, hidden[i - 1], encoded)
            else:
                linear_grads(grad_pre, bias, hidden[i - 1])
            grad_h = grad_pre.mm(w_h) if i > 0 else None
        grads.reverse()
        params = [g if g is None else g.float() for g in grads]
        params = [
            g if g is None else g.reshape(p.shape)
            for g, p in zip(params, parameters(field), strict=True)
        ]
        return (None, None, None, None, None, *params)


def fused_forward(
    field: NeRFField, positions: torch.Tensor, directions: torch.Tensor, use_native: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """``field(positions, directions)`` through the fused pass, layer by layer: ``(rgb, sigma)``
    in float32.

    Args:
        field: a :class:`~nerf.fields.mlp.NeRFField` (:func:`fused_available`).
        positions: ``(..., 3)`` points (no gradient).
        directions: ``(..., 3)`` unit view directions (no gradient).
        use_native: run the elementwise passes as native kernels where they compiled (else
            PyTorch ops only).
    """
    shape = positions.shape[:-1]
    rgb, sigma = _FusedNeRF.apply(
        positions.reshape(-1, 3).float(),
        directions.reshape(-1, 3).float(),
        field,
        compute_dtype(),
        use_native,
        *parameters(field),
    )
    return rgb.reshape(*shape, 3), sigma.reshape(shape)


def fused_density(field: NeRFField, positions: torch.Tensor, use_native: bool) -> torch.Tensor:
    """``field.density(positions)`` ``(...)`` through the fused pass, layer by layer, without
    gradients (``use_native`` as for :func:`fused_forward`)."""
    dtype = compute_dtype()
    with torch.no_grad(), torch.autocast("cpu", enabled=False):
        weights = _Weights(field, dtype)
        x = positions.reshape(-1, 3).float()
        encoded = _encode(field.position_encoding, x, dtype, use_native)
        raw = _raw_density(weights, _trunk(weights, encoded, use_native)[-1], use_native)
        return field.activate_density(raw).reshape(positions.shape[:-1])
