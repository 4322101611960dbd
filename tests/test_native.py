"""The native MLP kernels (nerf.native) against the PyTorch ops they replace."""

import os
import subprocess
import sys

import pytest
import torch

from nerf import native
from nerf.encoding import PositionalEncoding

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler / OpenMP torch")

BF16_ULP = 2.0**-8  # relative spacing of bfloat16 values


def _gradients(n: int, c: int, dtype: torch.dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    grad = torch.randn(n, c, generator=g).to(dtype)
    # A ReLU output: about half exact zeros, including negative zeros.
    output = torch.randn(n, c, generator=g).relu().to(dtype)
    output[torch.rand(n, c, generator=g) < 0.05] = -0.0
    return grad, output


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
@pytest.mark.parametrize("shape", [(5000, 128), (777, 64), (3, 1)])
def test_relu_grad_colsum_matches_threshold_backward(dtype, shape):
    grad, output = _gradients(*shape, dtype)
    expected = torch.ops.aten.threshold_backward(grad, output, 0)
    result = native.relu_grad_colsum(grad.clone(), output)
    assert result is not None
    grad_pre, bias, head = result
    assert head is None and bias.dtype == torch.float32
    assert torch.equal(grad_pre, expected)  # the mask is exact
    reference = expected.double().sum(0)
    # float32 accumulation over blocks: far below one bfloat16 rounding of the sum.
    bound = 1e-6 * expected.double().abs().sum(0) + 1e-30
    assert ((bias.double() - reference).abs() <= bound).all()


def test_relu_grad_colsum_without_relu_sums_only():
    grad, _ = _gradients(3000, 32, torch.bfloat16)
    before = grad.clone()
    grad_pre, bias, _ = native.relu_grad_colsum(grad, None)
    assert torch.equal(grad_pre, before)
    reference = before.double().sum(0)
    assert ((bias.double() - reference).abs() <= 1e-6 * before.double().abs().sum(0)).all()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_relu_grad_colsum_folds_a_one_output_head(dtype):
    """With a density head (gradient r, weight w) the pass adds r w^T before the mask and returns
    the head's weight gradient r^T output."""
    n, c = 4000, 128
    grad, output = _gradients(n, c, dtype, seed=1)
    g = torch.Generator().manual_seed(2)
    r, w = torch.randn(n, generator=g), torch.randn(c, generator=g)
    grad_pre, bias, head = native.relu_grad_colsum(grad.clone(), output, (r, w))
    exact = (grad.double() + r.double()[:, None] * w.double()) * (output.double() > 0)
    # One rounding to the gradient's dtype (bfloat16: half an ulp; float32: a few ulps).
    tolerance = BF16_ULP if dtype == torch.bfloat16 else 1e-6
    assert ((grad_pre.double() - exact).abs() <= tolerance * exact.abs() + 1e-30).all()
    stored = grad_pre.double()
    assert ((bias.double() - stored.sum(0)).abs() <= 1e-6 * stored.abs().sum(0)).all()
    head_exact = r.double() @ output.double()
    head_bound = 1e-6 * (r.double().abs() @ output.double().abs())
    assert ((head.double() - head_exact).abs() <= head_bound).all()


def test_relu_grad_colsum_declines_what_it_cannot_take():
    grad, output = _gradients(64, 16, torch.bfloat16)
    assert native.relu_grad_colsum(grad.t(), output.t()) is None  # not contiguous
    assert native.relu_grad_colsum(grad, output.float()) is None  # mixed dtypes
    assert native.relu_grad_colsum(grad.double(), output.double()) is None
    assert native.relu_grad_colsum(grad, None, (torch.ones(64), torch.ones(16))) is None


def test_results_do_not_depend_on_the_thread_count():
    grad, output = _gradients(10_000, 64, torch.bfloat16)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = native.relu_grad_colsum(grad.clone(), output)
        torch.set_num_threads(max(2, threads))
        many = native.relu_grad_colsum(grad.clone(), output)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], many[0])
    torch.testing.assert_close(one[1], many[1], rtol=1e-6, atol=1e-6)


def test_relu_in_place_matches_torch():
    x = torch.randn(1000, 33).bfloat16()
    x[0, :5] = -0.0
    expected = x.relu()
    result = native.relu_(x)
    assert result.data_ptr() == x.data_ptr() and torch.equal(result, expected)


def test_row_dot_matches_float64():
    g = torch.Generator().manual_seed(3)
    h = torch.randn(3000, 128, generator=g).bfloat16()
    w, b = torch.randn(1, 128, generator=g), torch.tensor([0.25])
    out = native.row_dot(h, w, b)
    exact = h.double() @ w.double()[0] + 0.25
    bound = 1e-6 * (h.double().abs() @ w.double().abs()[0]) + 1e-7
    assert out.dtype == torch.float32 and ((out.double() - exact).abs() <= bound).all()


@pytest.mark.parametrize("n_frequencies,include_input", [(10, True), (4, True), (6, False)])
def test_frequency_encode_matches_positional_encoding(n_frequencies, include_input):
    encoding = PositionalEncoding(3, n_frequencies, include_input=include_input)
    x = 3.0 * torch.rand(5000, 3, generator=torch.Generator().manual_seed(4)) - 1.5
    reference = encoding(x)
    as_float = native.frequency_encode(x, encoding.frequencies, include_input, torch.float32)
    # sin / cos of arguments up to 2^9 * 1.5: a few float32 ulps of the argument reduction.
    torch.testing.assert_close(as_float, reference, rtol=0, atol=2e-6)
    as_bf16 = native.frequency_encode(x, encoding.frequencies, include_input, torch.bfloat16)
    assert as_bf16.dtype == torch.bfloat16
    error = (as_bf16.double() - reference.double()).abs()
    assert (error <= BF16_ULP * reference.double().abs() + 2e-6).all()


def test_frequency_encode_declines_encodings_wider_than_its_tile():
    x = torch.rand(100, 3)
    wide = 2.0 ** torch.arange(200, dtype=torch.float32)  # 3 (1 + 400) = 1203 columns
    assert native.frequency_encode(x, wide, True, torch.bfloat16) is None
    assert native.frequency_encode(x.double(), wide[:4], True, torch.float32) is None


def test_kernels_compile_into_a_fresh_cache_and_can_be_switched_off(tmp_path):
    code = "from nerf import native; print(native.available())"
    env = {**os.environ, "NERF_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "True", out.stderr
    built = sorted(tmp_path.glob("mlp_kernels-*.so"))
    assert len(built) == 1 and not [p for p in tmp_path.iterdir() if p not in built]
    stamp = built[0].stat().st_mtime_ns
    again = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert again.stdout.strip() == "True" and built[0].stat().st_mtime_ns == stamp  # reused
    off = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "NERF_NATIVE": "0"},
        capture_output=True,
        text=True,
    )
    assert off.stdout.strip() == "False"
