"""Contracts of nerf.metrics: PSNR closed forms, SSIM against scikit-image and kornia."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.metrics import kornia_ssim, mse_to_psnr, psnr, relative_mse, ssim


def _skimage_ssim(a: np.ndarray, b: np.ndarray) -> float:
    metrics = pytest.importorskip("skimage.metrics")
    return metrics.structural_similarity(
        a,
        b,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1,
        channel_axis=-1,
    )


def _structured_pair(height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ramps, a sine and a 4-pixel checkerboard, against a copy with N(0, 0.05) noise (clipped)."""
    yy, xx = np.meshgrid(np.linspace(0, 1, height), np.linspace(0, 1, width), indexing="ij")
    checker = ((np.arange(height)[:, None] // 4 + np.arange(width)[None] // 4) % 2).astype(float)
    clean = np.clip(np.stack([xx, yy, 0.5 * checker + 0.25 * np.sin(6 * xx)], -1), 0, 1)
    noise = np.random.default_rng(seed).normal(0, 0.05, clean.shape)
    return clean, np.clip(clean + noise, 0, 1)


# ---- PSNR -------------------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [1e-3, 0.01, 0.1, 0.5])
def test_psnr_constant_offset_closed_form(offset):
    target = torch.rand(8, 9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    value = psnr(target + offset, target)
    assert value.shape == ()
    assert math.isclose(float(value), -20 * math.log10(offset), rel_tol=1e-9)


def test_psnr_batch_is_per_image_and_data_range():
    target = torch.zeros(3, 4, 5, 3, dtype=torch.float64)
    pred = target + torch.tensor([0.1, 0.01, 0.0], dtype=torch.float64).view(3, 1, 1, 1)
    values = psnr(pred, target)
    assert values.shape == (3,)
    torch.testing.assert_close(values[:2], torch.tensor([20.0, 40.0], dtype=torch.float64))
    assert values[2] == math.inf
    # Scaling images and range together leaves PSNR unchanged.
    torch.testing.assert_close(psnr(255 * pred[:2], target[:2], data_range=255.0), values[:2])


def test_mse_to_psnr_tensor_and_float():
    assert mse_to_psnr(0.01) == pytest.approx(20.0)
    assert mse_to_psnr(0.0) == math.inf
    torch.testing.assert_close(
        mse_to_psnr(torch.tensor([1.0, 1e-4])), torch.tensor([0.0, 40.0]), atol=1e-5, rtol=0
    )
    with pytest.raises(ValueError, match="mse"):
        mse_to_psnr(-1.0)


def test_psnr_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\(4, 4, 3\).*\(4, 5, 3\)"):
        psnr(torch.zeros(4, 4, 3), torch.zeros(4, 5, 3))
    with pytest.raises(ValueError, match=r"\(H, W, C\)"):
        psnr(torch.zeros(16, 3), torch.zeros(16, 3))


# ---- SSIM -------------------------------------------------------------------------------------


def test_ssim_identical_images_is_one():
    image = torch.rand(20, 30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    value, ssim_map = ssim(image, image, return_map=True)
    assert ssim_map.shape == (10, 20, 3)
    torch.testing.assert_close(ssim_map, torch.ones_like(ssim_map), atol=1e-12, rtol=0)
    assert float(value) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("shape", [(11, 11), (32, 32), (17, 40), (64, 23), (100, 73)])
def test_ssim_matches_skimage_on_random_images(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    a = rng.random((*shape, 3))
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1)
    reference = _skimage_ssim(a, b)
    assert abs(float(ssim(torch.from_numpy(a), torch.from_numpy(b))) - reference) < 1e-10
    # float32 stays well inside the 1e-5 budget.
    value32 = ssim(torch.from_numpy(a).float(), torch.from_numpy(b).float())
    assert value32.dtype == torch.float32 and abs(float(value32) - reference) < 1e-5


@pytest.mark.parametrize("shape", [(48, 64), (37, 29)])
def test_ssim_matches_skimage_on_structured_images(shape):
    a, b = _structured_pair(*shape)
    reference = _skimage_ssim(a, b)
    assert abs(float(ssim(torch.from_numpy(a), torch.from_numpy(b))) - reference) < 1e-10
    # Anti-correlated content drives SSIM negative; still matched.
    assert (
        abs(float(ssim(torch.from_numpy(a), torch.from_numpy(1 - a))) - _skimage_ssim(a, 1 - a))
        < 1e-10
    )


def test_ssim_batch_equals_per_image_and_map_mean():
    a, b = _structured_pair(30, 40)
    c, d = _structured_pair(30, 40, seed=5)
    pred = torch.from_numpy(np.stack([a, c]))
    target = torch.from_numpy(np.stack([b, d]))
    values, maps = ssim(pred, target, return_map=True)
    assert values.shape == (2,) and maps.shape == (2, 20, 30, 3)
    torch.testing.assert_close(values[1], ssim(pred[1], target[1]))
    torch.testing.assert_close(values, maps.mean(dim=(1, 2, 3)))
    # The mean of per-channel SSIMs (skimage's reduction) equals the mean of the map.
    per_channel = [
        float(ssim(pred[0, ..., i : i + 1], target[0, ..., i : i + 1])) for i in range(3)
    ]
    assert float(values[0]) == pytest.approx(np.mean(per_channel), abs=1e-12)


def test_ssim_is_differentiable_and_symmetric():
    a, b = _structured_pair(24, 24)
    pred = torch.from_numpy(b).requires_grad_(True)
    target = torch.from_numpy(a)
    loss = 1 - ssim(pred, target)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
    with torch.no_grad():
        assert float(ssim(target, pred)) == pytest.approx(float(ssim(pred, target)), abs=1e-12)


def test_ssim_rejects_bad_arguments():
    image = torch.zeros(8, 12, 3)
    with pytest.raises(ValueError, match="exceeds the image size 8x12"):
        ssim(image, image)
    with pytest.raises(ValueError, match="odd"):
        ssim(image, image, window_size=4)
    with pytest.raises(ValueError, match="differ"):
        ssim(image, torch.zeros(8, 12, 1), window_size=3)


# ---- kornia -----------------------------------------------------------------------------------


def test_kornia_ssim_interior_and_border_difference():
    kornia = pytest.importorskip("kornia")
    a, b = _structured_pair(48, 64)
    pred, target = torch.from_numpy(a), torch.from_numpy(b)
    paper, paper_map = ssim(pred, target, return_map=True)
    # kornia's "same" map equals ours wherever its window does not reach the reflected border.
    kornia_map = kornia.metrics.ssim(pred.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], 11)
    interior = kornia_map[0, :, 5:-5, 5:-5].permute(1, 2, 0)
    torch.testing.assert_close(interior, paper_map, atol=1e-7, rtol=0)  # kornia adds eps=1e-12
    # The full-map mean differs by the border effect documented in kornia_ssim (+3.4e-3 here).
    same = kornia_ssim(pred, target)
    assert float(paper) == pytest.approx(0.66160, abs=1e-5)
    assert float(same - paper) == pytest.approx(3.41e-3, abs=1e-4)
    assert abs(float(kornia_ssim(pred, target, padding="valid") - paper)) < 1e-8


def test_kornia_ssim_batched_and_differentiable():
    pytest.importorskip("kornia")
    a, b = _structured_pair(32, 32)
    pred = torch.from_numpy(np.stack([a, b])).float().requires_grad_(True)
    target = torch.from_numpy(np.stack([b, b])).float()
    values = kornia_ssim(pred, target)
    assert values.shape == (2,) and float(values[1].detach()) == pytest.approx(1.0, abs=1e-5)
    (1 - values).sum().backward()
    assert torch.isfinite(pred.grad).all()


# ---- relative MSE -----------------------------------------------------------------------------


def test_relative_mse_closed_form_and_noise_expectation():
    reference = torch.full((8, 8, 3), 0.5, dtype=torch.float64)
    # A constant offset d: (d^2) / (r^2 + eps) exactly.
    value, error_map = relative_mse(reference + 0.1, reference, return_map=True)
    assert error_map.shape == reference.shape
    assert math.isclose(float(value), 0.01 / (0.25 + 0.01), rel_tol=1e-12)
    # Zero-mean noise of std s: expectation s^2 / (r^2 + eps), within the sample's error.
    generator = torch.Generator().manual_seed(0)
    big = torch.full((200, 200, 3), 0.5, dtype=torch.float64)
    noisy = big + 0.05 * torch.randn(big.shape, generator=generator, dtype=torch.float64)
    expected = 0.0025 / 0.26
    assert abs(float(relative_mse(noisy, big)) - expected) < 5 * expected * (2 / big.numel()) ** 0.5
    with pytest.raises(ValueError, match="differ"):
        relative_mse(reference, reference[:4])
    with pytest.raises(ValueError, match="epsilon"):
        relative_mse(reference, reference, epsilon=0.0)
