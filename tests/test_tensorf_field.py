"""The factorised (TensoRF) field: exact rank-R reconstruction, the plane and line interpolation
against a float64 per-point reference, upsampling that keeps the field, the optimiser across an
upsampling, the config checks, and a real training run through the occupancy grid."""

from __future__ import annotations

import pytest
import torch
from conftest import REPO, smoke_overrides, write_blob_dataset

from nerf.config import ConfigError, config_from_dict, load_config
from nerf.fields.factors import LINE_AXIS, PLANE_AXES, VectorMatrixFactors, vm_coordinates
from nerf.fields.kernels import native
from nerf.fields.tensorf import TensorfField, TensorfFieldOptions

pytestmark = pytest.mark.usefixtures("one_thread")

PATHS = [
    pytest.param(False, id="torch"),
    pytest.param(
        True,
        id="native",
        marks=pytest.mark.skipif(not native.available(), reason="native kernels unavailable"),
    ),
]


def _factors(resolution: int, components: int, *, sparse: bool = False, seed: int = 0):
    torch.manual_seed(seed)
    factors = VectorMatrixFactors(resolution, components, 1.0, sparse_updates=False).double()
    if sparse:  # .double() makes new tensors: mark those
        from nerf.fields.sparse import mark_row_sparse

        mark_row_sparse(factors.planes)
        mark_row_sparse(factors.lines)
    return factors


def _field(resolution: int, density: int = 3, appearance: int = 2) -> TensorfField:
    options = TensorfFieldOptions(
        aabb=[-1.0, -0.5, 0.0, 1.0, 1.5, 3.0],
        resolution=resolution,
        initial_resolution=resolution,
        upsample_progress=[],
        density_components=density,
        appearance_components=appearance,
        appearance_dim=4,
        mlp_width=8,
        sparse_updates=False,
    )
    return TensorfField(options).double()


@pytest.mark.parametrize("use_native", PATHS)
def test_the_factors_reconstruct_a_rank_r_tensor_exactly_at_the_vertices(use_native):
    """The density of a field whose factors are a known VM decomposition of rank R, at every
    vertex of the grid, is the dense tensor ``sum_r M^XY_r v^Z_r + M^XZ_r v^Y_r + M^YZ_r v^X_r``
    built by einsum."""
    res, rank = 6, 3
    field = _field(res, density=rank)
    field.density_factors.use_native = use_native
    generator = torch.Generator().manual_seed(1)
    planes = torch.randn(3, rank, res, res, generator=generator, dtype=torch.float64)
    lines = torch.randn(3, rank, res, generator=generator, dtype=torch.float64)
    with torch.no_grad():  # into the channels-last tables: row p R^2 + i R + j, row p R + k
        field.density_factors.planes.copy_(planes.permute(0, 2, 3, 1).reshape(-1, rank))
        field.density_factors.lines.copy_(lines.permute(0, 2, 1).reshape(-1, rank))
    dense = (
        torch.einsum("rxy,rz->xyz", planes[0], lines[0])
        + torch.einsum("rxz,ry->xyz", planes[1], lines[1])
        + torch.einsum("ryz,rx->xyz", planes[2], lines[2])
    )
    lo, hi = field.aabb[:3].double(), field.aabb[3:].double()
    axes = [torch.linspace(float(lo[a]), float(hi[a]), res, dtype=torch.float64) for a in range(3)]
    vertices = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)  # (R, R, R, 3)
    raw = field.raw_density(vertices).detach()
    torch.testing.assert_close(raw, dense, atol=1e-10, rtol=0)


def _reference(coords: list[list[float]], planes, lines, res: int):
    """Per point and pair, ``(plane values (C,), line values (C,), plane taps, line taps)`` in
    Python floats; taps are ``[(row, weight)]``."""
    out = []
    for point in coords:
        base, frac = [], []
        for x in point:
            b = min(max(int(x // 1), 0), res - 2)
            base.append(b)
            frac.append(x - b)
        pairs = []
        for (a, b), c in zip(PLANE_AXES, LINE_AXIS, strict=True):
            p = len(pairs)
            row = p * res * res + base[a] * res + base[b]
            fa, fb, fc = frac[a], frac[b], frac[c]
            plane_taps = [
                (row, (1 - fa) * (1 - fb)),
                (row + 1, (1 - fa) * fb),
                (row + res, fa * (1 - fb)),
                (row + res + 1, fa * fb),
            ]
            line_row = p * res + base[c]
            line_taps = [(line_row, 1 - fc), (line_row + 1, fc)]
            plane = [sum(w * planes[r][k] for r, w in plane_taps) for k in range(len(planes[0]))]
            line = [sum(w * lines[r][k] for r, w in line_taps) for k in range(len(lines[0]))]
            pairs.append((plane, line, plane_taps, line_taps))
        out.append(pairs)
    return out


@pytest.mark.parametrize("summed", [False, True], ids=["products", "summed"])
@pytest.mark.parametrize("sparse", [False, True], ids=["dense-grad", "row-sparse"])
@pytest.mark.parametrize("use_native", PATHS)
def test_interpolation_values_and_gradients_match_a_float64_per_point_reference(
    use_native, sparse, summed
):
    res, channels = 5, 3
    factors = _factors(res, channels, sparse=sparse)
    factors.use_native = use_native
    generator = torch.Generator().manual_seed(2)
    coords = torch.rand(7, 3, generator=generator, dtype=torch.float64) * (res - 1)
    coords[0] = torch.tensor([0.0, res - 1.0, 2.0])  # on the faces: the last cell
    coords[1] = torch.tensor([res - 1.0, res - 1.0, res - 1.0])
    coords[2] = torch.tensor([1.0, 2.0, 3.0])  # on vertices
    out = factors(coords, summed=summed)
    weights = torch.randn(out.shape, generator=generator, dtype=torch.float64)
    (out * weights).sum().backward()

    planes, lines = factors.planes.detach().tolist(), factors.lines.detach().tolist()
    reference = _reference(coords.tolist(), planes, lines, res)
    expected = torch.zeros(7, 3, channels, dtype=torch.float64)
    grad_planes = torch.zeros_like(factors.planes)
    grad_lines = torch.zeros_like(factors.lines)
    for n, pairs in enumerate(reference):
        for p, (plane, line, plane_taps, line_taps) in enumerate(pairs):
            for k in range(channels):
                expected[n, p, k] = plane[k] * line[k]
                g = float(weights[n] if summed else weights[n, p, k])
                for row, w in plane_taps:
                    grad_planes[row, k] += g * w * line[k]
                for row, w in line_taps:
                    grad_lines[row, k] += g * w * plane[k]
    if summed:
        expected = expected.sum(dim=(1, 2))
    torch.testing.assert_close(out.detach(), expected, atol=1e-10, rtol=0)
    torch.testing.assert_close(factors.planes.grad, grad_planes, atol=1e-10, rtol=0)
    torch.testing.assert_close(factors.lines.grad, grad_lines, atol=1e-10, rtol=0)
    if sparse:  # exactly the rows read are marked
        read_planes = {row for pairs in reference for _, _, taps, _ in pairs for row, _ in taps}
        read_lines = {row for pairs in reference for _, _, _, taps in pairs for row, _ in taps}
        assert set(factors.planes.touched_rows.nonzero()[:, 0].tolist()) == read_planes
        assert set(factors.lines.touched_rows.nonzero()[:, 0].tolist()) == read_lines


@pytest.mark.skipif(not native.available(), reason="native kernels unavailable")
@pytest.mark.parametrize("summed", [False, True], ids=["products", "summed"])
def test_native_and_torch_paths_agree_in_float32(summed):
    torch.manual_seed(4)
    factors = VectorMatrixFactors(17, 12, 0.3, sparse_updates=True)
    coords = torch.rand(2000, 3) * 16
    results = []
    for use_native in (True, False):
        factors.use_native = use_native
        out = factors(coords, summed=summed)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(5))
        (out * weights).sum().backward()
        grads = [t.grad.clone() for t in (factors.planes, factors.lines)]
        marks = [t.touched_rows.clone() for t in (factors.planes, factors.lines)]
        results.append((out.detach(), grads, marks))
        for t in (factors.planes, factors.lines):
            t.grad.zero_()
            t.touched_rows.zero_()
    (a, grads_a, marks_a), (b, grads_b, marks_b) = results
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(ga, gb, atol=1e-4, rtol=1e-5)
    for ma, mb in zip(marks_a, marks_b, strict=True):
        assert torch.equal(ma, mb)


@pytest.mark.parametrize("new", [9, 13], ids=["4-to-8-cells", "4-to-12-cells"])
def test_nested_upsampling_keeps_the_field_at_every_point(new):
    """When every old cell splits into whole new ones, the upsampled linear interpolant is the
    old one everywhere (a piecewise-linear function sampled at a refinement of its nodes)."""
    field = _field(5)
    points = torch.rand(300, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    lo, hi = field.aabb[:3].double(), field.aabb[3:].double()
    points = lo + points * (hi - lo)
    directions = torch.nn.functional.normalize(torch.randn(300, 3, dtype=torch.float64), dim=-1)
    raw = field.raw_density(points).detach()
    features = field.appearance_features(points).detach()
    rgb, sigma = (t.detach() for t in field(points, directions))
    field.upsample(new)
    assert field.resolution == new
    assert field.density_factors.planes.shape == (3 * new * new, 3)
    torch.testing.assert_close(field.raw_density(points).detach(), raw, atol=1e-10, rtol=0)
    torch.testing.assert_close(
        field.appearance_features(points).detach(), features, atol=1e-10, rtol=0
    )
    rgb_new, sigma_new = (t.detach() for t in field(points, directions))
    torch.testing.assert_close(rgb_new, rgb, atol=1e-10, rtol=0)
    torch.testing.assert_close(sigma_new, sigma, atol=1e-10, rtol=1e-10)


def test_upsampling_samples_the_old_interpolant_at_the_new_vertices():
    """Not nested (4 -> 6 cells): the new vertices still carry the old field's values exactly."""
    factors = _factors(5, 2)
    new = 7
    axis = torch.linspace(0.0, 4.0, new, dtype=torch.float64)
    vertices = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    before = factors(vertices).detach()
    factors.upsample(new)
    after = factors(vertices * (new - 1) / 4.0).detach()
    torch.testing.assert_close(after, before, atol=1e-10, rtol=0)


def test_the_schedule_nests_the_cells_and_the_optimiser_follows_the_new_tables(blob_dataset):
    options = TensorfFieldOptions(resolution=257, initial_resolution=65)
    assert [options.resolution_at(p) for p in (0.0, 0.1, 0.29, 0.3, 1.0)] == [
        65,
        129,
        129,
        257,
        257,
    ]
    from nerf.data import load_split
    from nerf.train.state import create_state, next_batch, train_step

    config = config_from_dict(
        {
            "field": {
                "kind": "tensorf",
                "separate_fine": False,
                "tensorf": {
                    "resolution": 9,
                    "initial_resolution": 5,
                    "upsample_progress": [0.5],
                    "density_components": 2,
                    "appearance_components": 2,
                    "mlp_width": 8,
                },
            },
            "sampling": {"rays_per_batch": 32},
            "render": {"n_coarse": 8, "n_fine": 0, "near": 2.0, "far": 6.0},
            "train": {"max_steps": 4, "max_seconds": None},
        }
    )
    images = load_split(blob_dataset, "train")
    state = create_state(config)
    for _ in range(4):
        train_step(state, next_batch(state, images), lr=1e-2)
    field = state.coarse
    assert field.resolution == 9
    tables = [field.density_factors.planes, field.density_factors.lines]
    tables += [field.appearance_factors.planes, field.appearance_factors.lines]
    held = state.optimizer.param_groups[0]["params"]
    assert len(held) == 4 and all(any(p is t for p in held) for t in tables)
    for table in tables:  # the moments are the new tables' size and have been used
        moments = state.optimizer.state[table]
        assert moments["exp_avg"].shape == table.shape
        assert float(moments["exp_avg"].abs().sum()) > 0
    # A checkpoint of the upsampled field loads into a field built at the initial resolution.
    fresh = TensorfField(config.field.tensorf)
    fresh.load_state_dict(field.state_dict())
    assert fresh.resolution == 9


@pytest.mark.parametrize("sparse", [False, True], ids=["dense-grad", "row-sparse"])
def test_the_l1_of_the_density_components_is_tensorf_s_and_its_gradient_the_sign(sparse):
    options = TensorfFieldOptions(
        resolution=4, initial_resolution=4, upsample_progress=[], l1_density=0.5,
        sparse_updates=sparse,
    )  # fmt: skip
    field = TensorfField(options)
    assert field.regularized
    loss = field.regularization()
    planes, lines = field.density_factors.planes, field.density_factors.lines
    expected = sum(
        planes.detach().reshape(3, -1)[p].abs().mean()
        + lines.detach().reshape(3, -1)[p].abs().mean()
        for p in range(3)
    )  # TensoRF: the sum over the pairs of the mean |component| of the plane and of the line
    torch.testing.assert_close(loss.detach(), 0.5 * expected)
    loss.backward()
    torch.testing.assert_close(planes.grad, 0.5 * 3 * planes.detach().sign() / planes.numel())
    torch.testing.assert_close(lines.grad, 0.5 * 3 * lines.detach().sign() / lines.numel())
    if sparse:
        assert bool(planes.touched_rows.all()) and bool(lines.touched_rows.all())
    assert field.appearance_factors.planes.grad is None


def test_parameter_count_is_the_fields():
    options = TensorfFieldOptions(
        resolution=11, initial_resolution=6, density_components=3, appearance_components=5,
        appearance_dim=7, mlp_width=9, mlp_depth=3, direction_frequencies=1,
    )  # fmt: skip
    field = TensorfField(options)
    assert options.parameter_count(6) == sum(p.numel() for p in field.parameters())
    field.upsample(11)
    assert options.parameter_count() == sum(p.numel() for p in field.parameters())


def test_coordinates_flag_points_outside_the_box_and_the_density_is_zero_there():
    field = _field(5)
    points = torch.tensor([[0.0, 0.5, 1.5], [1.5, 0.5, 1.5], [0.0, -0.6, 1.5]], dtype=torch.float64)
    coords, inside = vm_coordinates(points, field.aabb, 5)
    assert inside.tolist() == [True, False, False]
    assert float(coords.min()) >= 0.0 and float(coords.max()) <= 4.0
    sigma = field.density(points).detach()
    assert float(sigma[0]) > 0.0 and sigma[1:].tolist() == [0.0, 0.0]


def test_bad_options_name_their_key():
    preset = REPO / "configs" / "train" / "tensorf.yaml"
    with pytest.raises(ConfigError, match=r"key 'field\.tensorf\.resolution' must be >= init"):
        load_config(preset, ["field.tensorf.resolution=10"])
    with pytest.raises(ConfigError, match=r"key 'field\.tensorf\.upsample_progress' must be"):
        load_config(preset, ["field.tensorf.upsample_progress=[0.5,0.2]"])
    with pytest.raises(ConfigError, match=r"key 'field\.tensorf\.density_activation' must be"):
        load_config(preset, ["field.tensorf.density_activation=relu"])
    with pytest.raises(ConfigError, match=r"key 'field\.tensorf\.density_components' must be"):
        load_config(preset, ["field.tensorf.density_components=0"])


STEPS = 100


@pytest.fixture(scope="module")
def blob64(tmp_path_factory):
    return write_blob_dataset(
        tmp_path_factory.mktemp("blob64") / "blob", 64, {"train": 16, "val": 1, "test": 2}
    )


def test_tensorf_config_learns_a_64px_blob_far_above_a_constant_colour(blob64, tmp_path):
    """The tensorf preset, shrunk for CI (17 -> 33 vertices, 8 + 16 components, a 32-wide MLP, a
    32^3 occupancy grid): 100 steps of 256 rays through the occupancy grid and deferred colour
    beat the best constant colour of the test views by more than 15 dB (measured: 42.5 dB against
    13.4 dB, in ~8 s on one thread; the hash preset's test, shrunk alike: 23.5 dB)."""
    from nerf.evaluate import evaluate_run
    from nerf.train import train

    small = [
        "field.tensorf.resolution=33",
        "field.tensorf.initial_resolution=17",
        "field.tensorf.density_components=8",
        "field.tensorf.appearance_components=16",
        "field.tensorf.mlp_width=32",
        "occupancy.grid.resolution=32",
        "occupancy.grid.n_steps=96",
        "occupancy.grid.warmup_steps=16",
        "occupancy.grid.update_every=8",
        "sampling.rays_per_batch=256",
        "train.max_seconds=null",
        f"train.max_steps={STEPS}",
        "logging.val_views=0",
    ]
    config = load_config(
        REPO / "configs" / "train" / "tensorf.yaml", smoke_overrides(blob64, *small)
    )
    result = train(config, tmp_path / "run", echo=lambda m: None)
    assert result.step == STEPS
    report = evaluate_run(tmp_path / "run", progress=False, video_frames=0)
    baseline = report["baseline_constant_colour_psnr"]
    assert report["mean"]["psnr"] > baseline + 15.0, (report["mean"], baseline)
