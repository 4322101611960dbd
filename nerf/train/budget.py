"""Memory a run will need, estimated from its config before anything is allocated.

A size typed one digit too long (``sampling.rays_per_batch=10000000``, ``render.n_coarse=1e6``,
``field.grid.resolution=4096``) would otherwise end in the allocator's traceback -- or in the
kernel's out-of-memory killer -- minutes into a run. :func:`check_training_memory` and
:func:`check_render_memory` compare an estimate with the memory the machine has available
(:func:`nerf.runtime.available_memory_bytes`) -- a training run also with
``data.max_memory_gb`` -- and raise a one-line :class:`ConfigError` that gives the estimate and
names the keys it comes from.

The estimates (float32 throughout, so an upper bound for bf16 runs):

* the fields: every parameter four times -- the value, its gradient and Adam's two moments --
  for the coarse and (``field.separate_fine``) the fine network, at the grid's final resolution,
  plus the one-byte-a-row masks of row-sparse tables (the voxel grids, the hash table, the
  planes and lines of the factorised field);
* a training step: ``sampling.rays_per_batch`` rays times the samples per ray (``render.n_coarse
  + render.n_fine``, or ``occupancy.grid.n_steps``, the marching cap, with an occupancy grid)
  times the bytes one sample keeps for the backward pass (its activations and their gradients,
  :func:`bytes_per_sample`);
* a render chunk: ``eval.chunk`` rays, the same samples, two layers' activations at a time;
* the occupancy grid: ``occupancy.grid.resolution^3`` cells of density and occupancy.

They are estimates of the peak, not measurements: a config refused here would not have fitted,
and one accepted can still run out of memory if other processes take it meanwhile.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from nerf.errors import ConfigError
from nerf.runtime import available_memory_bytes, format_bytes

if TYPE_CHECKING:
    from nerf.config import Config

__all__ = [
    "MEMORY_FRACTION",
    "bytes_per_sample",
    "check_render_memory",
    "check_training_memory",
    "field_bytes",
    "samples_per_ray",
]

MEMORY_FRACTION = 0.8
"""Share of the available memory a run may plan to use (the rest: the dataset's own check,
PyTorch's caches, the operating system)."""
_RENDERER_BYTES = 64
"""Per sample, the renderer's own tensors: positions, directions, intervals, alpha, weights."""
_BYTES_PER_PARAMETER = 16
"""float32 value, gradient and Adam's two moments."""
_OCCUPANCY_BYTES_PER_CELL = 5
"""float32 density estimate + bool occupancy."""


_SIZE_KEYS = {
    "mlp": ("depth", "width", "head_width", "position_frequencies", "direction_frequencies"),
    "grid": ("resolution", "n_features", "mlp_width", "mlp_depth", "direction_frequencies"),
    "hash": ("n_levels", "n_features", "log2_hashmap_size", "finest_resolution"),
    "tensorf": ("resolution", "density_components", "appearance_components"),
}
"""The options of each built-in field kind that its parameter count grows with."""


def field_bytes(config: Config) -> tuple[int, str]:
    """Bytes of the fields with their gradients and Adam moments, and what they come from."""
    field = config.field
    if field.kind not in _SIZE_KEYS:  # a kind registered by the user: its size is its own
        return 0, f"field.kind={field.kind}"
    options = getattr(field, field.kind)
    n_params = options.parameter_count()
    keys = ", ".join(
        f"field.{field.kind}.{name}={getattr(options, name)}" for name in _SIZE_KEYS[field.kind]
    )
    networks = 2 if field.separate_fine else 1
    need = _BYTES_PER_PARAMETER * n_params + _row_sparse_bytes(field)
    return need * networks, f"{networks} x {n_params:,} parameters ({keys})"


def _row_sparse_bytes(field) -> int:
    """The ``touched_rows`` masks of row-sparse tables (:mod:`nerf.fields.sparse`), one byte a
    row."""
    if field.kind == "grid" and field.grid.sparse_updates:
        return 2 * field.grid.resolution**3  # the density and the feature table
    if field.kind == "hash" and field.hash.sparse_updates:
        return field.hash.table_rows()
    if field.kind == "tensorf" and field.tensorf.sparse_updates:
        return 2 * field.tensorf.table_rows()  # the density and the appearance factors
    return 0


def samples_per_ray(config: Config) -> tuple[int, str]:
    """Samples one ray can take in one pass through both networks, and the keys behind it."""
    if config.occupancy.enabled:
        n_steps = config.occupancy.grid.n_steps
        return n_steps, f"occupancy.grid.n_steps={n_steps}"
    render = config.render
    return (
        render.n_coarse + render.n_fine,
        f"render.n_coarse={render.n_coarse} + render.n_fine={render.n_fine}",
    )


def bytes_per_sample(config: Config, *, backward: bool) -> int:
    """Bytes one sample keeps alive in a pass: for a training step every layer's activations
    and their gradients, for a render (no autograd) the widest two layers at a time; plus the
    renderer's own tensors."""
    field = config.field
    if field.kind == "grid":
        grid = field.grid
        gathered = 8 * (12 + 4 * (1 + grid.n_features))  # corner index + weight + values
        layers = grid.mlp_depth if backward else min(grid.mlp_depth, 2)
        activations = gathered + 4 * layers * grid.mlp_width
    elif field.kind == "hash":
        opts = field.hash
        # The unit point and its encoding (the kernels keep no corner indices), the density
        # MLP's layers and outputs, the colour MLP's input and layers.
        encoded = 3 + opts.n_levels * opts.n_features
        color_in = opts.geo_features + 3 + 6 * opts.direction_frequencies
        widths = [opts.density_width] * opts.density_depth + [1 + opts.geo_features, color_in]
        widths += [opts.color_width] * opts.color_depth
        if not backward:
            widths = sorted(widths)[-2:]
        activations = 4 * (encoded + sum(widths))
    elif field.kind == "tensorf":
        opts = field.tensorf
        # Per tensor: 3 x 4 plane and 3 x 2 line taps (int64 row + weight), the gathered plane
        # and line rows and their products; then the basis output and the colour MLP's layers.
        taps = 18 * 12
        channels = opts.density_components + opts.appearance_components
        widths = [3 * channels * 3, opts.appearance_dim + 3 + 6 * opts.direction_frequencies]
        widths += [opts.mlp_width] * opts.mlp_depth
        if not backward:
            widths = sorted(widths)[-2:]
        activations = taps + 4 * sum(widths)
    else:
        mlp = field.mlp
        encoded = 3 + 6 * mlp.position_frequencies + 3 + 6 * mlp.direction_frequencies
        layers = mlp.depth + 1 if backward else 2
        activations = 4 * (layers * mlp.width + mlp.head_width + encoded)
    return (2 if backward else 1) * activations + _RENDERER_BYTES


def _check(need: int, parts: list[str], advice: str, max_gb: float | None = None) -> None:
    available = available_memory_bytes()
    if available is not None and need > MEMORY_FRACTION * available:
        raise ConfigError(
            f"the config needs about {format_bytes(need)} of memory ({'; '.join(parts)}) but "
            f"{format_bytes(available)} is available; {advice}"
        )
    if max_gb is not None and need > max_gb * 2**30:
        raise ConfigError(
            f"the config needs about {format_bytes(need)} of memory ({'; '.join(parts)}), over "
            f"data.max_memory_gb={max_gb:g}; {advice} or raise the limit"
        )


def _occupancy_bytes(config: Config) -> tuple[int, list[str]]:
    if not config.occupancy.enabled:
        return 0, []
    resolution = config.occupancy.grid.resolution
    need = _OCCUPANCY_BYTES_PER_CELL * resolution**3
    return need, [f"{format_bytes(need)} occupancy grid (occupancy.grid.resolution={resolution})"]


def check_training_memory(config: Config) -> None:
    """Raises :class:`ConfigError` when a training run of ``config`` would need more than
    ``data.max_memory_gb`` or would not fit in the memory available (see the module for the
    estimate)."""
    fields, fields_from = field_bytes(config)
    samples, samples_from = samples_per_ray(config)
    rays = config.sampling.rays_per_batch
    step = rays * samples * bytes_per_sample(config, backward=True)
    chunk = config.eval.chunk * samples * bytes_per_sample(config, backward=False)
    occupancy, occupancy_parts = _occupancy_bytes(config)
    parts = [
        f"{format_bytes(fields)} fields with gradients and Adam state: {fields_from}",
        f"{format_bytes(step)} a training step: sampling.rays_per_batch={rays} rays x "
        f"{samples} samples ({samples_from})",
        *occupancy_parts,
    ]
    if chunk > step:  # validation renders chunk by chunk between the steps
        parts.append(f"{format_bytes(chunk)} a validation chunk: eval.chunk={config.eval.chunk}")
    _check(
        fields + max(step, chunk) + occupancy,
        parts,
        "lower the largest of these",
        config.data.max_memory_gb,
    )


def check_render_memory(config: Config) -> None:
    """Raises :class:`ConfigError` when rendering ``config``'s fields (evaluation: no
    gradients, no optimiser) would not fit in memory."""
    fields, fields_from = field_bytes(config)
    fields //= 4  # values only
    samples, samples_from = samples_per_ray(config)
    chunk = config.eval.chunk * samples * bytes_per_sample(config, backward=False)
    occupancy, occupancy_parts = _occupancy_bytes(config)
    parts = [
        f"{format_bytes(fields)} fields: {fields_from}",
        f"{format_bytes(chunk)} a render chunk: eval.chunk={config.eval.chunk} rays x "
        f"{samples} samples ({samples_from})",
        *occupancy_parts,
    ]
    _check(fields + chunk + occupancy, parts, "lower eval.chunk (e.g. eval.chunk=4096)")
