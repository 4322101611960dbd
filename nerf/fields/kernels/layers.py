"""What every fast pass needs to know of a NeRF MLP: its layers in order and its density's slope.

The passes (:mod:`~nerf.fields.kernels.fused`, :mod:`~nerf.fields.kernels.tiled`) are
``torch.autograd.Function`` nodes that return the gradients of the field's parameters as one
flat list; :func:`parameters` is that list's order, and :func:`linear_layers` the layers it comes
from. They take the field (a :class:`~nerf.fields.mlp.NeRFField`: its ``options``, ``trunk``,
``density_head``, ``feature``, ``color_hidden``, ``color_out`` modules) as an argument and never
import the module that defines it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from nerf.fields.mlp import NeRFField

__all__ = ["density_derivative", "linear_layers", "parameters"]


def linear_layers(field: NeRFField) -> list[nn.Linear]:
    """The field's linear layers in forward order: the trunk, the density head, then (with a
    view-dependent head) the feature and hidden colour layers, and the colour output."""
    layers = [*field.trunk, field.density_head]
    if field.options.view_dependent:
        layers += [field.feature, field.color_hidden]
    layers.append(field.color_out)
    return layers


def parameters(field: NeRFField) -> list[nn.Parameter]:
    """``[weight, bias]`` of every layer of :func:`linear_layers`: the order in which the fused
    passes take the parameters and return their gradients."""
    return [p for layer in linear_layers(field) for p in (layer.weight, layer.bias)]


def density_derivative(raw: torch.Tensor, density_bias: float, activation: str) -> torch.Tensor:
    """``d sigma / d raw`` for ``sigma = act(raw + density_bias)``: the step ``raw + bias > 0``
    for ``relu``, ``sigmoid(raw + bias)`` for ``softplus``."""
    raw = raw + density_bias
    if activation == "relu":
        return (raw > 0).to(raw.dtype)
    return torch.sigmoid(raw)
