"""The named benchmark configurations: a training preset, overrides, the baseline a speed-up is
measured against, and the budget group whose wall-clock budget the configuration trains for."""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from nerf.errors import UserError
from nerf.resources import find_preset

__all__ = [
    "BUDGET_GROUPS",
    "CONFIGS",
    "EXPLICIT_FIELD_KINDS",
    "BenchConfig",
    "UnknownConfigError",
    "bench_config",
]

BUDGET_GROUPS = ("grid", "mlp", "baseline")
"""The budget groups: ``grid`` (explicit fields: the voxel grid, the hash grid, the factorised
tensors), ``mlp`` (MLP fields) and ``baseline`` (the
configurations speed-ups are measured against; a longer budget turns a '> x' bound into a
measured ratio)."""

EXPLICIT_FIELD_KINDS = ("grid", "hash", "tensorf")
"""Field kinds whose configurations train in the ``grid`` budget group (tables, not MLPs)."""


@dataclass(frozen=True)
class BenchConfig:
    """One benchmark configuration.

    Attributes:
        preset: a training preset name (``nerf.resources.find_preset(preset, "train")``) or the
            path of a training config.
        overrides: ``key.sub=value`` overrides applied to it, before the command line's ``--set``.
        baseline: the named configuration this one's speed-up is measured against (the same
            network with its levers off), or ``None``: no speed-up row.
        budget: its budget group, one of :data:`BUDGET_GROUPS`.
        description: one line for ``nerf-bench --help``.
    """

    preset: str
    overrides: tuple[str, ...] = ()
    baseline: str | None = None
    budget: str = "mlp"
    description: str = ""

    def __post_init__(self) -> None:
        if self.budget not in BUDGET_GROUPS:
            raise ValueError(f"budget must be one of {BUDGET_GROUPS}, got {self.budget!r}")


_MLP_OCCUPANCY = (
    "occupancy.enabled=true",
    "field.separate_fine=false",
    "render.n_fine=0",
    "occupancy.grid.resolution=64",
    "occupancy.grid.n_steps=256",
    "occupancy.grid.first_update=8",
    "occupancy.grid.update_every=16",
    "occupancy.grid.early_stop_eps=1e-3",
    "occupancy.deferred_color=false",
)

CONFIGS: dict[str, BenchConfig] = {
    "fast": BenchConfig(
        "fast", budget="grid", description="the voxel grid, marched through the occupancy grid"
    ),
    # Lever ablations of the fast config, compared with it at equal wall time.
    "fast-no-carving": BenchConfig(
        "fast",
        ("occupancy.grid.mask_carving=false",),
        budget="grid",
        description="fast, occupancy not carved from the alpha masks",
    ),
    "fast-dense-adam": BenchConfig(
        "fast",
        ("field.grid.sparse_updates=false",),
        budget="grid",
        description="fast with dense Adam updates of the grid",
    ),
    "fast-no-occupancy": BenchConfig(
        "fast",
        ("occupancy.enabled=false",),
        budget="grid",
        description="fast without empty-space skipping",
    ),
    "fast-no-deferred": BenchConfig(
        "fast",
        ("occupancy.deferred_color=false",),
        budget="grid",
        description="fast without deferred colour evaluation",
    ),
    "hash": BenchConfig(
        "hash",
        budget="grid",
        description="instant-ngp's hash grid with tiny MLPs, marched through the occupancy grid",
    ),
    "tensorf": BenchConfig(
        "tensorf",
        budget="grid",
        description="TensoRF's vector-matrix factors, marched through the occupancy grid",
    ),
    "mlp": BenchConfig(
        "cpu",
        baseline="mlp-plain",
        budget="mlp",
        description="the CPU-sized 4x128 MLPs, every speed lever on",
    ),
    "mlp-occupancy": BenchConfig(
        "cpu",
        _MLP_OCCUPANCY,
        baseline="mlp-plain",
        budget="mlp",
        description="mlp, one network marched through the occupancy grid",
    ),
    "mlp-plain": BenchConfig(
        "cpu",
        (
            "train.bf16=false",
            "optimiser.fused=false",
            "field.mlp.kernel=module",
            "train.retain_memory=false",
        ),
        budget="baseline",
        description="mlp as vanilla NeRF runs: fp32, module kernel, unfused Adam, no "
        "memory retention",
    ),
    "paper": BenchConfig("paper", budget="mlp", description="the NeRF paper's 8x256 MLPs"),
}
"""The named configurations of ``nerf-bench --configs``. Any other entry names a training preset
or a config file (:func:`bench_config`)."""


class UnknownConfigError(UserError):
    """A ``--configs`` entry is neither a named configuration nor a training config file."""


def bench_config(name: str) -> BenchConfig:
    """The configuration a ``--configs`` entry names: one of :data:`CONFIGS`, else a training
    preset or config file (no baseline; its budget group is set by its field kind later).

    Raises:
        UnknownConfigError: ``name`` is neither (the message suggests the closest names).
    """
    if name in CONFIGS:
        return CONFIGS[name]
    path = find_preset(name, "train")
    if path.is_file():
        return BenchConfig(str(path), description="a training config")
    close = difflib.get_close_matches(name, list(CONFIGS), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise UnknownConfigError(
        f"unknown config {name!r}: not one of {', '.join(CONFIGS)} nor a training preset or "
        f"config file{hint}"
    )
