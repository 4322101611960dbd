"""Row-sparse Adam: equal to torch's Adam on dense gradients, lazy (exact) on sparse ones; the
grid field's in-place gradients equal autograd's."""

from __future__ import annotations

import pytest
import torch

from nerf.fields.grid import GridField, GridFieldOptions, total_variation
from nerf.fields.sparse import accumulate_rows_, is_row_sparse, mark_row_sparse
from nerf.train.optim import RowSparseAdam

pytestmark = pytest.mark.usefixtures("one_thread")


def _quadratic_steps(optimizer, params, targets, steps, rows_per_step=None, seed=0):
    """Minimise 0.5 |p - target|^2 over (optionally) a random subset of rows each step."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        for p, target in zip(params, targets, strict=True):
            grad = p.detach() - target
            if rows_per_step is None:
                rows = torch.arange(p.shape[0])
            else:
                rows = torch.randperm(p.shape[0], generator=g)[:rows_per_step]
            if is_row_sparse(p):
                accumulate_rows_(p, rows, grad[rows])
            else:
                full = torch.zeros_like(p)
                full[rows] = grad[rows]
                p.grad = full
        optimizer.step()
        optimizer.zero_grad()


def test_equals_torch_adam_when_every_row_has_a_gradient():
    torch.manual_seed(0)
    start = torch.randn(50, 4, dtype=torch.float64)
    target = torch.randn(50, 4, dtype=torch.float64)
    settings = {"lr": 0.05, "betas": (0.9, 0.99), "eps": 1e-8, "weight_decay": 0.01}
    reference = torch.nn.Parameter(start.clone())
    adam = torch.optim.Adam([reference], foreach=False, **settings)
    sparse = mark_row_sparse(torch.nn.Parameter(start.clone()))
    dense = torch.nn.Parameter(start.clone())
    ours = RowSparseAdam([{"params": [sparse]}, {"params": [dense]}], **settings)
    _quadratic_steps(adam, [reference], [target], 30)
    _quadratic_steps(ours, [sparse, dense], [target, target], 30)
    torch.testing.assert_close(sparse.detach(), reference.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dense.detach(), reference.detach(), rtol=1e-12, atol=1e-12)
    # The gradient buffer of the row-sparse table is kept and zeroed, never dropped.
    assert sparse.grad is not None and not sparse.grad.any() and not sparse.touched_rows.any()


def test_lazy_rows_untouched_rows_do_not_move_and_touched_rows_follow_adam():
    torch.manual_seed(1)
    start, target = torch.randn(40, 3), torch.randn(40, 3)
    table = mark_row_sparse(torch.nn.Parameter(start.clone()))
    optimizer = RowSparseAdam([table], lr=0.1, betas=(0.9, 0.99))
    rows = torch.tensor([3, 7, 7, 20])  # a duplicate row sums its gradients
    for _ in range(5):
        accumulate_rows_(table, rows, (table.detach() - target)[rows] * 0.5)
        optimizer.step()
    untouched = torch.ones(40, dtype=torch.bool)
    untouched[rows] = False
    assert torch.equal(table.detach()[untouched], start[untouched])
    # Touched rows: exactly Adam on the sub-table with the summed row gradients.
    sub = torch.nn.Parameter(start[[3, 7, 20]].clone())
    adam = torch.optim.Adam([sub], lr=0.1, betas=(0.9, 0.99), foreach=False)
    weight = torch.tensor([0.5, 1.0, 0.5])[:, None]
    for _ in range(5):
        sub.grad = (sub.detach() - target[[3, 7, 20]]) * weight
        adam.step()
    torch.testing.assert_close(table.detach()[[3, 7, 20]], sub.detach(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("deferred", [False, True])
def test_grid_field_in_place_gradients_equal_autograd(deferred):
    options = {"resolution": 8, "initial_resolution": 8, "n_features": 3, "mlp_width": 8}
    torch.manual_seed(2)
    sparse = GridField(GridFieldOptions(**options, sparse_updates=True))
    torch.manual_seed(2)
    dense = GridField(GridFieldOptions(**options, sparse_updates=False))
    assert is_row_sparse(sparse.feature_grid) and not is_row_sparse(dense.feature_grid)
    g = torch.Generator().manual_seed(3)
    positions = torch.rand(300, 3, generator=g) * 1.8 - 0.9
    directions = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=-1)
    vertices = torch.randint(8**3, (60,), generator=g).unique()
    for field in (sparse, dense):
        if deferred:
            loss = field.density(positions).sum() + field.color(positions, directions).sum()
        else:
            rgb, sigma = field(positions, directions)
            loss = (rgb.square().sum() + sigma.sum()) * 0.1
        loss = loss + total_variation(field.feature_grid, 8, vertices)
        loss = loss + total_variation(field.density_grid, 8)
        loss.backward()
    for name in ("density_grid", "feature_grid"):
        ours, reference = getattr(sparse, name), getattr(dense, name)
        torch.testing.assert_close(ours.grad, reference.grad, rtol=1e-5, atol=1e-6)
        nonzero = reference.grad.abs().sum(-1) > 0
        assert ours.touched_rows[nonzero].all()


def test_total_variation_on_given_vertices():
    g = torch.Generator().manual_seed(4)
    res = 5
    table = torch.randn(res**3, 2, generator=g, dtype=torch.float64, requires_grad=True)
    full = total_variation(table, res)
    every = total_variation(table, res, torch.arange(res**3))
    torch.testing.assert_close(every, full)
    (g_full,) = torch.autograd.grad(full, table)
    (g_every,) = torch.autograd.grad(total_variation(table, res, torch.arange(res**3)), table)
    torch.testing.assert_close(g_every, g_full)
    # A subset: three times the mean squared difference over its +x, +y, +z edges.
    vertices = torch.tensor([0, 6, 31, 124])  # 124 is the far corner: no edges
    grid = table.reshape(res, res, res, 2)
    diffs = []
    for v in vertices.tolist():
        i, j, k = v // 25, (v // 5) % 5, v % 5
        for di, dj, dk in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            if i + di < res and j + dj < res and k + dk < res:
                diffs.append(grid[i + di, j + dj, k + dk] - grid[i, j, k])
    expected = 3.0 * torch.stack(diffs).square().mean()
    subset = total_variation(table, res, vertices)
    torch.testing.assert_close(subset, expected)
    (g_subset,) = torch.autograd.grad(subset, table)
    (g_expected,) = torch.autograd.grad(expected, table)
    torch.testing.assert_close(g_subset, g_expected)


def test_native_row_sparse_adam_matches_the_torch_update_at_every_gradient_scale(monkeypatch):
    """The one-pass native update against the gather/scatter one, over gradients from 1e-30 to
    1e2 and exact zeros on touched rows (where a fast-math square root would give NaN)."""
    from nerf.fields.kernels import native

    if not native.available():
        pytest.skip("native kernels unavailable")
    torch.manual_seed(0)
    rows = 4000
    start = torch.randn(rows, 12)
    scales = torch.logspace(-30, 2, rows)[:, None]
    results = []
    for use_native in (True, False):
        if not use_native:
            monkeypatch.setattr(native, "row_sparse_adam_", lambda *a, **k: False)
        table = mark_row_sparse(torch.nn.Parameter(start.clone()))
        optimizer = RowSparseAdam([table], lr=0.5, betas=(0.9, 0.99), eps=1e-15)
        generator = torch.Generator().manual_seed(1)
        for _ in range(4):
            touched = torch.rand(rows, generator=generator) < 0.5
            grad = torch.randn(rows, 12, generator=generator) * scales
            grad[::7] = 0.0
            accumulate_rows_(table, touched.nonzero()[:, 0], grad[touched])
            optimizer.step()
            assert not table.touched_rows.any() and not table.grad.any()
        results.append(table.detach().clone())
    assert results[0].isfinite().all()
    # Flush-to-zero of denormal moments in C moves a few updates by ~1e-6.
    torch.testing.assert_close(results[0], results[1], rtol=1e-5, atol=1e-5)
