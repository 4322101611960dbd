"""The reference renderer's speed and efficiency, side by side with Mitsuba 3 where installed.

Two measurements, each in the calling process with one intra-op thread (the way the dataset
writer runs every render worker, :mod:`nerf.scene.workers`):

* **The sphere** (issue 17's scene): a homogeneous, forward-scattering sphere (``sigma_t`` 4.5,
  albedo 0.89, ``g`` 0.6) under a uniform environment and a sun, seen by one camera. Rendered by
  :func:`nerf.reference.path_trace` with ``absorption="weight"`` (the default) and ``"event"``
  (the analog estimator), and by Mitsuba 3's ``scalar_rgb`` ``volpath`` (one thread) when
  ``import mitsuba`` works. Every path goes through its own uniformly random point of its pixel
  (a box filter, as Mitsuba's film samples it). Reported: paths/s, the per-sample variance
  (mean over pixels of each pixel's sample variance, channel mean), the efficiency
  ``1 / (variance x seconds per path)``, and the agreement with Mitsuba (per-pixel z-scores).
* **The presets**: the first training view of each path-traced scene preset as
  ``nerf-make-scene`` renders it (its spp, its pixel sampling), seconds per view and paths/s;
  presets with media also with every tracker, with the volume walks in PyTorch, and at 8x
  their spp (issue 17's ``cloud`` at 64 spp, where most of a pixel's rays integrate the
  transmittance alone: ``render.depth_samples``).
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import numpy as np
import torch

from nerf.runtime import retaining_memory, set_memory_retention

from .crosscheck import (
    EYE,
    FOV_DEG,
    diffuse_solids,
    grid_cloud,
    mitsuba_available,
    render_mitsuba,
    render_ours,
    sphere,
)

__all__ = ["SPHERE", "mitsuba_sphere", "nerf_sphere", "preset_view", "renderer_benchmarks"]

SPHERE = {
    "sigma_t": 4.5,
    "albedo": 4.0 / 4.5,
    "g": 0.6,
    "environment": (0.4, 0.5, 0.7),
    "sun_direction": (-0.4, -0.3, -1.0),  # where the light travels (Mitsuba's convention too)
    "sun_irradiance": (3.0, 3.0, 3.0),
    "eye": EYE,  # the cross-check scenes' camera (nerf.bench.crosscheck)
    "fov_deg": FOV_DEG,
    "max_depth": 16,  # scattering vertices; Mitsuba's max_depth counts segments: 17
}


def nerf_sphere(
    resolution: int, spp: int, seed: int, absorption: str = "weight", native: bool = True
) -> dict:
    """The sphere by :func:`nerf.reference.path_trace`: ``{"mean", "variance", "seconds"}``
    (``native=False``: the volume walks in PyTorch, :func:`nerf.reference.native.disabled`)."""
    return render_ours(sphere(SPHERE), resolution, spp, seed, native, absorption=absorption)


def mitsuba_sphere(resolution: int, spp: int, seed: int, passes: int = 8) -> dict:
    """The sphere by Mitsuba 3 ``scalar_rgb`` ``volpath`` on one thread, in ``passes``
    independent renders (their spread gives the per-sample variance)."""
    return render_mitsuba(sphere(SPHERE), resolution, spp, seed, passes)


def _row(name: str, result: dict, paths: int) -> dict[str, Any]:
    variance = float(result["variance"].mean())
    per_path = result["seconds"] / paths
    return {
        "renderer": name,
        "paths": paths,
        "seconds": result["seconds"],
        "paths_per_second": round(paths / result["seconds"]),
        "variance_per_sample": variance,
        "efficiency": 1.0 / max(variance * per_path, 1e-300),
    }


def _z_scores(a: dict, b: dict, spp_a: int, spp_b: int) -> dict[str, float]:
    scale = np.sqrt(a["variance"] / spp_a + b["variance"] / spp_b)
    noisy = scale > 1e-6  # the environment seen past the sphere is exact in both
    z = (a["mean"][noisy] - b["mean"][noisy]) / scale[noisy]
    return {"pixels": int(z.size), "z_std": float(z.std()), "tail_3": float(np.mean(np.abs(z) > 3))}


def sphere_benchmark(resolution: int, spp: int) -> dict[str, Any]:
    """All renderers of the sphere, one row each, and their agreement with Mitsuba."""
    paths = resolution * resolution * spp
    weight = nerf_sphere(resolution, spp, seed=1, absorption="weight")
    event = nerf_sphere(resolution, spp, seed=2, absorption="event")
    pytorch = nerf_sphere(resolution, spp, seed=4, absorption="weight", native=False)
    rows = [
        _row("nerf (absorption=weight)", weight, paths),
        _row("nerf (absorption=event)", event, paths),
        _row("nerf (absorption=weight), volume walks in PyTorch", pytorch, paths),
    ]
    report: dict[str, Any] = {"resolution": resolution, "spp": spp, "rows": rows}
    if mitsuba_available():
        mi = mitsuba_sphere(resolution, spp, seed=3)
        rows.append(_row("mitsuba 3 scalar_rgb volpath", mi, resolution * resolution * mi["spp"]))
        report["agreement_with_mitsuba"] = _z_scores(weight, mi, spp, mi["spp"])
        best = rows[0]
        report["ratio_to_mitsuba"] = {
            "paths_per_second": best["paths_per_second"] / rows[-1]["paths_per_second"],
            "efficiency": best["efficiency"] / rows[-1]["efficiency"],
        }
    return report


def crosscheck_benchmark(resolution: int, spp: int) -> list[dict[str, Any]]:
    """The other scenes both renderers express (:mod:`nerf.bench.crosscheck`: a grid cloud, and
    Lambertian meshes as a stand-in for ``solids``, whose 3-D textures Mitsuba has no form of):
    ours against Mitsuba, paths/s, variance and efficiency, where Mitsuba is installed."""
    if not mitsuba_available():
        return []
    out = []
    paths = resolution * resolution * spp
    for k, scene in enumerate((grid_cloud(), diffuse_solids())):
        ours = render_ours(scene, resolution, spp, seed=10 + 2 * k)
        mi = render_mitsuba(scene, resolution, spp, seed=11 + 2 * k)
        rows = [
            _row("nerf", ours, paths),
            _row("mitsuba 3 scalar_rgb volpath", mi, resolution * resolution * mi["spp"]),
        ]
        out.append(
            {
                "scene": scene.name,
                "rows": rows,
                "agreement_with_mitsuba": _z_scores(ours, mi, spp, mi["spp"]),
                "ratio_to_mitsuba": {
                    "paths_per_second": rows[0]["paths_per_second"] / rows[1]["paths_per_second"],
                    "efficiency": rows[0]["efficiency"] / rows[1]["efficiency"],
                },
            }
        )
    return out


def preset_view(
    preset: str,
    resolution: int | None = None,
    tracking: str | None = None,
    native: bool = True,
    spp: int | None = None,
) -> dict[str, Any]:
    """The first training view of a scene preset, rendered as the dataset writer does
    (``tracking`` overrides the scene's free-flight sampling, ``spp`` its samples per pixel;
    ``native=False`` runs the volume walks in PyTorch)."""
    from nerf.reference import native as native_walks
    from nerf.resources import find_preset
    from nerf.scene.build import build_scene, make_render_fn
    from nerf.scene.description import load_scene_description, resolve
    from nerf.scene.rig import make_rig
    from nerf.scene.views import render_view

    description = resolve(
        load_scene_description(find_preset(preset, "scenes")),
        seed=None, resolution=resolution, spp=spp, views=None,
    )  # fmt: skip
    if tracking is not None:
        description.render.tracking = tracking
    built = build_scene(description)
    views = make_rig(description.camera, description.bbox, description.seed).splits["train"]
    settings = description.render
    spp = settings.spp if settings.integrator == "path" else 1
    render_fn = make_render_fn(built, spp=1)
    with contextlib.nullcontext() if native else native_walks.disabled():
        start = time.perf_counter()
        image = render_view(
            render_fn, views.intrinsics, views.poses[0], 0, settings.chunk_rays, spp,
            settings.depth_samples,
        )  # fmt: skip
        seconds = time.perf_counter() - start
    pixels = views.intrinsics.width * views.intrinsics.height
    return {
        "preset": preset,
        "tracking": settings.tracking if built.media else None,
        "walks": _walks(built, native),
        "resolution": views.intrinsics.width,
        "spp": spp,
        "seconds_per_view": round(seconds, 3),
        "paths_per_second": round(pixels * spp / seconds),
        "mean_stderr": float(image.rgb_error.mean()) if image.rgb_error is not None else None,
    }


def _walks(built, native: bool) -> str:
    """Which walks rendered a preset: the volume walks (native or PyTorch) where it has media,
    else the compiled surface wavefront or the PyTorch loop."""
    from nerf.reference import native as native_walks
    from nerf.reference import native_surfaces

    if built.media:
        return "native" if native and native_walks.available() else "pytorch"
    render, intersector = built.description.render, built.scene.intersector
    compiled = native and native_surfaces.available() and intersector is not None
    compiled = compiled and render.integrator == "path" and render.guiding is None
    return "native surfaces" if compiled and intersector.has_embree_faces else "pytorch"


def renderer_benchmarks(quick: bool, presets: list[str]) -> dict[str, Any]:
    """The renderer section of ``bench.json`` (one thread; see the module docstring)."""
    before, retained = torch.get_num_threads(), retaining_memory()
    torch.set_num_threads(1)
    set_memory_retention(True)  # as the dataset writer's render workers
    try:
        sphere = sphere_benchmark(12 if quick else 48, 16 if quick else 256)
        crosschecks = crosscheck_benchmark(12 if quick else 48, 16 if quick else 256)
        views = []
        for preset in presets:
            first = preset_view(preset, 16 if quick else None)
            views.append(first)
            if first["tracking"] is not None and not quick:  # media: every tracker
                for mode in ("delta", "spectral", "decomposition"):
                    if mode != first["tracking"]:
                        views.append(preset_view(preset, None, mode))
                if first["walks"] == "native":  # side by side: the walks in PyTorch
                    views.append(preset_view(preset, None, None, native=False))
                    # 8x the spp (issue 17's cloud at 64): most rays skip the depth integral
                    views.append(preset_view(preset, None, None, spp=8 * first["spp"]))
            elif first["walks"] == "native surfaces" and not quick:  # and the PyTorch loop
                views.append(preset_view(preset, None, None, native=False))
    finally:
        torch.set_num_threads(before)
        set_memory_retention(retained)
    return {"threads": 1, "sphere": sphere, "crosschecks": crosschecks, "presets": views}
