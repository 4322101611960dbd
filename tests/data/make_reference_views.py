"""Regenerates ``reference_views.npz``: the first training view of each path-traced scene preset,
rendered by the path tracer as it was before the speed work of issue 17 (commit d05a0de).

The before/after equivalence test (``tests/test_reference_speed.py``) renders the same views with
the current implementation and z-tests every pixel against this fixture, so a faster renderer
must still solve the same equation. Run from a checkout of the implementation to pin:

    PYTHONPATH=. python tests/data/make_reference_views.py tests/data/reference_views.npz
"""

import sys

import numpy as np
import torch

from nerf.scene.build import build_scene, make_render_fn
from nerf.scene.description import load_scene_description
from nerf.scene.generate import resolve
from nerf.scene.rig import make_rig
from nerf.scene.views import render_view

# preset -> (resolution, samples per pixel) of the fixture: far more samples than the test uses,
# so the fixture's own noise is a small part of each pixel's z-score.
VIEWS = {"solids": (24, 256), "glossy": (24, 256), "cloud": (24, 128)}
SEED = 2017


def render(name: str, resolution: int, spp: int, presets: str = "configs/scenes", seed=SEED):
    description = resolve(
        load_scene_description(f"{presets}/{name}.yaml"),
        seed=None, resolution=resolution, spp=None, views=None,
    )  # fmt: skip
    built = build_scene(description)
    views = make_rig(description.camera, description.bbox, description.seed).splits["train"]
    fn = make_render_fn(built, spp=1)
    return render_view(fn, views.intrinsics, views.poses[0], seed, 1 << 16, spp)


if __name__ == "__main__":
    torch.set_num_threads(1)
    arrays = {}
    for name, (resolution, spp) in VIEWS.items():
        image = render(name, resolution, spp)
        arrays[f"{name}_rgb"] = image.rgb.numpy()
        arrays[f"{name}_stderr"] = image.rgb_error.numpy()
        arrays[f"{name}_alpha"] = image.alpha.numpy()
        arrays[f"{name}_spp"] = np.array(spp)
        print(name, float(image.rgb.mean()), float(image.rgb_error.mean()), flush=True)
    np.savez_compressed(sys.argv[1], **arrays)
