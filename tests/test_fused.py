"""The hand-fused NeRF MLP (nerf.fields.kernels.fused) against the module code it replaces."""

import pytest
import torch
import torch.nn.functional as F

from nerf import NeRFField, NeRFFieldOptions
from nerf.fields.kernels import dispatch, native


@pytest.fixture(params=["amx", "native", "torch"])
def kernel(request, monkeypatch):
    """The ``field.mlp.kernel`` a test runs its fused calls with: the tiled AMX pass for bf16
    (where the CPU has it; elsewhere, and in float32, its fallback: the native kernels layer by
    layer), the native kernels around oneDNN's products, and PyTorch ops only. Checks at the end
    that the native kernels really ran, or (``torch``) were never called."""
    if request.param != "torch" and not native.available():
        pytest.skip("native kernels unavailable")
    ran = []

    def counted(function):
        def run(*args, **kwargs):
            result = function(*args, **kwargs)
            ran.append(result is not None)
            return result

        return run

    for name in ("relu_grad_colsum", "frequency_encode", "row_dot", "relu_"):
        monkeypatch.setattr(native, name, counted(getattr(native, name)))
    yield request.param
    if request.param == "torch":
        assert not ran  # no native code at all
    else:
        assert any(ran)  # the native kernels ran (some decline float32 inputs)


def _inputs(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    positions = 3.0 * torch.rand(n, 3, generator=g) - 1.5
    directions = F.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return positions, directions, torch.randn(n, 3, generator=g), torch.randn(n, generator=g)


def _fused_node(output: torch.Tensor) -> str | None:
    """The fused autograd node ``output`` came out of (through reshape / view nodes):
    ``"layers"`` (nerf.fields.kernels.fused), ``"tiles"`` (nerf.fields.kernels.tiled) or ``None``."""
    node, seen = output.grad_fn, 0
    names = {"_FusedNeRFBackward": "layers", "_TiledNeRFBackward": "tiles"}
    while node is not None and seen < 4:
        if type(node).__name__ in names:
            return names[type(node).__name__]
        node = node.next_functions[0][0] if node.next_functions else None
        seen += 1
    return None


def _run(field: NeRFField, kernel: str, bf16: bool, n: int = 700):
    """Outputs and parameter gradients of a random linear functional of (rgb, sigma), with
    ``field.mlp.kernel = kernel``."""
    positions, directions, w_rgb, w_sigma = _inputs(n)
    field.options.kernel = kernel
    field.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        rgb, sigma = field(positions, directions)
    expected = None
    if kernel != "module":
        tiles = kernel in ("amx", "auto") and bf16 and native.amx_available()
        expected = "tiles" if tiles else "layers"  # (these tests' networks are narrow)
    assert _fused_node(rgb) == expected
    ((rgb.float() * w_rgb).sum() + (sigma.float() * w_sigma).sum()).backward()
    grads = [p.grad.clone() for p in field.parameters()]
    return rgb.detach().float(), sigma.detach().float(), grads


@pytest.mark.parametrize(
    "options",
    [
        dict(depth=4, width=32, skips=[2], density_activation="softplus", density_bias=-0.5),
        dict(depth=3, width=24, skips=[1, 2], density_activation="relu", view_dependent=False),
        dict(depth=2, width=16, skips=[], head_width=8, position_frequencies=0),
    ],
    ids=["skip-softplus", "two-skips-relu-no-view", "no-skip-no-encoding"],
)
# 20,000 points: the weight gradients are summed over blocks of rows (nerf.fields.kernels.fused._weight_grad).
@pytest.mark.parametrize("n", [700, 20_000])
def test_fused_float32_equals_module_code(options, n, kernel):
    torch.manual_seed(0)
    field = NeRFField(NeRFFieldOptions(**options))
    rgb_ref, sigma_ref, grads_ref = _run(field, "module", bf16=False, n=n)
    rgb, sigma, grads = _run(field, kernel, bf16=False, n=n)
    torch.testing.assert_close(rgb, rgb_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sigma, sigma_ref, rtol=1e-5, atol=1e-6)
    names = [name for name, _ in field.named_parameters()]
    for name, g, g_ref in zip(names, grads, grads_ref, strict=True):
        scale = g_ref.abs().max().clamp_min(1e-12)
        assert (g - g_ref).abs().max() / scale < 1e-5, name


@pytest.mark.parametrize("n", [2000, 20_000])
def test_fused_bf16_is_as_accurate_as_autocast(n, kernel):
    """Against the float32 gradient, the fused bf16 pass errs no more than autocast does (both
    round the same operands to bf16; the deep trunk layers err most for both, where ReLU masks
    flip). Softplus density, as in the configs: a
    ReLU density's derivative is a step at 0 that any rounding of the density flips, which makes
    its bias gradient a count of flips for both paths."""
    torch.manual_seed(1)
    field = NeRFField(
        NeRFFieldOptions(depth=4, width=64, skips=[2], head_width=32, density_activation="softplus")
    )
    rgb_ref, sigma_ref, exact = _run(field, "module", bf16=False, n=n)
    _, _, autocast = _run(field, "module", bf16=True, n=n)
    rgb, sigma, fused = _run(field, kernel, bf16=True, n=n)
    assert (rgb - rgb_ref).abs().max() < 2e-2
    assert ((sigma - sigma_ref).abs() / (1 + sigma_ref.abs())).max() < 3e-2
    for g_exact, g_auto, g_fused in zip(exact, autocast, fused, strict=True):
        norm = g_exact.norm()
        err_fused = ((g_fused - g_exact).norm() / norm).item()
        err_auto = ((g_auto - g_exact).norm() / norm).item()
        assert err_fused < 0.15
        assert err_fused < 1.5 * err_auto + 5e-3


def test_fused_density_equals_module_density(kernel):
    torch.manual_seed(2)
    field = NeRFField(NeRFFieldOptions(depth=3, width=32, skips=[1], density_bias=-0.2))
    positions, *_ = _inputs(300)
    field.options.kernel = "module"
    reference = field.density(positions)
    field.options.kernel = kernel
    with torch.no_grad():
        fused = field.density(positions)
        _, sigma = field(positions, F.normalize(positions, dim=-1))
    torch.testing.assert_close(fused, reference.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sigma, reference.detach(), rtol=1e-5, atol=1e-6)


def test_inputs_that_need_gradients_take_the_module_path():
    """The fused pass gives no input gradients, so such calls must not use it."""
    torch.manual_seed(3)
    field = NeRFField(NeRFFieldOptions(depth=2, width=16, skips=[]))
    positions, directions, *_ = _inputs(50)
    positions = positions.clone().requires_grad_(True)
    rgb, sigma = field(positions, directions)
    (sigma.sum() + rgb.sum()).backward()
    assert positions.grad is not None and positions.grad.abs().sum() > 0
    empty = field(torch.zeros(0, 3), torch.zeros(0, 3))
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,)


@pytest.mark.parametrize("used", ["rgb", "sigma"])
def test_an_unused_output_leaves_its_head_without_gradient(used, kernel):
    """As in the module code: parameters that only feed an unused output get no gradient."""
    torch.manual_seed(4)
    field = NeRFField(NeRFFieldOptions(depth=3, width=16, skips=[1], head_width=8))
    positions, directions, *_ = _inputs(64)
    results = {}
    for fused in (False, True):
        field.options.kernel = kernel if fused else "module"
        field.zero_grad(set_to_none=True)
        rgb, sigma = field(positions, directions)
        assert (_fused_node(rgb) is not None) == fused
        (rgb.sum() if used == "rgb" else sigma.sum()).backward()
        results[fused] = {n: p.grad for n, p in field.named_parameters()}
    for name, reference in results[False].items():
        fused = results[True][name]
        assert (fused is None) == (reference is None), name
        if reference is not None:
            torch.testing.assert_close(fused, reference, rtol=1e-5, atol=1e-7)
    unused_head = "density_head.weight" if used == "rgb" else "color_out.weight"
    assert results[True][unused_head] is None


def test_non_float32_fields_take_the_module_path():
    torch.manual_seed(5)
    field = NeRFField(NeRFFieldOptions(depth=2, width=8, skips=[])).double()
    positions, directions, *_ = _inputs(10)
    rgb, sigma = field(positions.double(), directions.double())
    assert rgb.dtype == sigma.dtype == torch.float64 and _fused_node(rgb) is None


def test_torch_and_native_kernels_agree_in_bf16():
    """``kernel: torch`` runs the same fused pass as ``native`` with PyTorch ops in place of
    the C kernels: under bf16 the two round the same operands, so they agree to a few bf16
    roundings (the C kernels sum in another order)."""
    if not native.available():
        pytest.skip("native kernels unavailable")
    torch.manual_seed(6)
    field = NeRFField(NeRFFieldOptions(depth=4, width=64, skips=[2], head_width=32))
    rgb_t, sigma_t, grads_t = _run(field, "torch", bf16=True, n=3000)
    rgb_n, sigma_n, grads_n = _run(field, "native", bf16=True, n=3000)
    torch.testing.assert_close(rgb_t, rgb_n, rtol=0, atol=2e-2)
    torch.testing.assert_close(sigma_t, sigma_n, rtol=3e-2, atol=3e-2)
    for g_t, g_n in zip(grads_t, grads_n, strict=True):
        assert (g_t - g_n).norm() <= 0.05 * g_n.norm() + 1e-6


@pytest.mark.parametrize(
    ("kernel", "width", "dtype", "amx", "expected"),
    [
        ("auto", 128, torch.bfloat16, True, "amx"),
        ("auto", 160, torch.bfloat16, True, "native"),
        ("auto", 64, torch.float32, True, "native"),
        ("auto", 64, torch.bfloat16, False, "native"),
        ("amx", 160, torch.bfloat16, True, "amx"),
        ("amx", 64, torch.float32, True, "native"),
        ("amx", 64, torch.bfloat16, False, "native"),
        ("native", 64, torch.bfloat16, True, "native"),
        ("torch", 64, torch.bfloat16, True, "torch"),
    ],
)
def test_the_kernel_option_picks_the_pass(monkeypatch, kernel, width, dtype, amx, expected):
    monkeypatch.setattr(native, "amx_available", lambda: amx)
    monkeypatch.setattr(native, "available", lambda: True)
    assert dispatch.fused_pass(kernel, width, dtype) == expected
    # Without native kernels nothing but PyTorch ops can run.
    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(native, "amx_available", lambda: False)
    assert dispatch.fused_pass(kernel, width, dtype) == "torch"


def test_the_kernel_option_is_checked_and_module_runs_the_module_code():
    with pytest.raises(ValueError, match="kernel must be one of auto, module, torch, native, amx"):
        NeRFField(NeRFFieldOptions(depth=1, width=8, skips=[], kernel="fused"))
    field = NeRFField(NeRFFieldOptions(depth=2, width=16, skips=[], kernel="module"))
    positions, directions, *_ = _inputs(40)
    for bf16 in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            rgb, _ = field(positions, directions)
        assert _fused_node(rgb) is None
