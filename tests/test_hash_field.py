"""The hash-grid field: its encoding against a slow float64 reference, hash collisions, the
exact parameter count, the config checks, and a real training run through the occupancy grid."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from conftest import REPO, smoke_overrides, write_blob_dataset

from nerf.config import ConfigError, load_config
from nerf.fields.hash import HashField, HashFieldOptions
from nerf.fields.hashgrid import HASH_PRIMES, HashEncoding, level_resolutions
from nerf.fields.kernels import native

pytestmark = pytest.mark.usefixtures("one_thread")

PATHS = [
    pytest.param(False, id="torch"),
    pytest.param(
        True,
        id="native",
        marks=pytest.mark.skipif(not native.available(), reason="native kernels unavailable"),
    ),
]


def _reference_row(vertex: tuple[int, int, int], resolution: int, rows: int) -> int:
    """The spec of a level's row, in Python integers: dense when every vertex has a row."""
    i, j, k = vertex
    side = resolution + 1
    if rows == side**3:
        return i + side * (j + side * k)
    h = (i * HASH_PRIMES[0]) ^ (j * HASH_PRIMES[1]) ^ (k * HASH_PRIMES[2])
    return (h % 2**32) % rows


def _reference_corners(point: list[float], resolution: int, rows: int):
    """``[(row, weight)]`` of the eight corners of a point's cell, one point at a time."""
    base, frac = [], []
    for u in point:
        x = min(max(u * resolution, 0.0), float(resolution))
        b = min(math.floor(x), resolution - 1)
        base.append(b)
        frac.append(x - b)
    corners = []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                weight = 1.0
                for d, f in zip((dx, dy, dz), frac, strict=True):
                    weight *= f if d else 1.0 - f
                vertex = (base[0] + dx, base[1] + dy, base[2] + dz)
                corners.append((_reference_row(vertex, resolution, rows), weight))
    return corners


def _small_encoding(use_native: bool) -> HashEncoding:
    torch.manual_seed(3)
    # Levels of 2, 3, 4, 7, 12 cells a side, tables of at most 64 rows: the first two dense (27
    # and exactly 64 vertices), the others hashed.
    encoding = HashEncoding(5, 3, 6, 2, 12, sparse_updates=False).double()
    with torch.no_grad():
        encoding.table.normal_()
    encoding.use_native = use_native
    return encoding


@pytest.mark.parametrize("use_native", PATHS)
def test_encoding_values_and_gradients_match_a_float64_per_point_reference(use_native):
    encoding = _small_encoding(use_native)
    layout = encoding.layout
    assert [res for res, _, _ in layout] == [2, 3, 4, 7, 12]
    assert [rows for _, rows, _ in layout] == [27, 64, 64, 64, 64]
    generator = torch.Generator().manual_seed(0)
    unit = torch.rand(9, 3, generator=generator, dtype=torch.float64)
    unit[0] = torch.tensor([0.0, 1.0, 0.5])  # on the faces of the cube
    unit[1] = torch.tensor([1.0, 1.0, 1.0])
    weights_out = torch.randn(9, 5 * 3, generator=generator, dtype=torch.float64)

    out = encoding(unit)
    (out * weights_out).sum().backward()

    table = encoding.table.detach()
    expected = torch.zeros(9, 15, dtype=torch.float64)
    expected_grad = torch.zeros_like(table)
    for n, point in enumerate(unit.tolist()):
        for level, (res, rows, first) in enumerate(layout):
            for row, weight in _reference_corners(point, res, rows):
                for f in range(3):
                    expected[n, level * 3 + f] += weight * float(table[first + row, f])
                    expected_grad[first + row, f] += weight * float(weights_out[n, level * 3 + f])
    torch.testing.assert_close(out.detach(), expected, rtol=0, atol=1e-10)
    torch.testing.assert_close(encoding.table.grad, expected_grad, rtol=0, atol=1e-10)


def test_native_and_torch_paths_agree_in_float32():
    if not native.available():
        pytest.skip("native kernels unavailable")
    torch.manual_seed(0)
    encoding = HashEncoding(8, 2, 12, 4, 200)
    unit = torch.rand(3000, 3)
    grad_out = torch.randn(3000, 16)
    results = []
    for use_native in (True, False):
        encoding.use_native = use_native
        encoding.table.grad = None
        encoding.table.touched_rows.zero_()
        out = encoding(unit)
        out.backward(grad_out)
        results.append((out.detach(), encoding.table.grad.clone(), encoding.table.touched_rows))
    (out_a, grad_a, touched_a), (out_b, grad_b, touched_b) = results
    torch.testing.assert_close(out_a, out_b, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(grad_a, grad_b, rtol=1e-4, atol=1e-5)
    assert torch.equal(touched_a, touched_b) and touched_a.any() and not touched_a.all()
    assert torch.equal(touched_a, grad_a.ne(0).any(dim=1))


@pytest.mark.parametrize("use_native", PATHS)
def test_colliding_vertices_share_their_row_and_distinct_rows_stay_apart(use_native):
    """A hashed level of 32 rows over 9^3 vertices: two vertices that the spec maps to the same
    row read the same features, and a gradient at one lands on the row the other reads; the
    dense coarse level gives every vertex a row of its own."""
    encoding = HashEncoding(2, 1, 5, 2, 8, sparse_updates=False).double()
    encoding.use_native = use_native
    (res_dense, rows_dense, _), (res, rows, first) = encoding.layout
    assert (res_dense, rows_dense, res, rows) == (2, 27, 8, 32)
    by_row: dict[int, tuple[int, int, int]] = {}
    pair = None
    for vertex in ((i, j, k) for i in range(9) for j in range(9) for k in range(9)):
        row = _reference_row(vertex, res, rows)
        if row in by_row and pair is None:
            pair = by_row[row], vertex
        by_row.setdefault(row, vertex)
    assert pair is not None and len(by_row) == 32  # all rows used, far fewer than 729 vertices
    with torch.no_grad():
        encoding.table.copy_(torch.arange(float(encoding.table.shape[0]))[:, None])
    points = torch.tensor(pair, dtype=torch.float64) / res  # exactly on the two vertices
    out = encoding(points)
    shared = first + _reference_row(pair[0], res, rows)
    assert out[0, 1] == out[1, 1] == shared
    out[0, 1].backward()
    hit = encoding.table.grad[:, 0].nonzero()[:, 0].tolist()
    assert shared in hit and float(encoding.table.grad[shared, 0]) == 1.0
    # The dense level: every vertex reads a different row.
    axis = torch.arange(3, dtype=torch.float64) / 2
    vertices = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    dense_rows = encoding(vertices, n_levels=1)[:, 0].detach()
    assert sorted(dense_rows.tolist()) == list(range(27))


def test_level_resolutions_grow_geometrically_to_the_finest():
    levels = level_resolutions(16, 16, 1024)
    assert levels[0] == 16 and levels[-1] == 1024
    ratios = [b / a for a, b in itertools.pairwise(levels)]
    assert max(ratios) / min(ratios) < 1.1


def test_parameter_count_is_the_fields_and_the_coarse_levels_are_dense():
    options = HashFieldOptions(n_levels=6, log2_hashmap_size=12, finest_resolution=64)
    field = HashField(options)
    assert options.parameter_count() == sum(p.numel() for p in field.parameters())
    layout = options.level_layout()
    assert layout[0] == (16, 4096, 0)  # 17^3 = 4913 vertices > 4096 rows: hashed already
    small = HashFieldOptions(n_levels=3, base_resolution=4, finest_resolution=16)
    assert [rows for _, rows, _ in small.level_layout()] == [5**3, 9**3, 17**3]


def test_levels_switch_on_over_the_budget_and_inactive_levels_read_zero():
    options = HashFieldOptions(n_levels=8, log2_hashmap_size=10, level_progress=0.5)
    field = HashField(options)
    assert int(field.active_levels) == options.initial_levels == 4
    points = torch.rand(50, 3) * 2 - 1
    with torch.no_grad():
        field.encoding.table.fill_(1.0)
    features = field._features(field._unit(points)[0]).detach()  # weights sum to one
    torch.testing.assert_close(features[:, : 4 * 2], torch.ones(50, 8))
    assert torch.all(features[:, 4 * 2 :] == 0.0)
    assert not field.maybe_upsample(0, progress=0.25)  # no shapes change: optimiser kept
    assert int(field.active_levels) == 6
    field.maybe_upsample(0, progress=0.9)
    assert int(field.active_levels) == 8


def test_bad_options_name_their_key(tmp_path):
    hash_yaml = REPO / "configs" / "train" / "hash.yaml"
    with pytest.raises(ConfigError, match=r"key 'field\.hash\.log2_hashmap_size' must be in"):
        load_config(hash_yaml, ["field.hash.log2_hashmap_size=40"])
    with pytest.raises(ConfigError, match=r"key 'field\.hash\.finest_resolution' must be >="):
        load_config(hash_yaml, ["field.hash.finest_resolution=8"])


STEPS = 100


@pytest.fixture(scope="module")
def blob64(tmp_path_factory):
    return write_blob_dataset(
        tmp_path_factory.mktemp("blob64") / "blob", 64, {"train": 16, "val": 1, "test": 2}
    )


def test_hash_config_learns_a_64px_blob_far_above_a_constant_colour(blob64, tmp_path):
    """The hash preset, shrunk for CI (8 levels, 2^14 rows, 32-wide MLPs, a 32^3 occupancy
    grid): 100 steps of 256 rays through the occupancy grid and deferred colour beat the best
    constant colour of the test views by more than 6 dB (measured: 23.5 dB against 13.4 dB, in
    ~12 s on one thread)."""
    from nerf.evaluate import evaluate_run
    from nerf.train import train

    small = [
        "field.hash.n_levels=8",
        "field.hash.log2_hashmap_size=14",
        "field.hash.finest_resolution=128",
        "field.hash.density_width=32",
        "field.hash.color_width=32",
        "occupancy.grid.resolution=32",
        "occupancy.grid.n_steps=96",
        "occupancy.grid.warmup_steps=16",
        "occupancy.grid.update_every=8",
        "sampling.rays_per_batch=256",
        "train.max_seconds=null",
        f"train.max_steps={STEPS}",
        "logging.val_views=0",
    ]
    config = load_config(REPO / "configs" / "train" / "hash.yaml", smoke_overrides(blob64, *small))
    result = train(config, tmp_path / "run", echo=lambda m: None)
    assert result.step == STEPS
    report = evaluate_run(tmp_path / "run", progress=False, video_frames=0)
    baseline = report["baseline_constant_colour_psnr"]
    assert report["mean"]["psnr"] > baseline + 6.0, (report["mean"], baseline)
