"""Image quality metrics: PSNR and SSIM, computed the way NeRF papers report them, and the
relative MSE that rendering papers compare Monte Carlo estimators by.

Images are ``(H, W, C)`` or batched ``(B, H, W, C)`` tensors with values in ``[0, data_range]``
(``[0, 1]`` by default). Both metrics are differentiable.

SSIM follows Wang et al. 2004 as implemented by scikit-image and by the NeRF / mip-NeRF
evaluation code: an 11-tap Gaussian window (sigma 1.5, normalised), local moments by separable
filtering over the *valid* region only (no padding), population (biased) covariances, the map
averaged per channel and the channels averaged. It matches
``skimage.metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=-1)`` to rounding: scikit-image filters
with reflected borders and then crops ``(win_size - 1) // 2 = 5`` pixels off each side before
averaging, which leaves exactly the valid region.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "RELATIVE_MSE_EPSILON",
    "kornia_ssim",
    "masked_psnr",
    "masked_ssim",
    "mse_to_psnr",
    "psnr",
    "relative_mse",
    "ssim",
]

RELATIVE_MSE_EPSILON = 1e-2
"""The regulariser of :func:`relative_mse`'s denominator (squared linear radiance)."""


def mse_to_psnr(mse: torch.Tensor | float, data_range: float = 1.0) -> torch.Tensor | float:
    """Peak signal-to-noise ratio from a mean squared error: ``10 log10(data_range^2 / mse)``.

    Args:
        mse: ``(...)`` mean squared errors (tensor), or a Python float.
        data_range: the peak value ``L`` of the signal (1 for ``[0, 1]`` images).

    Returns:
        ``(...)`` PSNR in dB, a tensor if ``mse`` is one, else a float; ``mse = 0`` gives ``inf``.

    Raises:
        ValueError: ``data_range <= 0``, or a negative ``mse`` float.
    """
    if not data_range > 0:
        raise ValueError(f"data_range must be > 0, got {data_range}")
    if isinstance(mse, torch.Tensor):
        return 10.0 * torch.log10(data_range**2 / mse)
    mse = float(mse)
    if mse < 0:
        raise ValueError(f"mse must be >= 0, got {mse}")
    return math.inf if mse == 0 else 10.0 * math.log10(data_range**2 / mse)


def _check_image_pair(pred: torch.Tensor, target: torch.Tensor, name: str) -> None:
    if pred.shape != target.shape:
        raise ValueError(
            f"{name}: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ"
        )
    if pred.ndim not in (3, 4):
        raise ValueError(
            f"{name}: images must be (H, W, C) or (B, H, W, C), got {tuple(pred.shape)}"
        )
    if not (pred.is_floating_point() and target.is_floating_point()):
        raise ValueError(f"{name}: images must be floating point, got {pred.dtype}/{target.dtype}")


def psnr(pred: torch.Tensor, target: torch.Tensor, *, data_range: float = 1.0) -> torch.Tensor:
    """PSNR of each image, ``-10 log10(mean((pred - target)^2) / data_range^2)``, in dB.

    The mean runs over the pixels and channels of each image; a test set is then summarised by
    averaging the per-image values (as NeRF papers do), not by pooling the errors.

    Args:
        pred: ``(H, W, C)`` or ``(B, H, W, C)`` rendered image(s) in ``[0, data_range]``.
        target: the reference image(s), same shape.
        data_range: peak value ``L`` of the images.

    Returns:
        ``()`` for one image, ``(B,)`` for a batch; ``inf`` where the images are identical.

    Raises:
        ValueError: shapes differ or are not ``(H, W, C)``/``(B, H, W, C)``, or non-float input.
    """
    _check_image_pair(pred, target, "psnr")
    mse = (pred - target).square().mean(dim=(-3, -2, -1))
    return mse_to_psnr(mse, data_range)


def relative_mse(
    estimate: torch.Tensor,
    reference: torch.Tensor,
    *,
    epsilon: float = RELATIVE_MSE_EPSILON,
    return_map: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Relative mean squared error of a render against a reference (linear radiance):

        relMSE = mean over pixels and channels of (x - r)^2 / (r^2 + epsilon)

    the measure of equal-time comparisons in rendering papers (e.g. Rousselle et al. 2011,
    Müller et al. 2017); ``epsilon`` keeps near-black pixels from dominating. The reference's own
    Monte Carlo variance adds ``mean(var_r / (r^2 + epsilon))`` to its expectation.

    Args:
        estimate: ``(..., C)`` linear radiance of the render, any leading shape.
        reference: ``(..., C)`` the reference, same shape.
        epsilon: positive regulariser of the denominator (radiance squared).
        return_map: also return the per-element map ``(..., C)``.

    Returns:
        ``()`` relMSE, plus the ``(..., C)`` map with ``return_map``.

    Raises:
        ValueError: shapes differ, non-float input or ``epsilon <= 0``.
    """
    if estimate.shape != reference.shape:
        raise ValueError(
            f"relative_mse: estimate {tuple(estimate.shape)} and reference "
            f"{tuple(reference.shape)} differ"
        )
    if not (estimate.is_floating_point() and reference.is_floating_point()):
        raise ValueError(f"relative_mse: need floats, got {estimate.dtype}/{reference.dtype}")
    if not epsilon > 0:
        raise ValueError(f"relative_mse: epsilon must be > 0, got {epsilon}")
    error_map = (estimate - reference).square() / (reference.square() + epsilon)
    value = error_map.mean()
    return (value, error_map) if return_map else value


def _gaussian_taps(window_size: int, sigma: float, dtype: torch.dtype, device) -> torch.Tensor:
    """Normalised samples ``exp(-x^2 / (2 sigma^2))`` at integer ``x`` in ``[-r, r]``, ``(K,)``."""
    radius = (window_size - 1) // 2
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    taps = torch.exp(-0.5 * (x / sigma) ** 2)
    return (taps / taps.sum()).to(dtype=dtype, device=device)


def _valid_blur(planes: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter without padding: ``(N, 1, H, W)`` -> ``(N, 1, H-K+1, W-K+1)``."""
    k = taps.shape[0]
    planes = F.conv2d(planes, taps.view(1, 1, 1, k))  # along W
    return F.conv2d(planes, taps.view(1, 1, k, 1))  # along H


def _as_nchw_planes(images: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
    """``(B, H, W, C)`` -> ``(B * C, 1, H, W)`` and ``(B, C)``: each channel is filtered alone."""
    batch, height, width, channels = images.shape
    planes = images.permute(0, 3, 1, 2).reshape(batch * channels, 1, height, width)
    return planes, (batch, channels)


def ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    window_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
    data_range: float = 1.0,
    return_map: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Structural similarity (Wang et al. 2004), as reported by NeRF papers and scikit-image.

    With Gaussian-weighted local moments ``mu_x = G * x``, ``sigma_x^2 = G * x^2 - mu_x^2``,
    ``sigma_xy = G * (x y) - mu_x mu_y`` (population moments; ``G`` is a normalised separable
    Gaussian of ``window_size`` taps and std ``sigma``, applied over the valid region only),

        SSIM = (2 mu_x mu_y + C1)(2 sigma_xy + C2)
               / ((mu_x^2 + mu_y^2 + C1)(sigma_x^2 + sigma_y^2 + C2)),

    with ``C1 = (k1 L)^2``, ``C2 = (k2 L)^2`` and ``L = data_range``. The score is the mean of
    the map over its pixels and channels (equal to the mean of per-channel means).

    Args:
        pred: ``(H, W, C)`` or ``(B, H, W, C)`` image(s) in ``[0, data_range]``; use float64 to
            reproduce reference values to 1e-12.
        target: the reference image(s), same shape.
        window_size: odd number of filter taps, at most ``min(H, W)``.
        sigma: standard deviation of the Gaussian window, in pixels.
        k1, k2: stabilising constants.
        data_range: peak value ``L`` of the images.
        return_map: also return the SSIM map.

    Returns:
        The mean SSIM, ``()`` for one image or ``(B,)`` for a batch. With ``return_map``, also
        the map ``(H - window_size + 1, W - window_size + 1, C)`` (batched: leading ``B``).

    Raises:
        ValueError: shapes differ or are not ``(H, W, C)``/``(B, H, W, C)``, non-float input,
            an even or non-positive ``window_size`` or one larger than the image, or non-positive
            ``sigma``/``data_range``.
    """
    _check_image_pair(pred, target, "ssim")
    if window_size < 1 or window_size % 2 == 0:
        raise ValueError(f"ssim: window_size must be a positive odd integer, got {window_size}")
    height, width = pred.shape[-3], pred.shape[-2]
    if window_size > min(height, width):
        raise ValueError(f"ssim: window_size={window_size} exceeds the image size {height}x{width}")
    if not (sigma > 0 and data_range > 0):
        raise ValueError(f"ssim: need sigma > 0 and data_range > 0, got {sigma}, {data_range}")

    batched = pred.ndim == 4
    dtype = torch.promote_types(pred.dtype, target.dtype)
    x, (batch, channels) = _as_nchw_planes((pred if batched else pred[None]).to(dtype))
    y, _ = _as_nchw_planes((target if batched else target[None]).to(dtype))
    taps = _gaussian_taps(window_size, sigma, dtype, x.device)

    mu_x = _valid_blur(x, taps)
    mu_y = _valid_blur(y, taps)
    var_x = _valid_blur(x * x, taps) - mu_x * mu_x
    var_y = _valid_blur(y * y, taps) - mu_y * mu_y
    cov_xy = _valid_blur(x * y, taps) - mu_x * mu_y
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    numerator = (2.0 * mu_x * mu_y + c1) * (2.0 * cov_xy + c2)
    denominator = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
    planes = numerator / denominator  # (B * C, 1, H', W')

    out_h, out_w = planes.shape[-2:]
    ssim_map = planes.reshape(batch, channels, out_h, out_w).permute(0, 2, 3, 1)  # (B, H', W', C)
    score = ssim_map.mean(dim=(1, 2, 3))
    if not batched:
        score, ssim_map = score[0], ssim_map[0]
    return (score, ssim_map) if return_map else score


def kornia_ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    window_size: int = 11,
    data_range: float = 1.0,
    padding: str = "same",
) -> torch.Tensor:
    """Mean SSIM from ``kornia.metrics.ssim``: a drop-in differentiable loss term (``1 - value``).

    kornia uses the same 11-tap, sigma 1.5 Gaussian and population moments as :func:`ssim`, but
    with ``padding="same"`` it pads the image by reflection and averages the full ``(H, W)`` map,
    so windows near the border see mirrored content; it also adds ``eps = 1e-12`` to the
    denominator. Its interior map (5 pixels in from each side) equals the map of :func:`ssim` up to
    that ``eps``, and ``padding="valid"`` reproduces :func:`ssim` itself; the mirrored border
    moves the ``"same"`` mean by the order of a thousandth, depending on the content near the
    border (``tests/test_metrics.py`` holds both to these bounds). Report :func:`ssim`; train
    with either.

    Args:
        pred: ``(H, W, C)`` or ``(B, H, W, C)`` image(s) in ``[0, data_range]``.
        target: the reference image(s), same shape.
        window_size: odd number of Gaussian taps (sigma is fixed to 1.5 by kornia).
        data_range: peak value of the images.
        padding: ``"same"`` (reflect padding, full map) or ``"valid"`` (no padding).

    Returns:
        The mean SSIM, ``()`` for one image or ``(B,)`` for a batch.

    Raises:
        ValueError: shapes differ or are not ``(H, W, C)``/``(B, H, W, C)``, or non-float input.
    """
    import kornia  # imported here: it is only needed by this loss, and slow to import

    _check_image_pair(pred, target, "kornia_ssim")
    batched = pred.ndim == 4
    x = (pred if batched else pred[None]).permute(0, 3, 1, 2)  # (B, C, H, W)
    y = (target if batched else target[None]).permute(0, 3, 1, 2)
    ssim_map = kornia.metrics.ssim(x, y, window_size, max_val=float(data_range), padding=padding)
    score = ssim_map.mean(dim=(1, 2, 3))
    return score if batched else score[0]


def masked_psnr(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, *, data_range: float = 1.0
) -> torch.Tensor:
    """PSNR of one image over its ``valid`` pixels only (e.g. a capture's mask).

    Args:
        pred, target: ``(H, W, C)`` images.
        valid: ``(H, W)`` bool, the pixels that count (at least one).
    """
    _check_image_pair(pred, target, "masked_psnr")
    if valid.shape != pred.shape[:2] or not bool(valid.any()):
        raise ValueError(
            f"masked_psnr: valid must be a non-empty (H, W) mask, got {tuple(valid.shape)}"
        )
    mse = (pred - target)[valid].square().mean()
    return mse_to_psnr(mse, data_range)


def masked_ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    *,
    window_size: int = 11,
    **kwargs,
) -> torch.Tensor:
    """Mean SSIM of one image over the windows centred on ``valid`` pixels (:func:`ssim`'s map,
    whose entry ``(i, j)`` is the window centred on pixel ``(i + r, j + r)``, ``r`` the window's
    half-width); all windows when none is."""
    _, ssim_map = ssim(pred, target, window_size=window_size, return_map=True, **kwargs)
    r = window_size // 2
    centres = valid[r : valid.shape[0] - r, r : valid.shape[1] - r]
    if not bool(centres.any()):
        return ssim_map.mean()
    return ssim_map[centres].mean()
