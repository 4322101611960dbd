"""Shared fixtures: a tiny Blender-layout dataset rendered from an analytic emissive blob.

The blob is a Gaussian density ``sigma(x) = s exp(-|x|^2 / (2 r^2))`` with a colour that varies
smoothly over space, rendered by :func:`nerf.render.dense.render_rays` with many samples and written as
RGBA PNGs (straight alpha = the ray's opacity) plus ``transforms_{split}.json`` files, exactly as
the Blender synthetic scenes are laid out.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from nerf.cameras import Intrinsics, hemisphere_poses, orbit_poses, pixel_rays
from nerf.io import write_image
from nerf.render.dense import RenderOptions, render_rays
from nerf.render.packed import PackedSamples, ray_offsets

BLOB_SIZE = 24
BLOB_ANGLE_X = 0.6
BLOB_VIEWS = {"train": 24, "val": 2, "test": 4}


def blob_field(positions: torch.Tensor, directions: torch.Tensor):
    """``(N, 3), (N, 3) -> rgb (N, 3), sigma (N,)`` of the analytic blob (no view dependence)."""
    r2 = (positions**2).sum(-1)
    sigma = 12.0 * torch.exp(-r2 / (2 * 0.45**2))
    rgb = torch.stack(
        [
            torch.sigmoid(3.0 * positions[:, 0]),
            torch.sigmoid(3.0 * positions[:, 1]),
            0.5 + 0.4 * torch.tanh(2.0 * positions[:, 2]),
        ],
        dim=-1,
    )
    return rgb, sigma


def write_blob_dataset(
    root: Path,
    size: int = BLOB_SIZE,
    views: dict[str, int] | None = None,
    *,
    json_bounds: bool = False,
) -> Path:
    """Renders the blob into ``root`` in the Blender layout and returns ``root``."""
    views = views or BLOB_VIEWS
    intrinsics = Intrinsics.from_camera_angle_x(BLOB_ANGLE_X, size, size)
    options = RenderOptions(
        n_coarse=192, n_fine=0, near=2.0, far=6.0, perturb=False, background="black"
    )
    poses = {
        "train": hemisphere_poses(views["train"], radius=4.0, min_elevation_deg=5.0),
        "val": orbit_poses(views["val"], radius=4.0, elevation_deg=25.0),
        "test": orbit_poses(views["test"], radius=4.0, elevation_deg=40.0),
    }
    root.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small renders; robust when the cores are shared
    try:
        _write_splits(root, views, poses, intrinsics, options, size, json_bounds)
    finally:
        torch.set_num_threads(threads)
    return root


def _write_splits(root, views, poses, intrinsics, options, size, json_bounds) -> None:
    for split, count in views.items():
        (root / split).mkdir(exist_ok=True)
        frames = []
        for i, c2w in enumerate(poses[split][:count]):
            rays = pixel_rays(intrinsics, c2w).reshape(-1)
            with torch.no_grad():
                out = render_rays(blob_field, rays, options)
            alpha = out.opacity.clamp(0, 1)
            colour = out.rgb / alpha.clamp_min(1e-6)[:, None]  # straight alpha, black bg
            rgba = torch.cat([colour.clamp(0, 1), alpha[:, None]], -1).reshape(size, size, 4)
            write_image(root / split / f"r_{i}.png", rgba)
            frames.append(
                {"file_path": f"./{split}/r_{i}", "rotation": 0.0, "transform_matrix": c2w.tolist()}
            )
        meta = {"camera_angle_x": BLOB_ANGLE_X, "frames": frames}
        if json_bounds:
            meta.update(near=2.5, far=5.5, aabb=[[-1.2, -1.2, -1.2], [1.2, 1.2, 1.2]])
        (root / f"transforms_{split}.json").write_text(json.dumps(meta, indent=1))


@pytest.fixture(scope="session", autouse=True)
def _warm_transcendentals():
    """Call PyTorch's float32 sin / cos once, multi-threaded, before any test compares against
    them: in one failing run their first call returned one thread's half of the values at
    1.5e-4 accuracy (a second call was exact); never reproduced outside the test suite."""
    x = torch.linspace(-800.0, 800.0, 1 << 17)
    for _ in range(2):
        torch.sin(x), torch.cos(x)


@pytest.fixture(scope="session")
def blob_dataset(tmp_path_factory) -> Path:
    """A read-only 24x24 blob dataset (24 train, 2 val, 4 test views); copy it to modify it."""
    return write_blob_dataset(tmp_path_factory.mktemp("blob") / "blob")


def constant_colour_psnr(images: torch.Tensor) -> float:
    """Mean over images of the PSNR of each image's best constant colour (its mean colour)."""
    values = []
    for image in images:
        mse = (image - image.mean(dim=(0, 1))).square().mean()
        values.append(-10.0 * math.log10(float(mse)))
    return sum(values) / len(values)


REPO = Path(__file__).resolve().parents[1]


def smoke_overrides(data: Path, *extra: str) -> list[str]:
    """Overrides that point the smoke config at ``data`` and silence the progress bar."""
    return [f"data.path={data}", "logging.progress_bar=false", *extra]


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory, blob_dataset):
    """The smoke config trained once on the blob fixture: ``(TrainResult, run_dir)``."""
    from nerf.config import load_config
    from nerf.train import train

    config = load_config(REPO / "configs" / "train" / "smoke.yaml", smoke_overrides(blob_dataset))
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    result = train(config, run_dir, echo=lambda message: None)
    return result, run_dir


@pytest.fixture
def one_thread():
    """Runs a test on one torch thread: small kernels are as fast, and far faster when the
    machine's cores are shared with other processes (OpenMP threads then wait on each other)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# ---- packed samples from padded layouts (test helpers: the library never needs them) ---------


def pack_edges(t_edges: torch.Tensor, keep: torch.Tensor | None = None) -> PackedSamples:
    """Packed intervals from padded edges ``(n_rays, n_samples + 1)``.

    Args:
        t_edges: ``(n_rays, n_samples + 1)`` sorted edges.
        keep: optional ``(n_rays, n_samples)`` boolean mask of the intervals to keep.

    Returns:
        The kept intervals, ray by ray in order.
    """
    if t_edges.ndim != 2 or t_edges.shape[1] < 2:
        raise ValueError(f"t_edges must be (n_rays, n_samples + 1), got {tuple(t_edges.shape)}")
    n_rays, n_samples = t_edges.shape[0], t_edges.shape[1] - 1
    ray_indices = torch.arange(n_rays, device=t_edges.device)[:, None].expand(n_rays, n_samples)
    starts, ends = t_edges[:, :-1], t_edges[:, 1:]
    if keep is None:
        return PackedSamples(starts.reshape(-1), ends.reshape(-1), ray_indices.reshape(-1), n_rays)
    if keep.shape != (n_rays, n_samples):
        raise ValueError(f"keep must be ({n_rays}, {n_samples}), got {tuple(keep.shape)}")
    return PackedSamples(starts[keep], ends[keep], ray_indices[keep], n_rays)


def unpack(
    values: torch.Tensor, samples: PackedSamples, fill: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scatter packed per-sample values back to a padded ``(n_rays, max_samples, ...)`` layout.

    Returns:
        ``(padded, mask)``: ``(n_rays, max_samples, ...)`` values (``fill`` where a ray has fewer
        samples) and the ``(n_rays, max_samples)`` boolean mask of real samples.
    """
    offsets = ray_offsets(samples.ray_indices, samples.n_rays)
    counts = offsets[1:] - offsets[:-1]
    width = int(counts.max()) if samples.n_rays else 0
    position = torch.arange(len(samples), device=values.device) - offsets[samples.ray_indices]
    padded = values.new_full((samples.n_rays, width, *values.shape[1:]), fill)
    padded[samples.ray_indices, position] = values
    mask = torch.zeros(samples.n_rays, width, dtype=torch.bool, device=values.device)
    mask[samples.ray_indices, position] = True
    return padded, mask
