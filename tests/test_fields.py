"""Positional encoding and the NeRF MLP."""

import math

import pytest
import torch

from nerf import PAPER_NERF_PARAMETERS, NeRFField, NeRFFieldOptions, PositionalEncoding


def test_encoding_closed_form_values():
    enc = PositionalEncoding(3, n_frequencies=3, include_input=True)
    x = torch.tensor([[0.3, -1.2, 2.0]])
    out = enc(x)[0]
    assert enc.out_dim == 3 * (1 + 2 * 3) == out.shape[-1]
    torch.testing.assert_close(out[:3], x[0])
    for k in range(3):
        block = out[3 + 6 * k : 3 + 6 * (k + 1)]
        torch.testing.assert_close(block[:3], torch.sin(2.0**k * x[0]))
        torch.testing.assert_close(block[3:], torch.cos(2.0**k * x[0]))


def test_encoding_pi_convention():
    plain = PositionalEncoding(1, n_frequencies=2, include_input=False)
    with_pi = PositionalEncoding(1, n_frequencies=2, include_input=False, use_pi=True)
    x = torch.tensor([[0.25]])
    torch.testing.assert_close(with_pi(x), plain(math.pi * x))
    # sin(pi * 0.25) and sin(2 pi * 0.25)
    torch.testing.assert_close(with_pi(x)[0, [0, 2]], torch.tensor([math.sqrt(0.5), 1.0]))


def _paper_count() -> int:
    def linear(i, o):
        return i * o + o

    pos, view, w = 3 + 3 * 2 * 10, 3 + 3 * 2 * 4, 256
    trunk = linear(pos, w) + 3 * linear(w, w) + linear(w + pos, w) + 3 * linear(w, w)
    heads = linear(w, 1) + linear(w, w) + linear(w + view, 128) + linear(128, 3)
    return trunk + heads


def test_paper_preset_has_the_paper_parameter_count():
    field = NeRFField(NeRFFieldOptions.paper())
    n = sum(p.numel() for p in field.parameters())
    assert n == _paper_count() == PAPER_NERF_PARAMETERS == 595_844


@pytest.mark.parametrize("activation", ["relu", "softplus"])
def test_output_ranges_and_view_dependence(activation):
    torch.manual_seed(0)
    field = NeRFField(NeRFFieldOptions(depth=4, width=64, skips=[2], density_activation=activation))
    positions = torch.randn(512, 3) * 3
    d1 = torch.nn.functional.normalize(torch.randn(512, 3), dim=-1)
    d2 = torch.nn.functional.normalize(torch.randn(512, 3), dim=-1)
    rgb1, sigma1 = field(positions, d1)
    rgb2, sigma2 = field(positions, d2)
    assert ((rgb1 > 0) & (rgb1 < 1)).all() and (sigma1 >= 0).all()
    torch.testing.assert_close(sigma1, sigma2)  # density does not depend on the view
    torch.testing.assert_close(sigma1, field.density(positions))
    assert (rgb1 - rgb2).abs().max() > 1e-4  # colour does


def test_view_independent_field_ignores_direction():
    field = NeRFField(NeRFFieldOptions(depth=2, width=32, skips=[], view_dependent=False))
    p = torch.randn(64, 3)
    a = field(p, torch.tensor([[1.0, 0.0, 0.0]]).expand(64, 3))[0]
    b = field(p, torch.tensor([[0.0, 0.0, 1.0]]).expand(64, 3))[0]
    assert torch.equal(a, b)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="skip"):
        NeRFField(NeRFFieldOptions(depth=4, skips=[4]))
    with pytest.raises(ValueError, match="density_activation"):
        NeRFField(NeRFFieldOptions(density_activation="exp"))
