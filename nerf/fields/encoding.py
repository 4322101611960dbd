"""Positional (frequency) encoding of coordinates and directions.

``gamma(p) = (p, sin(2^0 s p), cos(2^0 s p), ..., sin(2^{L-1} s p), cos(2^{L-1} s p))`` applied to
each coordinate, where the scale ``s`` is ``pi`` in the NeRF paper's equation and ``1`` in its
reference code (which the published results used). Both are offered: ``use_pi`` chooses. With
scene coordinates in ``[-1.5, 1.5]`` and ``s = 1`` the lowest frequency does not wrap around the
scene, which is why the reference code's choice works well there.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["PositionalEncoding"]


class PositionalEncoding(nn.Module):
    """Frequency encoding ``(..., d) -> (..., d * (include_input + 2 * n_frequencies))``.

    Args:
        in_dim: input dimension ``d``.
        n_frequencies: ``L``, the number of octaves ``2^0 .. 2^{L-1}``.
        include_input: prepend the raw input, as NeRF does.
        use_pi: multiply the frequencies by ``pi`` (the paper's equation 4).

    Output layout: ``[p, sin(f_0 p), cos(f_0 p), sin(f_1 p), cos(f_1 p), ...]`` where each block is
    ``d`` wide.
    """

    def __init__(
        self,
        in_dim: int = 3,
        n_frequencies: int = 10,
        include_input: bool = True,
        use_pi: bool = False,
    ) -> None:
        super().__init__()
        if n_frequencies < 0:
            raise ValueError(f"n_frequencies must be >= 0, got {n_frequencies}")
        self.in_dim = in_dim
        self.n_frequencies = n_frequencies
        self.include_input = include_input
        scale = torch.pi if use_pi else 1.0
        self.register_buffer(
            "frequencies",
            scale * 2.0 ** torch.arange(n_frequencies, dtype=torch.float32),
            persistent=False,
        )

    @property
    def out_dim(self) -> int:
        return self.in_dim * (int(self.include_input) + 2 * self.n_frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"expected (..., {self.in_dim}) input, got {tuple(x.shape)}")
        parts = [x] if self.include_input else []
        if self.n_frequencies:
            scaled = x[..., None, :] * self.frequencies[:, None].to(x.dtype)  # (..., L, d)
            # Interleave sin and cos per octave: (..., L, 2, d) -> (..., 2 L d)
            trig = torch.stack([torch.sin(scaled), torch.cos(scaled)], dim=-2)
            parts.append(trig.flatten(start_dim=-3))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
