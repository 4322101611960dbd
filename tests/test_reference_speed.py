"""The levers of issue 17 keep the renderer exact: the grid's exact optical depth, the one-pass
primary-ray integration, absorption by weight, and worker processes that change nothing."""

from __future__ import annotations

import hashlib
import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

import nerf.reference as ref
from nerf.bench.renderer import nerf_sphere
from nerf.errors import RunAborted
from nerf.reference.integrators import ea_integrate, exact_primary, media_interval
from nerf.scene import make_dataset
from nerf.scene.workers import fork_available, map_views

F64 = torch.float64
PRESETS = Path(__file__).parent.parent / "configs" / "scenes"
pytestmark = pytest.mark.usefixtures("one_thread")


def _rays(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=F64) * 3.0
    d = -o + 0.6 * torch.randn(n, 3, generator=g, dtype=F64)
    return o, d / d.norm(dim=-1, keepdim=True)


def test_grid_optical_depth_is_exact_for_a_linear_density():
    # Trilinear interpolation reproduces a linear field exactly: sigma(x) = a + b.x in the box.
    lo, hi = torch.tensor([-1.0, -1.2, -0.9], dtype=F64), torch.tensor([1.1, 1.0, 1.0], dtype=F64)
    a, b = 3.0, torch.tensor([0.7, -0.4, 0.9], dtype=F64)
    axes = [
        torch.linspace(float(lo[k]), float(hi[k]), n, dtype=F64) for k, n in enumerate((7, 5, 9))
    ]
    nodes = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)
    medium = ref.GridMedium(a + nodes @ b, (lo, hi))
    o, d = _rays(64, 1)
    t0 = torch.rand(64, dtype=F64)
    t1 = t0[:, None] + 6.0 * torch.rand(64, 3, dtype=F64)
    tau = medium.optical_depth(o, d, t0, t1)[..., 0]
    # Closed form: clip to the box, then int (a + b.(o + t d)) dt.
    t_in, t_out = ref.majorant.ray_box(o, d, lo, hi)
    s0 = torch.maximum(t0, t_in)[:, None]
    s1 = torch.maximum(torch.minimum(t1, t_out[:, None]), s0)
    bo, bd = (o @ b)[:, None], (d @ b)[:, None]
    exact = (a + bo) * (s1 - s0) + 0.5 * bd * (s1**2 - s0**2)
    assert float(exact.abs().max()) > 1.0  # most rays cross the box
    torch.testing.assert_close(tau, exact, rtol=0, atol=1e-11)


def _cloud_scene() -> ref.Scene:
    g = torch.Generator().manual_seed(3)
    density = 4.0 * torch.rand(12, 12, 12, generator=g, dtype=F64) ** 2
    grid = ref.GridMedium(density, ((-1, -1, -1), (1, 1, 1)), albedo=(0.8, 0.8, 0.8))
    ball = ref.HomogeneousMedium(
        0.5, 1.0, bbox=((-0.3, -0.3, 0.2), (0.5, 0.5, 1.0)), shape="ellipsoid"
    )
    return ref.Scene(media=[grid, ball])


def test_exact_primary_matches_exact_optical_depths_and_brute_force_depth():
    scene = _cloud_scene()
    n = 300
    o, d = _rays(n, 2)
    t0, t1 = media_interval(scene, o, d, 0.0, torch.full((n,), math.inf, dtype=F64))
    trans, depth = exact_primary(scene, o, d, t0, t1)
    # Each medium's own exact optical depth (the grid's pieces; the ellipsoid's chord).
    exact = torch.exp(-scene.optical_depth(o, d, t0, t1[:, None])[:, 0])
    assert float((1 - exact).max()) > 0.5
    torch.testing.assert_close(trans, exact, rtol=0, atol=1e-12)
    # The depth integral int t T sigma dt against a fine trapezoid rule on a few rays.
    for i in range(0, n, 37):
        s = torch.linspace(0.0, 1.0, 200_001, dtype=F64)
        t = t0[i] + (t1[i] - t0[i]) * s
        sigma = scene.extinction(o[i] + t[:, None] * d[i])
        tau = torch.cat([torch.zeros(1, 3, dtype=F64), torch.cumulative_trapezoid(sigma, t, dim=0)])
        reference = torch.trapezoid(t[:, None] * torch.exp(-tau) * sigma, t, dim=0).mean()
        # Within a piece T comes from the linear interpolant of sigma: a relative error of
        # ~1e-5 here, where the step doubling it replaces stopped at an absolute 1e-3.
        assert abs(float(depth[i] - reference)) < 1e-4 * float(reference), (i, float(depth[i]))
    # The step doubling it replaces agrees to its tolerance (its error estimate is optimistic).
    _, trans_doubling, _, _ = ea_integrate(scene, o, d, t0, t1, 1e-6, 12, 1 << 21)
    torch.testing.assert_close(trans, trans_doubling, rtol=0, atol=2e-4)


def _image_z(a: dict, b: dict, spp_a: int, spp_b: int) -> np.ndarray:
    """Per channel, ``sum_pixels (a - b) / sqrt(sum_pixels var)``: the pixels are independent,
    the channels of one pixel are not (so they are not pooled)."""
    variance = a["variance"] / spp_a + b["variance"] / spp_b
    return (a["mean"] - b["mean"]).sum((0, 1)) / np.sqrt(variance.sum((0, 1)))


def test_absorption_by_weight_agrees_with_the_analog_estimator_and_is_less_noisy():
    spp = 96
    weight = nerf_sphere(16, spp, seed=1, absorption="weight")
    event = nerf_sphere(16, spp, seed=2, absorption="event")
    # The image sum per channel: standard normal for two unbiased estimators of one image.
    image_z = _image_z(weight, event, spp, spp)
    assert np.all(np.abs(image_z) < 4.0), image_z
    # The sphere's albedo is 0.89: weighting removes the absorb-or-scatter coin flip.
    assert weight["variance"].mean() < 0.9 * event["variance"].mean()


def _content(path: Path) -> bytes:
    """A file's bytes; an EXR's pixels (its header carries the time it was written)."""
    if path.suffix != ".exr":
        return path.read_bytes()
    import OpenImageIO as oiio

    image = oiio.ImageInput.open(str(path))
    try:
        return image.read_image(format=oiio.FLOAT).tobytes()
    finally:
        image.close()


def _files(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(_content(p)).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "dataset.json"  # wall times
    }


@pytest.mark.skipif(not fork_available(), reason="worker processes need fork")
@pytest.mark.parametrize("preset", ["tiny", "solids"])
def test_dataset_does_not_depend_on_the_number_of_workers(preset, tmp_path):
    views = {"train": 3, "val": 1, "test": 1}
    kwargs = dict(resolution=12, spp=2, views=views, progress=False)
    one = make_dataset(PRESETS / f"{preset}.yaml", tmp_path / "one", workers=1, **kwargs)
    two = make_dataset(PRESETS / f"{preset}.yaml", tmp_path / "two", workers=2, **kwargs)
    assert _files(one) == _files(two)
    assert len(_files(one)) > 10


def _fails_on_third(task):
    if task == 3:
        raise ValueError("view 3 is broken")
    return torch.full((2,), float(task))


def _dies_on_second(task):
    if task == 2:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer would
    return torch.zeros(1)


@pytest.mark.skipif(not fork_available(), reason="worker processes need fork")
def test_workers_return_every_result_and_raise_the_first_error():
    results = dict(map_views(lambda t: torch.full((2,), float(t)), range(6), 2))
    assert {k: v.tolist() for k, v in results.items()} == {k: [float(k)] * 2 for k in range(6)}
    with pytest.raises(ValueError, match="view 3 is broken"):
        list(map_views(_fails_on_third, range(6), 2))
    with pytest.raises(RunAborted, match="worker process died"):
        list(map_views(_dies_on_second, range(4), 2))


def test_exact_shadow_transmittance_agrees_with_ratio_tracking(monkeypatch):
    spp = 64
    exact = nerf_sphere(16, spp, seed=3)  # a homogeneous medium: closed-form shadow rays
    monkeypatch.setattr(ref.Scene, "has_analytic_optical_depth", property(lambda self: False))
    ratio = nerf_sphere(16, spp, seed=4)  # ratio tracking of the same shadow rays
    image_z = _image_z(exact, ratio, spp, spp)
    assert np.all(np.abs(image_z) < 4.0), image_z
    assert exact["variance"].mean() < ratio["variance"].mean()  # no ratio-tracking noise
