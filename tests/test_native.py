"""The native MLP kernels (nerf.fields.kernels.native) against the PyTorch ops they replace."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from nerf.fields.encoding import PositionalEncoding
from nerf.fields.kernels import native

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


SPECIALS = [float("nan"), -float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e-40, -1e-40]


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_relu_masks_keep_nan_and_inf_as_pytorch_does(dtype):
    """NaN of either sign passes, +inf passes, -inf and both zeros mask (x <= 0 ? 0 : x), in
    the ReLU backward (both dtypes) and the bfloat16 ReLU, although the kernels are built with
    -ffast-math."""
    values = torch.tensor(SPECIALS * 40).reshape(-1, 8).to(dtype)  # 40 rows of every special
    assert values.isnan().any(1).all() and torch.signbit(values[:, 1]).all()
    grad = torch.arange(1.0, values.numel() + 1).reshape(values.shape).to(dtype)
    expected = torch.ops.aten.threshold_backward(grad, values, 0)
    grad_pre, _, _ = native.relu_grad_colsum(grad.clone(), values.contiguous())
    assert torch.equal(grad_pre, expected)
    if dtype == torch.bfloat16:
        relu = native.relu_(values.clone())
        expected_relu = values.relu()
        same = (relu == expected_relu) | (relu.isnan() & expected_relu.isnan())
        assert same.all()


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
    # The exact sin / cos (numpy, float64) of the float32 products f_k x the kernel also forms,
    # in the module's layout. (Not torch's float32 sin: its first multi-threaded call in a
    # process has been seen to return one thread's half at 1.5e-4 accuracy.)
    scaled = (x[:, None, :] * encoding.frequencies[:, None]).double().numpy()
    trig = torch.from_numpy(np.stack([np.sin(scaled), np.cos(scaled)], axis=-2)).flatten(1)
    reference = torch.cat([x.double(), trig], -1) if include_input else trig
    assert torch.allclose(encoding(x).double(), reference, atol=1e-3)  # the same layout
    as_float = native.frequency_encode(x, encoding.frequencies, include_input, torch.float32)
    # sin / cos of arguments up to 2^9 * 1.5: a few float32 ulps of the argument reduction.
    torch.testing.assert_close(as_float.double(), reference, rtol=0, atol=2e-6)
    as_bf16 = native.frequency_encode(x, encoding.frequencies, include_input, torch.bfloat16)
    assert as_bf16.dtype == torch.bfloat16
    error = (as_bf16.double() - reference.double()).abs()
    assert (error <= BF16_ULP * reference.double().abs() + 2e-6).all()


def test_frequency_encode_takes_any_width_and_declines_other_inputs():
    x = 2.0 * torch.rand(101, 3, generator=torch.Generator().manual_seed(5)) - 1.0
    frequencies = torch.linspace(1.0, 8.0, 200)  # 3 (1 + 400) = 1203 columns
    scaled = (x[:, None, :] * frequencies[:, None]).double().numpy()  # (n, L, 3)
    trig = torch.from_numpy(np.stack([np.sin(scaled), np.cos(scaled)], axis=-2)).flatten(1)
    wide = native.frequency_encode(x, frequencies, True, torch.float32)
    torch.testing.assert_close(wide.double(), torch.cat([x.double(), trig], -1), rtol=0, atol=2e-6)
    assert native.frequency_encode(x.double(), frequencies, True, torch.float32) is None
    assert native.frequency_encode(x[:, None], frequencies, True, torch.float32) is None
    empty = native.frequency_encode(x[:0], frequencies[:4], True, torch.bfloat16)
    assert empty.shape == (0, 27)


def test_frequency_encode_and_row_dot_do_not_depend_on_the_thread_count():
    g = torch.Generator().manual_seed(6)
    x = 3.0 * torch.rand(9999, 3, generator=g) - 1.5
    frequencies = 2.0 ** torch.arange(6, dtype=torch.float32)
    h, w = torch.randn(9999, 128, generator=g).bfloat16(), torch.randn(128, generator=g)
    threads = torch.get_num_threads()
    results = []
    try:
        for count in (1, max(2, threads), 3):
            torch.set_num_threads(count)
            results.append(
                (
                    native.frequency_encode(x, frequencies, True, torch.bfloat16),
                    native.row_dot(h, w, torch.zeros(1)),
                )
            )
    finally:
        torch.set_num_threads(threads)
    for encoded, dot in results[1:]:
        assert torch.equal(encoded, results[0][0]) and torch.equal(dot, results[0][1])


def test_kernels_compile_into_a_fresh_cache_and_a_damaged_entry_is_rebuilt(tmp_path):
    code = "from nerf.fields.kernels import native; print(native.available())"
    env = {**os.environ, "NERF_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "True", out.stderr
    built = sorted(tmp_path.glob("mlp_kernels-*.so"))
    assert len(built) == 1 and not [p for p in tmp_path.iterdir() if p not in built]
    stamp = built[0].stat().st_mtime_ns
    again = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert again.stdout.strip() == "True" and built[0].stat().st_mtime_ns == stamp  # reused
    built[0].write_bytes(b"not a shared library")  # a damaged cache entry is built again
    rebuilt = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert rebuilt.stdout.strip() == "True", rebuilt.stderr
    assert built[0].read_bytes()[:4] == b"\x7fELF"
