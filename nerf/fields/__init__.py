"""Radiance fields: ``(positions (..., 3), directions (..., 3)) -> (rgb (..., 3), sigma (...))``.

:mod:`~nerf.fields.protocol` says what the rest of the framework calls on a field;
:mod:`~nerf.fields.registry` maps ``field.kind`` to a builder; :mod:`~nerf.fields.mlp` is the
NeRF MLP, :mod:`~nerf.fields.grid` the voxel grid, :mod:`~nerf.fields.hash` the hash-grid field
(its encoding: :mod:`~nerf.fields.hashgrid`), :mod:`~nerf.fields.tensorf` the factorised tensor
field (TensoRF; its factors: :mod:`~nerf.fields.factors`); :mod:`~nerf.fields.kernels` runs the MLP's passes
fused, in C or on AMX tiles, and the hash encoding in C.
"""

from nerf.fields.grid import GridField, GridFieldOptions
from nerf.fields.hash import HashField, HashFieldOptions
from nerf.fields.mlp import PAPER_NERF_PARAMETERS, NeRFField, NeRFFieldOptions
from nerf.fields.protocol import FieldBase, RadianceField
from nerf.fields.tensorf import TensorfField, TensorfFieldOptions

__all__ = [
    "PAPER_NERF_PARAMETERS",
    "FieldBase",
    "GridField",
    "GridFieldOptions",
    "HashField",
    "HashFieldOptions",
    "NeRFField",
    "NeRFFieldOptions",
    "RadianceField",
    "TensorfField",
    "TensorfFieldOptions",
]
