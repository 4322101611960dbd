"""TensoRF's vector-matrix (VM) factors of a 3-D tensor field (Chen et al. 2022).

A field of ``C`` channels over a cube of ``R`` vertices a side is written as three products of a
plane (a matrix over two axes) and a line (a vector along the third):

    f_c(x, y, z) = M_c^{XY}(x, y) v_c^Z(z)  +  M_c^{XZ}(x, z) v_c^Y(y)  +  M_c^{YZ}(y, z) v_c^X(x),

each plane interpolated bilinearly and each line linearly between its vertices (the first and
last on the box faces, ``align_corners=True``). :class:`VectorMatrixFactors` returns the three
products of every channel separately, ``(N, 3, C)``: the density sums them, the appearance keeps
them as ``3 C`` features (TensoRF concatenates the pairs' components the same way).

Storage is channels-last, as the voxel grid's: the three planes are one ``(3 R^2, C)`` table
(row ``p R^2 + i R + j`` is vertex ``(i, j)`` of pair ``p``, ``i`` along the plane's first axis)
and the three lines one ``(3 R, C)`` table (row ``p R + k``). A point reads 3 x 4 plane rows and
3 x 2 line rows -- 18 taps, against 8 for a voxel grid and 8 per level for a hash grid -- each a
row of ``C`` values. The native kernel (``nerf_vm_products_*`` in
``nerf/fields/kernels/csrc/mlp_kernels.c``) forms the taps per point and keeps no index
tensors; the PyTorch fallback (the same values) forms them with :func:`vm_taps` and reads the
rows in two ``F.embedding_bag`` calls. The points' vertex coordinates (:func:`vm_coordinates`)
depend only on the points and ``R``, so the density and appearance factors share them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from nerf.fields.kernels import native
from nerf.fields.sparse import is_row_sparse, mark_row_sparse

__all__ = ["LINE_AXIS", "PLANE_AXES", "VectorMatrixFactors", "vm_coordinates", "vm_taps"]

PLANE_AXES = ((0, 1), (0, 2), (1, 2))
"""The axes each pair's plane spans (TensoRF's ``matMode``): XY, XZ, YZ."""
LINE_AXIS = (2, 1, 0)
"""The axis each pair's line runs along (TensoRF's ``vecMode``): Z, Y, X."""


def vm_coordinates(
    positions: torch.Tensor, aabb: torch.Tensor, resolution: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points in the factors' vertex units, ``x = (p - lo) (R - 1) / (hi - lo)``.

    Args:
        positions: ``(N, 3)`` points (scene units); the result takes their dtype.
        aabb: ``(6,)`` box ``[xmin, ymin, zmin, xmax, ymax, zmax]``.
        resolution: vertices a side ``R >= 2``.

    Returns:
        ``(coords (N, 3) clamped to [0, R - 1], inside (N,) bool)``: whether each point lay in
        the box.
    """
    if positions.ndim != 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must be (N, 3), got {tuple(positions.shape)}")
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    lo, hi = aabb[:3].to(positions.dtype), aabb[3:].to(positions.dtype)
    x = (positions - lo) * ((resolution - 1) / (hi - lo))  # (N, 3) in vertex units
    inside = ((x >= 0) & (x <= resolution - 1)).all(dim=-1)
    return x.clamp(0.0, resolution - 1).contiguous(), inside


def vm_taps(
    coords: torch.Tensor, resolution: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plane and line rows around points and their interpolation weights.

    Args:
        coords: ``(N, 3)`` points in vertex units, in ``[0, R - 1]`` (:func:`vm_coordinates`).
        resolution: ``R``.

    Returns:
        ``(plane_rows (3 N, 4), plane_weights (3 N, 4), line_rows (3 N, 2), line_weights
        (3 N, 2))``, point-major (row ``3 n + p`` is pair ``p`` of point ``n``); bilinear and
        linear weights, each summing to one.
    """
    res = resolution
    base = coords.floor().clamp(0, res - 2)
    frac = coords - base  # (N, 3) in [0, 1]
    base = base.long()
    device = coords.device
    first = torch.tensor([a for a, _ in PLANE_AXES], device=device)
    second = torch.tensor([b for _, b in PLANE_AXES], device=device)
    along = torch.tensor(LINE_AXIS, device=device)
    pair = torch.arange(3, device=device)
    row00 = pair * res * res + base[:, first] * res + base[:, second]  # (N, 3)
    plane_rows = torch.stack([row00, row00 + 1, row00 + res, row00 + res + 1], dim=-1)
    fa, fb = frac[:, first], frac[:, second]  # (N, 3) each
    ga, gb = 1.0 - fa, 1.0 - fb
    plane_weights = torch.stack([ga * gb, ga * fb, fa * gb, fa * fb], dim=-1)  # (N, 3, 4)
    row0 = pair * res + base[:, along]  # (N, 3)
    line_rows = torch.stack([row0, row0 + 1], dim=-1)
    fc = frac[:, along]
    line_weights = torch.stack([1.0 - fc, fc], dim=-1)  # (N, 3, 2)
    return (
        plane_rows.reshape(-1, 4),
        plane_weights.reshape(-1, 4),
        line_rows.reshape(-1, 2),
        line_weights.reshape(-1, 2),
    )


def _products_torch(coords, planes, lines, resolution, summed):
    """The plane and line values ``(3 N, C)`` each and their products, ``(N, 3, C)`` or summed
    ``(N,)``, with PyTorch ops (the fallback of the native kernel)."""
    plane_rows, plane_weights, line_rows, line_weights = vm_taps(coords, resolution)
    plane = F.embedding_bag(plane_rows, planes, per_sample_weights=plane_weights, mode="sum")
    line = F.embedding_bag(line_rows, lines, per_sample_weights=line_weights, mode="sum")
    products = (plane * line).reshape(coords.shape[0], 3, planes.shape[1])
    return products.sum(dim=(1, 2)) if summed else products


def _backward_torch(coords, planes, lines, grad_out, grads, touched, resolution, summed):
    """``grads[0] += d/d planes``, ``grads[1] += d/d lines`` of ``<grad_out, products>`` and the
    rows read marked in ``touched`` (a pair of masks, or ``None``), with PyTorch ops."""
    plane_rows, plane_weights, line_rows, line_weights = vm_taps(coords, resolution)
    plane = F.embedding_bag(plane_rows, planes, per_sample_weights=plane_weights, mode="sum")
    line = F.embedding_bag(line_rows, lines, per_sample_weights=line_weights, mode="sum")
    channels = planes.shape[1]
    if summed:
        g = grad_out.reshape(-1, 1, 1).expand(-1, 3, channels).reshape(-1, channels)
    else:
        g = grad_out.reshape(-1, channels)  # (3 N, C)
    grad_plane, grad_line = g * line, g * plane
    for grad, rows, weights, values in (
        (grads[0], plane_rows, plane_weights, grad_plane),
        (grads[1], line_rows, line_weights, grad_line),
    ):
        src = (weights[..., None] * values[:, None, :]).reshape(-1, channels)
        grad.index_add_(0, rows.reshape(-1), src)
    if touched is not None:
        touched[0][plane_rows.reshape(-1)] = True
        touched[1][line_rows.reshape(-1)] = True


class _VMProducts(torch.autograd.Function):
    """The plane-line products with a tables-only backward (no gradient for the points)."""

    @staticmethod
    def forward(ctx, planes, lines, coords, resolution, summed, use_native):
        planes_, lines_ = planes.detach(), lines.detach()
        out = None
        if use_native:
            out = native.vm_products(coords, planes_, lines_, resolution, summed)
        if out is None:
            out = _products_torch(coords, planes_, lines_, resolution, summed)
        ctx.save_for_backward(coords, planes_, lines_)
        ctx.resolution, ctx.summed, ctx.use_native = resolution, summed, use_native
        sparse = is_row_sparse(planes) and is_row_sparse(lines)
        ctx.tables = (planes, lines) if sparse else None
        return out

    @staticmethod
    def backward(ctx, grad_out):
        if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]):
            return None, None, None, None, None, None
        coords, planes, lines = ctx.saved_tensors
        grad_out = grad_out.contiguous().to(planes.dtype)
        tables = ctx.tables
        if tables is not None:  # straight into the persistent .grad (nerf.train.optim)
            for table in tables:
                if table.grad is None:
                    table.grad = torch.zeros_like(table)
            grads = (tables[0].grad, tables[1].grad)
            touched = (tables[0].touched_rows, tables[1].touched_rows)
        else:
            grads, touched = (torch.zeros_like(planes), torch.zeros_like(lines)), None
        args = (coords, planes, lines, grad_out, grads, touched, ctx.resolution, ctx.summed)
        if not (ctx.use_native and native.vm_products_backward(*args)):
            _backward_torch(*args)
        if tables is not None:
            return None, None, None, None, None, None
        return grads[0], grads[1], None, None, None, None


class VectorMatrixFactors(nn.Module):
    """Three plane-line pairs of ``components`` channels at ``resolution`` vertices a side.

    Args:
        resolution: vertices a side ``R``.
        components: channels ``C`` of each plane and line (TensoRF's ``n_comp`` of one pair).
        init_std: standard deviation of the normal initialisation (TensoRF: 0.1).
        sparse_updates: mark both tables row-sparse (:mod:`nerf.fields.sparse`).
    """

    def __init__(
        self, resolution: int, components: int, init_std: float, *, sparse_updates: bool
    ) -> None:
        super().__init__()
        self.resolution = resolution
        self.components = components
        self.sparse_updates = sparse_updates
        self.use_native = True
        self.planes = self._table(torch.randn(3 * resolution**2, components) * init_std)
        self.lines = self._table(torch.randn(3 * resolution, components) * init_std)

    def _table(self, values: torch.Tensor) -> nn.Parameter:
        table = nn.Parameter(values)
        return mark_row_sparse(table) if self.sparse_updates else table

    def forward(self, coords: torch.Tensor, summed: bool = False) -> torch.Tensor:
        """The plane-line products ``M_c(.) v_c(.)`` of each pair and channel, ``(N, 3, C)``, or
        with ``summed`` their sum over pairs and channels, ``(N,)``, at points ``coords (N, 3)``
        in this resolution's vertex units (:func:`vm_coordinates`). Differentiable with respect
        to the tables (not to the points)."""
        if coords.ndim != 2 or coords.shape[-1] != 3:
            raise ValueError(f"coords must be (N, 3), got {tuple(coords.shape)}")
        coords = coords.to(self.planes.dtype).contiguous()
        return _VMProducts.apply(
            self.planes, self.lines, coords, self.resolution, summed, self.use_native
        )

    def plane_grids(self) -> torch.Tensor:
        """The planes as ``(3, C, R, R)`` (pair, channel, first axis, second axis)."""
        res = self.resolution
        return self.planes.reshape(3, res, res, self.components).permute(0, 3, 1, 2)

    def line_grids(self) -> torch.Tensor:
        """The lines as ``(3, C, R)``."""
        return self.lines.reshape(3, self.resolution, self.components).permute(0, 2, 1)

    @torch.no_grad()
    def upsample(self, resolution: int) -> None:
        """Resample planes bilinearly and lines linearly to ``resolution`` vertices a side
        (``align_corners=True``: the new vertices sample the old interpolant exactly).

        Where ``resolution - 1`` is a multiple of the old ``R - 1`` every old cell splits into
        whole new cells, the interpolant of the new vertices is the old one at every point, and
        so is the field; otherwise kinks of the old interpolant inside a new cell are smoothed.
        The tables are new parameters: an optimiser holding the old ones must be rebuilt.
        """
        planes = F.interpolate(
            self.plane_grids().detach(),
            size=(resolution, resolution),
            mode="bilinear",
            align_corners=True,
        )  # (3, C, R', R')
        lines = F.interpolate(
            self.line_grids().detach(), size=resolution, mode="linear", align_corners=True
        )  # (3, C, R')
        self.resolution = resolution
        self.planes = self._table(planes.permute(0, 2, 3, 1).reshape(-1, self.components))
        self.lines = self._table(lines.permute(0, 2, 1).reshape(-1, self.components))

    def l1(self) -> torch.Tensor:
        """TensoRF's L1 norm of the components, ``sum_p mean|M_p| + mean|v_p|``, a scalar: three
        times the mean absolute value of each table (the pairs are the same size)."""
        return _MeanAbs.apply(self.planes) * 3.0 + _MeanAbs.apply(self.lines) * 3.0

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # A checkpoint may hold factors of another (upsampled) resolution: adopt its size.
        key = prefix + "lines"
        if key in state_dict:
            res = state_dict[key].shape[0] // 3
            if res != self.resolution:
                self.upsample(res)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class _MeanAbs(torch.autograd.Function):
    """``mean|t|`` whose gradient ``sign(t) / numel`` is added in place into a row-sparse
    table's persistent gradient (every row touched), else returned."""

    @staticmethod
    def forward(ctx, table):
        ctx.save_for_backward(table)
        ctx.table = table if is_row_sparse(table) else None
        return table.detach().abs().mean()

    @staticmethod
    def backward(ctx, grad_out):
        (table,) = ctx.saved_tensors
        grad = torch.sign(table.detach()).mul_(grad_out / table.numel())
        sparse = ctx.table
        if sparse is None:
            return grad
        if sparse.grad is None:
            sparse.grad = grad
        else:
            sparse.grad.add_(grad)
        sparse.touched_rows.fill_(True)
        return None
