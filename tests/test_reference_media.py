"""Numerical contracts of the reference renderer's media, phase function and free-flight sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from nerf.reference import (
    GaussianMixtureMedium,
    GridMedium,
    HenyeyGreenstein,
    HomogeneousMedium,
    MajorantGrid,
    Scene,
    bake_medium,
    sample_flight,
    transmittance,
)
from nerf.reference.tracking import PASSED

F64 = torch.float64


# The tracking loops run many small ops: intra-op threads only add barrier waits.
pytestmark = pytest.mark.usefixtures("one_thread")


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _hetero_grid(seed: int = 0, n: int = 12, scale: float = 4.0, **kwargs) -> GridMedium:
    density = torch.rand(n, n, n, generator=_gen(seed), dtype=F64) ** 2 * scale
    return GridMedium(density, ((-1, -1, -1), (1, 1, 1)), majorant_resolution=4, **kwargs)


# -- Henyey–Greenstein ----------------------------------------------------------------------


@pytest.mark.parametrize("g", [-0.5, 0.0, 0.3, 0.7, 0.95])
def test_hg_normalised_and_mean_cosine(g):
    hg = HenyeyGreenstein(g)
    x, w = np.polynomial.legendre.leggauss(400)
    mu = torch.as_tensor(x, dtype=F64)
    p = hg.eval_cos(mu).numpy()
    assert abs(2 * math.pi * (w * p).sum() - 1.0) < 1e-8
    assert abs(2 * math.pi * (w * p * x).sum() - g) < 1e-8


@pytest.mark.parametrize("g", [-0.5, 0.0, 0.7])
def test_hg_sampling_chi_square(g):
    hg = HenyeyGreenstein(g)
    n = 200_000
    wo = torch.nn.functional.normalize(torch.randn(n, 3, generator=_gen(1), dtype=F64), dim=-1)
    wi, pdf = hg.sample(wo, torch.rand(n, 2, generator=_gen(2), dtype=F64))
    assert torch.allclose(wi.norm(dim=-1), torch.ones(n, dtype=F64))
    assert torch.allclose(pdf, hg.eval(wo, wi))
    cos = -(wo * wi).sum(-1)  # scattering cosine, see the phase module's convention
    edges = np.linspace(-1, 1, 41)
    observed, _ = np.histogram(cos.numpy(), edges)
    # Expected counts: integrate the pdf over each bin of cos (2 pi p(mu) dmu).
    fine = torch.linspace(-1, 1, 40 * 200 + 1, dtype=F64)
    dens = 2 * math.pi * hg.eval_cos(fine).numpy()
    cells = np.array(
        [
            np.trapezoid(
                dens[i * 200 : (i + 1) * 200 + 1], fine[i * 200 : (i + 1) * 200 + 1].numpy()
            )
            for i in range(40)
        ]
    )
    expected = cells / cells.sum() * n
    assert stats.chisquare(observed, expected).pvalue > 1e-3
    assert abs(float(cos.mean()) - g) < 5 * float(cos.std()) / math.sqrt(n)
    # Azimuth about the propagation direction is uniform: no preferred side.
    assert abs(float((wi + wo * (wo * wi).sum(-1, keepdim=True)).mean(0).norm())) < 0.01


# -- majorants -------------------------------------------------------------------------------


def _mixture() -> GaussianMixtureMedium:
    return GaussianMixtureMedium(
        centers=[[-0.3, 0.0, 0.1], [0.4, 0.2, -0.2], [0.0, -0.4, 0.3]],
        radii=[0.25, 0.3, 0.15],
        peak_densities=[6.0, 3.0, 9.0],
        colors=[[1.0, 0.2, 0.1], [0.1, 0.9, 0.3], [0.2, 0.3, 1.0]],
    )


@pytest.mark.parametrize("kind", ["grid", "chromatic", "mixture", "ellipsoid", "combined"])
def test_majorant_bounds_extinction(kind):
    media = {
        "grid": [_hetero_grid()],
        "chromatic": [_hetero_grid(sigma_t_rgb_scale=(1.0, 0.5, 2.0), albedo=(0.9, 0.5, 0.2))],
        "mixture": [_mixture()],
        "ellipsoid": [
            HomogeneousMedium(1.0, 2.0, bbox=((-1, -1, -1), (1, 1, 1)), shape="ellipsoid")
        ],
        "combined": [
            _hetero_grid(),
            _mixture(),
            HomogeneousMedium(0.5, 0.5, bbox=((0, 0, 0), (1.5, 1.5, 1.5))),
        ],
    }[kind]
    scene = Scene(media=media)
    x = (torch.rand(200_000, 3, generator=_gen(3), dtype=F64) * 2 - 1) * 1.2
    sigma_t = scene.medium_coefficients(x).sigma_t
    grid = scene.majorant
    assert bool((sigma_t.amax(-1) <= grid.lookup(x) + 1e-9).all())
    assert bool((sigma_t.amin(-1) >= grid.lookup(x, "minorant") - 1e-9).all())
    if kind == "grid":
        # Trilinear: the max of each cell's corners is attained, so the bound is tight.
        assert float(grid.majorant.max()) == pytest.approx(float(media[0]._density.max()))


def test_trilinear_majorant_is_exact_per_cell():
    # One majorant cell per trilinear cell: the bound must equal the max over the 8 corners.
    density = torch.rand(5, 5, 5, generator=_gen(4), dtype=F64)
    medium = GridMedium(density, ((0, 0, 0), (4, 4, 4)), majorant_resolution=4)
    grid = medium.majorant_grid()
    corners = torch.stack(
        [density[i : i + 4, j : j + 4, k : k + 4] for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    )
    assert torch.allclose(grid.majorant, corners.amax(0))
    assert torch.allclose(grid.minorant, corners.amin(0))


def test_march_optical_depth_matches_brute_force():
    maj = torch.rand(3, 4, 5, generator=_gen(5), dtype=F64) * 3
    grid = MajorantGrid(torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 2, 1.5]), maj)
    n = 64
    o = torch.randn(n, 3, generator=_gen(6), dtype=F64) * 3
    d = torch.nn.functional.normalize(-o + torch.randn(n, 3, generator=_gen(7), dtype=F64), dim=-1)
    t0, t1 = torch.zeros(n, dtype=F64), torch.full((n,), 10.0, dtype=F64)
    tau = grid.optical_depth(o, d, t0, t1)
    s = torch.linspace(0, 10, 200_001, dtype=F64)
    pts = o[:, None] + s[None, :, None] * d[:, None]
    rate = grid.lookup(pts.reshape(-1, 3)).reshape(n, -1)
    brute = torch.trapezoid(rate, s, dim=-1)
    assert torch.allclose(tau, brute, atol=2e-3)


# -- free flights ----------------------------------------------------------------------------


def _fixed_ray(n):
    o = torch.tensor([[-1.5, -0.23, 0.17]], dtype=F64).expand(n, 3).contiguous()
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.21, -0.13]], dtype=F64), dim=-1)
    return o, d.expand(n, 3).contiguous()


def _exact_cdf(scene, o, d, t):
    """``1 - T(t)`` along one ray by a very fine trapezoid rule of sigma_t (channel 0)."""
    s = torch.linspace(0, float(t[-1]), 400_001, dtype=F64)
    sig = scene.medium_coefficients(o[:1] + s[:, None] * d[:1]).sigma_t[:, 0]
    tau = torch.cat(
        [torch.zeros(1, dtype=F64), torch.cumsum(0.5 * (sig[1:] + sig[:-1]) * (s[1] - s[0]), 0)]
    )
    return 1 - torch.exp(-torch.from_numpy(np.interp(t.numpy(), s.numpy(), tau.numpy())))


@pytest.mark.parametrize("mode", ["delta", "spectral", "decomposition"])
def test_free_flight_distances_chi_square(mode):
    medium = _hetero_grid(seed=8, scale=3.0, albedo=(0.5, 0.5, 0.5))
    scene = Scene(media=[medium])
    n = 100_000
    o, d = _fixed_ray(n)
    t_max = torch.full((n,), 3.2, dtype=F64)
    flight = sample_flight(scene, o, d, t_max, mode=mode, generator=_gen(9))
    collided = flight.event != PASSED
    edges = torch.linspace(0, 3.2, 33, dtype=F64)
    cdf = _exact_cdf(scene, o, d, edges)
    expected = torch.cat([cdf[1:] - cdf[:-1], 1 - cdf[-1:]]).numpy() * n
    observed, _ = np.histogram(flight.t[collided].numpy(), edges.numpy())
    observed = np.append(observed, int((~collided).sum()))
    keep = expected > 5
    obs, exp = observed[keep], expected[keep]
    assert stats.chisquare(obs, exp * obs.sum() / exp.sum()).pvalue > 1e-3
    # Gray medium: every estimator keeps unit weights (spectral up to rounding).
    assert torch.allclose(flight.weight, torch.ones_like(flight.weight))


def test_delta_and_ratio_tracking_agree_on_transmittance():
    medium = _hetero_grid(seed=10, scale=2.0)
    scene = Scene(media=[medium])
    n = 40_000
    o, d = _fixed_ray(n)
    t_max = torch.full((n,), 3.2, dtype=F64)
    exact = float(1 - _exact_cdf(scene, o, d, torch.tensor([3.2], dtype=F64))[0])
    passed = (sample_flight(scene, o, d, t_max, generator=_gen(11)).event == PASSED).to(F64)
    estimates = {"delta tracking": passed}
    for mode in ("delta", "decomposition"):
        estimates[f"ratio/{mode}"] = transmittance(
            scene, o, d, t_max, mode=mode, generator=_gen(12)
        )[:, 0]
    for name, est in estimates.items():
        z = (float(est.mean()) - exact) / (float(est.std()) / math.sqrt(n))
        assert abs(z) < 4, (name, float(est.mean()), exact)
    # Ratio tracking has lower variance than the binary estimator.
    assert float(estimates["ratio/delta"].std()) < float(passed.std())


def test_chromatic_transmittance_per_channel():
    scales = (1.0, 0.5, 2.0)
    medium = _hetero_grid(seed=13, scale=1.0, sigma_t_rgb_scale=scales)
    scene = Scene(media=[medium])
    n = 20_000
    o, d = _fixed_ray(n)
    t_max = torch.full((n,), 3.2, dtype=F64)
    gray = Scene(media=[_hetero_grid(seed=13, scale=1.0)])
    tau = -torch.log(1 - _exact_cdf(gray, o, d, torch.tensor([3.2], dtype=F64)))
    for mode in ("delta", "decomposition"):
        est = transmittance(scene, o, d, t_max, mode=mode, generator=_gen(14))
        for c, s in enumerate(scales):
            z = (float(est[:, c].mean()) - math.exp(-s * float(tau))) / (
                float(est[:, c].std()) / math.sqrt(n) + 1e-12
            )
            assert abs(z) < 4


# -- closed forms ------------------------------------------------------------------------------


def test_gaussian_mixture_optical_depth_matches_quadrature():
    medium = _mixture()
    n = 32
    o = torch.randn(n, 3, generator=_gen(15), dtype=F64) * 2
    d = torch.nn.functional.normalize(
        -o + 0.3 * torch.randn(n, 3, generator=_gen(16), dtype=F64), dim=-1
    )
    t_end = torch.rand(n, 3, generator=_gen(17), dtype=F64) * 5
    tau = medium.optical_depth(o, d, torch.zeros(n, dtype=F64), t_end)[..., 0]
    s = torch.linspace(0, 5, 100_001, dtype=F64)
    sig = medium.sigma_t((o[:, None] + s[None, :, None] * d[:, None]).reshape(-1, 3))[:, 0].reshape(
        n, -1
    )
    cum = torch.cat(
        [
            torch.zeros(n, 1, dtype=F64),
            torch.cumsum(0.5 * (sig[:, 1:] + sig[:, :-1]) * (s[1] - s[0]), -1),
        ],
        -1,
    )
    brute = torch.stack(
        [torch.from_numpy(np.interp(t_end[i].numpy(), s.numpy(), cum[i].numpy())) for i in range(n)]
    )
    assert torch.allclose(tau, brute, atol=1e-6, rtol=1e-6)


def test_ellipsoid_chord_is_analytic():
    medium = HomogeneousMedium(2.0, 0.0, bbox=((-1, -1, -1), (1, 1, 1)), shape="ellipsoid")
    o = torch.tensor([[0.0, 0.3, -5.0]], dtype=F64)
    d = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    tau = medium.optical_depth(o, d, torch.zeros(1, dtype=F64), torch.tensor([[10.0]], dtype=F64))
    assert float(tau[0, 0, 0]) == pytest.approx(2.0 * 2 * math.sqrt(1 - 0.09), rel=1e-12)


def test_bake_medium_reproduces_field_at_nodes_and_between():
    def fn(x):
        return {
            "sigma_t": 1.0 + x[:, 0] + 2 * x[:, 1] - x[:, 2],  # linear: trilinear is exact
            "albedo": torch.full_like(x, 0.5),
            "emission": x.abs(),
        }

    medium = bake_medium(fn, ((0, 0, 0), (1, 1, 1)), 5)
    x = torch.rand(1000, 3, generator=_gen(18), dtype=F64)
    assert torch.allclose(medium.sigma_t(x)[:, 0], fn(x)["sigma_t"], atol=1e-12)
    assert torch.allclose(medium.sigma_s(x)[:, 1], 0.5 * fn(x)["sigma_t"], atol=1e-12)
    with pytest.raises(ValueError):
        bake_medium(lambda x: {"density": x[:, 0]}, ((0, 0, 0), (1, 1, 1)), 4)
