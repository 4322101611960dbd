"""The path tracer against Mitsuba 3 (an independent production renderer), where installed.

Slow-marked (``pytest -m slow``) and skipped without ``mitsuba`` (``pip install -e
".[mitsuba]"``): the scenes of :mod:`nerf.bench.crosscheck`, which both renderers express --
issue 17's homogeneous, forward-scattering sphere, a heterogeneous cloud on a trilinear grid, and
Lambertian meshes on a ground slab, each under a uniform sky and a sun -- rendered by both at
equal samples, every path through a random point of its pixel, and compared per pixel.
Conventions (the module's docstring): Mitsuba's ``directional.direction`` is where the light
travels, as ours; ``irradiance`` is measured on a surface facing the light; Mitsuba's
``max_depth`` counts path segments, one more than our scattering vertices; its ``gridvolume``
holds voxel-centred values, our grids node values.
"""

from __future__ import annotations

import numpy as np
import pytest

from nerf.bench import crosscheck
from nerf.bench.renderer import SPHERE

pytestmark = pytest.mark.slow

SCENES = {
    "sphere": lambda: crosscheck.sphere(SPHERE),
    "grid cloud": crosscheck.grid_cloud,
    "diffuse solids": crosscheck.diffuse_solids,
}


@pytest.mark.parametrize("name", list(SCENES))
def test_scene_agrees_with_mitsuba_per_pixel(name):
    pytest.importorskip("mitsuba", reason="Mitsuba 3 is not installed (pip install mitsuba)")
    scene = SCENES[name]()
    resolution, spp = 24, 256
    ours = crosscheck.render_ours(scene, resolution, spp, seed=5)
    theirs = crosscheck.render_mitsuba(scene, resolution, spp, seed=6)
    scale = np.sqrt(ours["variance"] / spp + theirs["variance"] / theirs["spp"])
    noisy = scale > 1e-6  # the sky seen past everything is exact in both
    z = (ours["mean"][noisy] - theirs["mean"][noisy]) / scale[noisy]
    assert z.size > 500  # the scene covers a good part of the 24 x 24 pixels
    # Per channel (the channels of one pixel are correlated; the pixels are independent).
    image_z = (ours["mean"] - theirs["mean"]).sum((0, 1)) / np.sqrt((scale**2).sum((0, 1)))
    assert np.all(np.abs(image_z) < 4.0), image_z
    assert float(np.mean(np.abs(z) > 3.0)) < 0.02
    assert 0.8 < float(z.std()) < 1.25
    # Where nothing is hit both return the sky's radiance exactly.
    np.testing.assert_allclose(ours["mean"][~noisy], theirs["mean"][~noisy], atol=1e-5)
