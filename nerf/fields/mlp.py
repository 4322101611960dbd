"""Radiance fields: ``(positions (..., 3), directions (..., 3)) -> (rgb (..., 3), sigma (...))``.

A field knows nothing of rays or samples; the renderer calls it on flat batches of points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.encoding import PositionalEncoding
from nerf.fields.kernels.dispatch import check_kernel, fused_pass
from nerf.fields.kernels.fused import (
    compute_dtype,
    fused_available,
    fused_density,
    fused_forward,
)
from nerf.fields.kernels.tiled import tiled_density, tiled_forward
from nerf.fields.protocol import FieldBase

__all__ = ["PAPER_NERF_PARAMETERS", "NeRFField", "NeRFFieldOptions"]

PAPER_NERF_PARAMETERS = 595_844
"""Trainable parameters of one network of the NeRF paper (8 x 256, skip at layer 4, L = 10 / 4):
63->256, 3 x 256->256, (256+63)->256, 3 x 256->256, sigma 256->1, feature 256->256,
(256+27)->128, 128->3."""


@dataclass
class NeRFFieldOptions:
    """The NeRF MLP (the ``field`` section of a config when ``field.kind = mlp``)."""

    depth: int = 8
    """Number of fully connected layers of the trunk."""
    width: int = 256
    """Neurons per trunk layer."""
    skips: list[int] = field(default_factory=lambda: [4])
    """Trunk layers whose input is concatenated with the encoded position."""
    position_frequencies: int = 10
    """Octaves ``L`` of the position encoding."""
    direction_frequencies: int = 4
    """Octaves of the view-direction encoding."""
    view_dependent: bool = True
    """Colour depends on the viewing direction (a separate head); otherwise only on position."""
    head_width: int = 128
    """Width of the view-dependent colour layer."""
    use_pi: bool = False
    """Scale encoding frequencies by pi (paper equation) instead of 1 (reference code)."""
    density_activation: str = "relu"
    """``relu`` (paper) or ``softplus`` (smoother gradients when density starts at zero)."""
    density_bias: float = 0.0
    """Added to the raw density before the activation; negative values start the scene empty."""
    kernel: str = "auto"
    """Which pass runs the network: ``auto``, ``module``, ``torch``, ``native`` or ``amx``.

    * ``module``: the plain ``nn.Module`` code, autograd through every op.
    * ``torch``: the hand-fused pass (:mod:`nerf.fields.kernels.fused`): oneDNN linear + ReLU,
      no concatenations, one autograd node for forward and backward; elementwise work as
      PyTorch ops. Computes the module code's function (in float32 to rounding).
    * ``native``: the fused pass with its elementwise work (ReLU backward and bias gradients,
      positional encoding, density head) in the native C kernels
      (:mod:`nerf.fields.kernels.native`), layer by layer; PyTorch ops where those are not
      available (:func:`nerf.fields.kernels.native.available`: no GCC, no OpenMP PyTorch, a
      failed build; a one-line warning says what failed).
    * ``amx``: under bf16 autocast, the whole network tile by tile on the CPU's AMX units
      (:mod:`nerf.fields.kernels.tiled`), recomputing activations instead of storing them.
      Where that cannot run -- float32, a CPU (or Linux kernel) without AMX-BF16, native kernels
      that did not compile -- it falls back to ``native`` (layer by layer, native kernels where
      they compiled); a density query whose tiles cannot get their memory does too.
    * ``auto`` (default): ``amx`` for networks at most
      :data:`~nerf.fields.kernels.dispatch.AUTO_MAX_WIDTH` wide (``width`` and ``head_width``),
      ``native`` otherwise (wider networks spend more on the tiles' recomputation than they
      save in memory traffic; ``nerf-bench`` compares the passes).

    Every value but ``module`` runs the module code where the fused passes do not apply: an
    input needs a gradient (they give none), a parameter is not float32 on the CPU, or there are
    no points. Density queries take the fused pass only without autograd."""

    def __post_init__(self) -> None:
        if self.depth < 1 or self.width < 1 or self.head_width < 1:
            raise ValueError(
                f"need depth, width and head_width >= 1, got {self.depth}, {self.width}, "
                f"{self.head_width}"
            )
        if self.position_frequencies < 0 or self.direction_frequencies < 0:
            raise ValueError(
                "need position_frequencies and direction_frequencies >= 0, got "
                f"{self.position_frequencies}, {self.direction_frequencies}"
            )
        bad = [s for s in self.skips if not 0 < s < self.depth]
        if bad:
            raise ValueError(f"skip layers must be in 1..{self.depth - 1}, got {bad}")

    def parameter_count(self) -> int:
        """Parameters of the network these options build (weights and biases)."""
        encoded = 3 + 6 * self.position_frequencies
        count = (encoded + 1) * self.width + (self.depth - 1) * (self.width + 1) * self.width
        count += len(set(self.skips)) * encoded * self.width  # skip inputs (never layer 0)
        count += self.width + 1  # the density head
        if self.view_dependent:
            directions = 3 + 6 * self.direction_frequencies
            count += (self.width + 1) * self.width
            count += (self.width + directions + 1) * self.head_width + (self.head_width + 1) * 3
        else:
            count += (self.width + 1) * 3
        return count

    @classmethod
    def paper(cls) -> NeRFFieldOptions:
        """The network of the NeRF paper (Mildenhall et al. 2020)."""
        return cls()


class NeRFField(FieldBase):
    """The NeRF MLP with positional encoding, skip connections and a view-dependent colour head.

    ``sigma = act(density_head(h) + bias)`` with ``act`` ReLU or softplus, so ``sigma >= 0``;
    ``rgb = sigmoid(...)`` in ``(0, 1)``.
    """

    def __init__(self, options: NeRFFieldOptions | None = None) -> None:
        super().__init__()
        self.options = options = options or NeRFFieldOptions()
        if options.depth < 1 or options.width < 1:
            raise ValueError(
                f"depth and width must be positive, got {options.depth}, {options.width}"
            )
        bad = [s for s in options.skips if not 0 < s < options.depth]
        if bad:
            raise ValueError(f"skip layers must be in 1..{options.depth - 1}, got {bad}")
        check_kernel(options.kernel)
        if options.density_activation not in ("relu", "softplus"):
            raise ValueError(
                f"density_activation must be relu or softplus, got {options.density_activation!r}"
            )
        self.position_encoding = PositionalEncoding(
            3, options.position_frequencies, use_pi=options.use_pi
        )
        in_dim = self.position_encoding.out_dim
        self.skips = set(options.skips)
        layers = []
        for i in range(options.depth):
            fan_in = in_dim if i == 0 else options.width
            if i in self.skips:
                fan_in += in_dim
            layers.append(nn.Linear(fan_in, options.width))
        self.trunk = nn.ModuleList(layers)
        self.density_head = nn.Linear(options.width, 1)
        if options.view_dependent:
            self.direction_encoding = PositionalEncoding(
                3, options.direction_frequencies, use_pi=options.use_pi
            )
            self.feature = nn.Linear(options.width, options.width)
            self.color_hidden = nn.Linear(
                options.width + self.direction_encoding.out_dim, options.head_width
            )
            self.color_out = nn.Linear(options.head_width, 3)
        else:
            self.color_out = nn.Linear(options.width, 3)

    def _trunk(self, positions: torch.Tensor) -> torch.Tensor:
        encoded = self.position_encoding(positions)
        h = encoded
        for i, layer in enumerate(self.trunk):
            if i in self.skips:
                h = torch.cat([h, encoded], dim=-1)
            h = F.relu(layer(h))
        return h

    def _sigma(self, h: torch.Tensor) -> torch.Tensor:
        return self.activate_density(self.density_head(h)[..., 0])

    def activate_density(self, raw: torch.Tensor) -> torch.Tensor:
        """``sigma = act(raw + density_bias)`` from the density head's output ``raw``."""
        raw = raw + self.options.density_bias
        return F.relu(raw) if self.options.density_activation == "relu" else F.softplus(raw)

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        """Density ``sigma`` ``(...)`` at ``positions`` ``(..., 3)``."""
        kernel = self._pass(positions) if not torch.is_grad_enabled() else "module"
        if kernel == "amx":
            sigma = tiled_density(self, positions)
            if sigma is not None:
                return sigma
            kernel = "native"  # the tiles could not get their memory: layer by layer
        if kernel != "module":
            return fused_density(self, positions, use_native=kernel == "native")
        return self._sigma(self._trunk(positions))

    def _pass(self, positions: torch.Tensor, directions: torch.Tensor | None = None) -> str:
        """The pass a call on these inputs runs: ``module``, ``torch``, ``native`` or ``amx``
        (:attr:`NeRFFieldOptions.kernel`)."""
        kernel = self.options.kernel
        if kernel == "module" or not fused_available(self, positions, directions):
            return "module"
        widest = max(self.options.width, self.options.head_width)
        return fused_pass(kernel, widest, compute_dtype())

    def forward(
        self, positions: torch.Tensor, directions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: positions ``(..., 3)``, unit directions ``(..., 3)``.

        Returns: ``(rgb (..., 3) in (0, 1), sigma (...) >= 0)``.
        """
        kernel = self._pass(positions, directions)
        if kernel == "amx":
            return tiled_forward(self, positions, directions)
        if kernel != "module":
            return fused_forward(self, positions, directions, use_native=kernel == "native")
        h = self._trunk(positions)
        sigma = self._sigma(h)
        if self.options.view_dependent:
            feature = self.feature(h)
            h = torch.cat([feature, self.direction_encoding(directions.to(feature.dtype))], dim=-1)
            h = F.relu(self.color_hidden(h))
        rgb = torch.sigmoid(self.color_out(h))
        return rgb, sigma
