"""Training losses on rendered colours.

All photometric losses take ``pred`` and ``target`` of the same shape (``(n_rays, 3)`` colours in
``[0, 1]``) and return the mean over all elements. :func:`nerf_loss` combines the fine and coarse
passes as the NeRF paper does, ``L = L(C_fine) + w_c L(C_coarse)``.

For image patches, :func:`ssim_loss` is ``1 - SSIM`` through ``kornia.metrics.ssim`` (via
:func:`nerf.metrics.kornia_ssim`): kornia pads by reflection and averages the full map, so its
value differs from the reported (valid-region) SSIM of :func:`nerf.metrics.ssim` by about 1e-3;
that is harmless for a loss, but report :func:`nerf.metrics.ssim`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from nerf.metrics import kornia_ssim
from nerf.render.dense import RenderOutput

__all__ = [
    "LOSSES",
    "LossTerms",
    "charbonnier",
    "huber",
    "mse",
    "nerf_loss",
    "photometric_loss",
    "ssim_loss",
]


def _check(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error ``mean((pred - target)^2)``, a scalar."""
    _check(pred, target)
    return (pred - target).square().mean()


def huber(pred: torch.Tensor, target: torch.Tensor, delta: float = 0.1) -> torch.Tensor:
    """Huber loss, ``r^2 / 2`` for ``|r| <= delta`` and ``delta (|r| - delta / 2)`` beyond."""
    _check(pred, target)
    return F.huber_loss(pred, target, delta=delta)


def charbonnier(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Charbonnier (smooth L1) loss ``mean(sqrt(r^2 + eps^2))`` (mip-NeRF 360)."""
    _check(pred, target)
    return torch.sqrt((pred - target).square() + eps * eps).mean()


LOSSES = {"mse": mse, "huber": huber, "charbonnier": charbonnier}
"""Photometric losses by their config name (``train.loss``)."""


def photometric_loss(pred: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """The loss ``kind`` (a key of :data:`LOSSES`) of ``pred`` against ``target``."""
    if kind not in LOSSES:
        raise ValueError(f"unknown loss {kind!r}; expected one of {sorted(LOSSES)}")
    return LOSSES[kind](pred, target)


@dataclass
class LossTerms:
    """The optimised loss and its parts, all scalar tensors.

    Attributes:
        total: ``fine + coarse_weight * coarse``, the value that is back-propagated.
        fine: loss of the fine pass (or of the only pass).
        coarse: loss of the coarse pass (equals ``fine`` when there is no fine pass).
        mse_fine: mean squared error of the fine pass (detached), for PSNR.
        baseline_mse: the error a model that learned nothing reaches on the batch (the better
            of its best constant colour and of the empty scene, see
            :func:`nerf.train.state.floor_mse`); ``None`` where not computed.
    """

    total: torch.Tensor
    fine: torch.Tensor
    coarse: torch.Tensor
    mse_fine: torch.Tensor
    baseline_mse: torch.Tensor | None = None


def nerf_loss(
    output: RenderOutput, target: torch.Tensor, *, kind: str = "mse", coarse_weight: float = 1.0
) -> LossTerms:
    """NeRF's two-pass loss on a rendered batch.

    Args:
        output: the render; ``output.coarse`` is the coarse pass when a fine pass was run.
        target: ``(n_rays, 3)`` ground truth composited over ``output.background``.
        kind: photometric loss, a key of :data:`LOSSES`.
        coarse_weight: weight ``w_c`` of the coarse pass.

    Returns:
        :class:`LossTerms`.
    """
    fine = photometric_loss(output.rgb, target, kind)
    coarse_pass = output.coarse  # None: one pass (no fine pass, or marched through the grid)
    if coarse_pass is None:
        coarse, total = fine, fine
    else:
        coarse = photometric_loss(coarse_pass.rgb, target, kind)
        total = fine + coarse_weight * coarse if coarse_weight else fine
    mse_fine = fine.detach() if kind == "mse" else mse(output.rgb.detach(), target)
    return LossTerms(total, fine, coarse, mse_fine)


def ssim_loss(pred: torch.Tensor, target: torch.Tensor, window_size: int = 11) -> torch.Tensor:
    """``1 - SSIM`` of image patches ``(H, W, C)`` or ``(B, H, W, C)`` via kornia (see above)."""
    return 1.0 - kornia_ssim(pred, target, window_size=window_size).mean()
