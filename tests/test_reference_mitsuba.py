"""The path tracer against Mitsuba 3 (an independent production renderer), where installed.

Slow-marked (``pytest -m slow``) and skipped without ``mitsuba`` (``pip install mitsuba``): the
homogeneous, forward-scattering sphere of :mod:`nerf.bench.renderer` under a uniform environment
and a sun, rendered by both at equal samples, every path through a random point of its pixel.
Conventions: Mitsuba's ``directional.direction`` is where the light travels, as ours;
``irradiance`` is measured on a surface facing the light; Mitsuba's ``max_depth`` counts path
segments, one more than our scattering vertices.
"""

from __future__ import annotations

import numpy as np
import pytest

from nerf.bench.renderer import mitsuba_sphere, nerf_sphere

pytestmark = pytest.mark.slow


def test_homogeneous_scattering_sphere_agrees_with_mitsuba_per_pixel():
    pytest.importorskip("mitsuba", reason="Mitsuba 3 is not installed (pip install mitsuba)")
    resolution, spp = 24, 256
    ours = nerf_sphere(resolution, spp, seed=5)
    theirs = mitsuba_sphere(resolution, spp, seed=6)
    scale = np.sqrt(ours["variance"] / spp + theirs["variance"] / theirs["spp"])
    noisy = scale > 1e-6  # the environment seen past the sphere is exact in both
    z = (ours["mean"][noisy] - theirs["mean"][noisy]) / scale[noisy]
    assert z.size > 600  # the sphere covers about 40 % of the 24 x 24 pixels
    # Per channel (the channels of one pixel are correlated; the pixels are independent).
    image_z = (ours["mean"] - theirs["mean"]).sum((0, 1)) / np.sqrt((scale**2).sum((0, 1)))
    assert np.all(np.abs(image_z) < 4.0), image_z
    assert float(np.mean(np.abs(z) > 3.0)) < 0.02
    assert 0.8 < float(z.std()) < 1.25
    # Outside the sphere both return the environment's radiance exactly.
    np.testing.assert_allclose(ours["mean"][~noisy], theirs["mean"][~noisy], atol=1e-5)
