"""The path tracer after the speed work of issue 17 solves the same equation as before it.

``tests/data/reference_views.npz`` holds the first training view of each path-traced preset
rendered by the implementation before that work (commit d05a0de; the generator is
``tests/data/make_reference_views.py``): the mean image and its per-pixel standard error from
the spread of 128-256 independent passes. Here the same view is rendered by the current
implementation with another seed (128 passes), and every pixel and channel is z-tested:
``z = (new - old) / sqrt(se_new^2 + se_old^2)``. Both renders are unbiased estimates of the same
pixels, so ``z`` is close to standard normal; a changed estimator with a bias of a fraction of
a standard error over many pixels moves the mean of ``z``, and a bias in a few pixels fills the
tail. The mean of the pixel scores is not tested: with standard errors estimated from the
same samples, a right-skewed pixel (a rare bright path) scores low more often than high.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
SPP = 128


def _fixture_module():
    spec = importlib.util.spec_from_file_location(
        "make_reference_views", DATA / "make_reference_views.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("preset", ["solids", "glossy", "cloud"])
def test_first_view_agrees_with_the_previous_implementation(preset, one_thread):
    fixture = np.load(DATA / "reference_views.npz")
    make = _fixture_module()
    resolution, _ = make.VIEWS[preset]
    presets = str(DATA.parent.parent / "configs" / "scenes")
    image = make.render(preset, resolution, SPP, presets=presets, seed=make.SEED + 1)
    new, se_new = image.rgb.double().numpy(), image.rgb_error.double().numpy()
    old = fixture[f"{preset}_rgb"].astype(np.float64)
    se_old = fixture[f"{preset}_stderr"].astype(np.float64)
    scale = np.sqrt(se_new**2 + se_old**2)
    noisy = scale > 0
    # Pixels without noise in either render (empty background) must agree exactly.
    np.testing.assert_allclose(new[~noisy], old[~noisy], atol=1e-6)
    z = (new[noisy] - old[noisy]) / scale[noisy]
    assert z.size > 500
    # The whole image per channel: sum_p (new - old) / sqrt(sum_p scale^2) is standard normal
    # for unbiased renders (a sum over ~600 independent pixels). A bias of 1 % of the image
    # moves it by about 3 here.
    image_z = (new - old).sum((0, 1)) / np.sqrt((scale**2).sum((0, 1)))
    assert np.all(np.abs(image_z) < 4.0), (preset, image_z.tolist())
    # Pixel by pixel: the tail beyond 3 is 0.27 % for normal scores; skewed pixels (highlights,
    # a rare bright path) and standard errors estimated from the same samples fatten it, to
    # under 2 % over several seeds. A localised bias (a wrong lobe, a lost light) fills it.
    tail = float(np.mean(np.abs(z) > 3.0))
    assert tail < 0.03, (preset, tail, float(np.abs(z).max()))
    assert 0.75 < float(z.std()) < 1.3, (preset, float(z.std()))
