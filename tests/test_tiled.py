"""The tiled AMX pass of the NeRF MLP (nerf.fields.kernels.tiled) against float64 module code."""

import ctypes

import pytest
import torch
import torch.nn.functional as F

from nerf import NeRFField, NeRFFieldOptions
from nerf.fields.kernels import native, tiled

pytestmark = pytest.mark.skipif(
    not native.amx_available(), reason="no AMX-BF16 on this CPU, or no native kernels"
)


def _inputs(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    positions = 3.0 * torch.rand(n, 3, generator=g) - 1.5
    directions = F.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return positions, directions, torch.randn(n, 3, generator=g), torch.randn(n, generator=g)


def _grads(field, run, n, dtype=torch.float32, seed=0):
    """Outputs and parameter gradients of a random linear functional of ``run``'s outputs."""
    positions, directions, w_rgb, w_sigma = (t.to(dtype) for t in _inputs(n, seed))
    field.zero_grad(set_to_none=True)
    rgb, sigma = run(field, positions, directions)
    ((rgb.to(dtype) * w_rgb).sum() + (sigma.to(dtype) * w_sigma).sum()).backward()
    return rgb.detach().double(), sigma.detach().double(), [p.grad for p in field.parameters()]


def _module(field, positions, directions):
    field.options.kernel = "module"
    return field(positions, directions)


def _autocast(field, positions, directions):
    field.options.kernel = "module"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        return field(positions, directions)


def _tiled(field, positions, directions):
    return tiled.tiled_forward(field, positions, directions)


@pytest.mark.parametrize(
    "options",
    [
        dict(depth=4, width=128, skips=[2], head_width=64, position_frequencies=6),
        dict(depth=3, width=40, skips=[1, 2], head_width=24, direction_frequencies=2),
        dict(depth=2, width=16, skips=[], view_dependent=False, density_activation="relu"),
        dict(depth=2, width=96, skips=[1], head_width=8, position_frequencies=0),
    ],
    ids=["cpu-yaml", "odd-widths-two-skips", "no-view-relu", "no-encoding"],
)
# 2,000 points: 16 tiles, the last one short; 5,000: 40 tiles (and padding rows).
@pytest.mark.parametrize("n", [2000, 5000])
def test_tiled_is_as_accurate_as_autocast(options, n):
    """Against float64 module code, the tiled pass errs no more than bf16 autocast does, in the
    outputs and in every parameter gradient (both round the same operands to bf16). With fewer
    points the comparison is noise: a bias gradient summed over 45 rows that nearly cancel
    differs by up to 4x between any two bf16 passes (the layer-at-a-time one included)."""
    torch.manual_seed(0)
    field = NeRFField(NeRFFieldOptions(**options, density_bias=-0.5))
    exact = NeRFField(field.options).double()
    exact.load_state_dict(field.state_dict())
    rgb_ref, sigma_ref, g_ref = _grads(exact, _module, n, torch.float64)
    rgb_auto, sigma_auto, g_auto = _grads(field, _autocast, n)
    rgb, sigma, g_tiled = _grads(field, _tiled, n)
    assert (rgb - rgb_ref).abs().max() <= 1.5 * (rgb_auto - rgb_ref).abs().max() + 1e-3
    rel = lambda s: ((s - sigma_ref).abs() / (1 + sigma_ref.abs())).max()  # noqa: E731
    assert rel(sigma) <= 1.5 * rel(sigma_auto) + 1e-3
    names = [name for name, _ in field.named_parameters()]
    for name, exact_g, auto_g, tiled_g in zip(names, g_ref, g_auto, g_tiled, strict=True):
        norm = exact_g.norm().clamp_min(1e-12)
        err = ((tiled_g.double() - exact_g).norm() / norm).item()
        err_auto = ((auto_g.double() - exact_g).norm() / norm).item()
        assert err < 1.5 * err_auto + 5e-3, (name, err, err_auto)


@pytest.mark.parametrize("n", [1, 45, 97])
def test_padding_rows_change_nothing(n):
    """Rows are padded to a multiple of 32 inside: the same points among others that get no
    gradient give the same outputs and bit-for-bit the same gradients (one tile either way)."""
    torch.manual_seed(3)
    field = NeRFField(NeRFFieldOptions(depth=3, width=48, skips=[1], head_width=40))
    rows = -(-n // 32) * 32
    positions, directions, w_rgb, w_sigma = _inputs(rows, seed=5)
    results = []
    for count in (n, rows):
        field.zero_grad(set_to_none=True)
        rgb, sigma = tiled.tiled_forward(field, positions[:count], directions[:count])
        ((rgb[:n] * w_rgb[:n]).sum() + (sigma[:n] * w_sigma[:n]).sum()).backward()
        results.append((rgb[:n].detach(), sigma[:n].detach(), [p.grad for p in field.parameters()]))
    (rgb_a, sigma_a, grads_a), (rgb_b, sigma_b, grads_b) = results
    assert torch.equal(rgb_a, rgb_b) and torch.equal(sigma_a, sigma_b)
    for a, b in zip(grads_a, grads_b, strict=True):
        assert torch.equal(a, b)


def test_tiled_is_deterministic_and_density_matches_forward():
    torch.manual_seed(1)
    field = NeRFField(NeRFFieldOptions(depth=4, width=64, skips=[2], head_width=32))
    first = _grads(field, _tiled, 3000)
    again = _grads(field, _tiled, 3000)
    for a, b in zip(first[2], again[2], strict=True):
        assert torch.equal(a, b)
    positions, directions, *_ = _inputs(3000)
    with torch.no_grad():
        _, sigma = tiled.tiled_forward(field, positions, directions)
        density = tiled.tiled_density(field, positions.view(30, 100, 3))
    assert density.shape == (30, 100)
    assert torch.equal(density.reshape(-1), sigma)


@pytest.mark.parametrize("used", ["rgb", "sigma"])
def test_an_unused_output_leaves_its_head_without_gradient(used):
    torch.manual_seed(4)
    field = NeRFField(NeRFFieldOptions(depth=3, width=32, skips=[1], head_width=32))
    positions, directions, *_ = _inputs(200)
    grads = {}
    for run in (_autocast, _tiled):
        field.zero_grad(set_to_none=True)
        rgb, sigma = run(field, positions, directions)
        (rgb.float().sum() if used == "rgb" else sigma.float().sum()).backward()
        grads[run] = {name: p.grad for name, p in field.named_parameters()}
    for name, reference in grads[_autocast].items():
        got = grads[_tiled][name]
        assert (got is None) == (reference is None), name
        if reference is not None:
            assert (got - reference).norm() <= 0.05 * reference.norm() + 1e-6, name
    assert grads[_tiled]["density_head.weight" if used == "rgb" else "color_out.weight"] is None


def test_the_kernel_declines_bad_tables():
    field = NeRFField(NeRFFieldOptions(depth=2, width=32, skips=[], head_width=32))
    net = tiled._Network(field, 64)
    positions, directions, *_ = _inputs(64)
    assert net.encode(field, positions, directions)

    def run(rows=64, tile_rows=tiled.TILE_ROWS):
        return native.amx_run(net.library, False, net.buffers, net.layers, rows, tile_rows)

    assert run() == 0
    assert run(rows=48) == native.AMX_BAD_TABLE  # rows % 32
    assert run(tile_rows=40) == native.AMX_BAD_TABLE  # tile rows % 32
    h0 = net.buffers[net.index["h0"]]
    h0.width = 48  # not the layer's padded width
    assert run() == native.AMX_BAD_TABLE
    h0.width = 32
    # A layer reading a buffer no earlier layer wrote: the first two layers swapped.
    first, second = native.AmxLayer(), native.AmxLayer()
    ctypes.pointer(first)[0], ctypes.pointer(second)[0] = net.layers[0], net.layers[1]
    net.layers[0], net.layers[1] = second, first
    assert run() == native.AMX_BAD_TABLE
    net.layers[0], net.layers[1] = first, second
    assert run() == 0
    net.buffers[net.index["position"]].data = None  # an input with no data
    assert run() == native.AMX_BAD_TABLE


def test_bad_inputs_are_refused():
    field = NeRFField(NeRFFieldOptions(depth=2, width=32, skips=[]))
    positions, directions, *_ = _inputs(10)
    with pytest.raises(ValueError, match="one shape"):
        tiled.tiled_forward(field, positions, directions[:9])
    with pytest.raises(ValueError, match="one shape"):
        tiled.tiled_forward(field, positions.view(5, 6), directions.view(5, 6))
    with pytest.raises(ValueError, match="no gradient for its inputs"):
        tiled.tiled_forward(field, positions.requires_grad_(), directions)


def test_a_graph_can_be_back_propagated_twice_and_a_new_kernel_does_not_strand_it():
    torch.manual_seed(6)
    field = NeRFField(NeRFFieldOptions(depth=3, width=32, skips=[1], head_width=32, kernel="amx"))
    positions, directions, w_rgb, w_sigma = _inputs(100)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        rgb, sigma = field(positions, directions)
    assert _node(rgb) == "_TiledNeRFBackward"
    loss = (rgb * w_rgb).sum() + (sigma * w_sigma).sum()
    first = torch.autograd.grad(loss, list(field.parameters()), retain_graph=True)
    field.options.kernel = "torch"  # the backward runs what ran forward
    again = torch.autograd.grad(loss, list(field.parameters()))
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a, b)


def _node(output: torch.Tensor) -> str:
    node = output.grad_fn
    while node is not None and "NeRF" not in type(node).__name__:
        node = node.next_functions[0][0] if node.next_functions else None
    return type(node).__name__


@pytest.mark.parametrize(
    ("width", "kernel", "bf16", "expected"),
    [
        (128, "auto", True, "_TiledNeRFBackward"),
        (160, "auto", True, "_FusedNeRFBackward"),
        (160, "amx", True, "_TiledNeRFBackward"),
        (64, "amx", False, "_FusedNeRFBackward"),  # float32: layer by layer
        (64, "native", True, "_FusedNeRFBackward"),
        (64, "torch", True, "_FusedNeRFBackward"),
        (64, "module", True, "NoneType"),
    ],
)
def test_the_kernel_option_picks_the_pass(width, kernel, bf16, expected):
    field = NeRFField(
        NeRFFieldOptions(depth=1, width=width, skips=[], head_width=32, kernel=kernel)
    )
    positions, directions, *_ = _inputs(40)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        rgb, _ = field(positions, directions)
    assert _node(rgb) == expected
