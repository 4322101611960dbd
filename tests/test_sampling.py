"""Statistical and structural contracts of the interval samplers."""

import numpy as np
import pytest
import torch
from scipy import stats

from nerf import hierarchical_samples, sample_pdf, stratified_samples, uniform_edges


@pytest.mark.parametrize("spacing", ["linear", "disparity"])
def test_stratified_edges_stay_in_their_strata_and_are_uniform(spacing):
    near, far, n = 2.0, 6.0, 8
    n_rays = 4000
    even = uniform_edges(near, far, n, n_rays=1, spacing=spacing, dtype=torch.float64)[0]
    edges = stratified_samples(
        near,
        far,
        n,
        n_rays=n_rays,
        spacing=spacing,
        generator=torch.Generator().manual_seed(0),
        dtype=torch.float64,
    )
    assert (edges[:, 0] == near).all() and (edges[:, -1] == far).all()
    assert (edges[:, 1:] >= edges[:, :-1]).all()
    to_s = (lambda t: t) if spacing == "linear" else (lambda t: 1.0 / t)
    s_even, s = to_s(even), to_s(edges)
    h = s_even[1] - s_even[0]
    # Interior edge k lives in [s_k - h/2, s_k + h/2] and is uniform there (KS test per edge).
    for k in range(1, n):
        position = ((s[:, k] - s_even[k]) / h + 0.5).numpy()  # in [0, 1]
        assert position.min() >= 0.0 and position.max() <= 1.0
        assert stats.kstest(position, "uniform").pvalue > 1e-3


def test_stratified_without_generator_is_even_and_deterministic():
    a = stratified_samples(0.0, 1.0, 4, n_rays=2)
    torch.testing.assert_close(a, torch.tensor([[0.0, 0.25, 0.5, 0.75, 1.0]] * 2))


def test_stratified_is_reproducible_from_the_generator():
    a = stratified_samples(1.0, 3.0, 16, n_rays=5, generator=torch.Generator().manual_seed(7))
    b = stratified_samples(1.0, 3.0, 16, n_rays=5, generator=torch.Generator().manual_seed(7))
    c = stratified_samples(1.0, 3.0, 16, n_rays=5, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_inverse_cdf_reproduces_a_piecewise_constant_pdf():
    """One sample per ray from the same pdf: iid draws, checked by chi-square over the bins and
    a KS test of the position within a bin (the pdf is uniform inside each bin)."""
    edges = torch.tensor([0.0, 0.5, 1.0, 2.0, 2.5, 4.0, 5.0], dtype=torch.float64)
    weights = torch.tensor([0.1, 0.0, 0.3, 0.05, 0.4, 0.15], dtype=torch.float64)
    n_rays = 40_000
    samples = sample_pdf(
        edges.expand(n_rays, -1),
        weights.expand(n_rays, -1),
        1,
        generator=torch.Generator().manual_seed(3),
        padding=0.0,
    )[:, 0]
    counts = np.histogram(samples.numpy(), bins=edges.numpy())[0]
    expected = (weights / weights.sum()).numpy() * n_rays
    nonzero = expected > 0
    assert counts[~nonzero].sum() <= 2  # only the 1e-8 floor can put samples there
    chi2 = stats.chisquare(
        counts[nonzero], expected[nonzero] * counts[nonzero].sum() / expected[nonzero].sum()
    )
    assert chi2.pvalue > 1e-3
    bin_index = np.searchsorted(edges.numpy(), samples.numpy(), side="right") - 1
    lo, hi = edges.numpy()[bin_index], edges.numpy()[bin_index + 1]
    assert stats.kstest((samples.numpy() - lo) / (hi - lo), "uniform").pvalue > 1e-3


def test_inverse_cdf_wrong_pdf_is_detected():
    """The chi-square check above has power: samples from a different pdf fail it."""
    edges = torch.linspace(0, 1, 5, dtype=torch.float64)
    weights = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    other = torch.tensor([0.15, 0.2, 0.3, 0.35], dtype=torch.float64)
    samples = sample_pdf(
        edges.expand(20_000, -1),
        other.expand(20_000, -1),
        1,
        generator=torch.Generator().manual_seed(0),
        padding=0.0,
    )[:, 0]
    counts = np.histogram(samples.numpy(), bins=edges.numpy())[0]
    assert stats.chisquare(counts, weights.numpy() * 20_000).pvalue < 1e-6


def test_deterministic_quantiles_without_generator():
    edges = torch.tensor([[0.0, 1.0, 3.0]])
    weights = torch.tensor([[1.0, 1.0]])
    samples = sample_pdf(edges, weights, 4, padding=0.0)
    # CDF: 0 -> 0, 1 -> 0.5, 3 -> 1; quantiles 1/8, 3/8, 5/8, 7/8.
    torch.testing.assert_close(samples, torch.tensor([[0.25, 0.75, 1.5, 2.5]]))


def test_zero_weights_give_uniform_samples_and_no_nan():
    edges = uniform_edges(2.0, 6.0, 16, n_rays=3)
    samples = sample_pdf(edges, torch.zeros(3, 16), 32, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(samples).all()
    assert (samples >= 2.0).all() and (samples <= 6.0).all()
    # Stratified quantiles of a uniform pdf: exactly one sample per 1/32 of the segment.
    slot = ((samples - 2.0) / 4.0 * 32).floor()
    assert torch.equal(slot, torch.arange(32.0).expand(3, -1))


def test_hierarchical_merges_sorted_and_detached():
    edges = uniform_edges(2.0, 6.0, 8, n_rays=2).requires_grad_(False)
    weights = torch.rand(2, 8, requires_grad=True)
    merged = hierarchical_samples(edges, weights, 16, generator=torch.Generator().manual_seed(0))
    assert not merged.requires_grad
    assert (merged[:, 1:] >= merged[:, :-1]).all()
    assert (merged[:, 0] == 2.0).all() and (merged[:, -1] == 6.0).all()
    # Every coarse edge survives the merge.
    for ray in range(2):
        assert torch.isin(edges[ray], merged[ray]).all()


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="spacing"):
        uniform_edges(1.0, 2.0, 4, n_rays=1, spacing="log")
    with pytest.raises(ValueError, match="far"):
        uniform_edges(3.0, 2.0, 4, n_rays=1)
    with pytest.raises(ValueError, match="weights"):
        sample_pdf(torch.zeros(2, 5), torch.zeros(2, 5), 3)
