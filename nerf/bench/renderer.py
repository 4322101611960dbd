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
  ``nerf-make-scene`` renders it (its spp, its pixel sampling), seconds per view and paths/s.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import numpy as np
import torch

from nerf.cameras import Intrinsics, Rays, look_at, pixel_rays

__all__ = ["SPHERE", "mitsuba_sphere", "nerf_sphere", "preset_view", "renderer_benchmarks"]

SPHERE = {
    "sigma_t": 4.5,
    "albedo": 4.0 / 4.5,
    "g": 0.6,
    "environment": (0.4, 0.5, 0.7),
    "sun_direction": (-0.4, -0.3, -1.0),  # where the light travels (Mitsuba's convention too)
    "sun_irradiance": (3.0, 3.0, 3.0),
    "eye": (0.0, -4.0, 1.0),
    "fov_deg": 40.0,
    "max_depth": 16,  # scattering vertices; Mitsuba's max_depth counts segments: 17
}


def _sample_variance(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel mean and unbiased sample variance of ``(spp, H, W, 3)`` samples."""
    return samples.mean(0), samples.var(0, ddof=1)


def nerf_sphere(
    resolution: int, spp: int, seed: int, absorption: str = "weight", native: bool = True
) -> dict:
    """The sphere by :func:`nerf.reference.path_trace`: ``{"mean", "variance", "seconds"}``
    (``native=False``: the volume walks in PyTorch, :func:`nerf.reference.native.disabled`)."""
    import nerf.reference as ref
    from nerf.reference import native as native_walks

    s = SPHERE
    medium = ref.HomogeneousMedium(
        sigma_a=s["sigma_t"] * (1.0 - s["albedo"]),
        sigma_s=s["sigma_t"] * s["albedo"],
        g=s["g"],
        bbox=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
        shape="ellipsoid",
    )
    scene = ref.Scene(
        media=[medium],
        lights=[ref.DirectionalLight(s["sun_direction"], s["sun_irradiance"])],
        environment=ref.EnvironmentLight(kind="uniform", color=s["environment"]),
    )
    intrinsics = Intrinsics.from_camera_angle_x(math.radians(s["fov_deg"]), resolution, resolution)
    pose = look_at(torch.tensor(s["eye"]), torch.zeros(3), torch.tensor([0.0, 0.0, 1.0]))
    generator = torch.Generator().manual_seed(seed)
    passes = [
        pixel_rays(
            intrinsics,
            pose,
            offsets=torch.rand(resolution, resolution, 2, generator=generator, dtype=torch.float64),
        )
        for _ in range(spp)
    ]
    rays = Rays(
        torch.stack([r.origins for r in passes]), torch.stack([r.directions for r in passes])
    )
    with contextlib.nullcontext() if native else native_walks.disabled():
        start = time.perf_counter()
        out = ref.path_trace(
            scene, rays, spp=1, max_depth=s["max_depth"], seed=seed, progress=False,
            absorption=absorption,
        )  # fmt: skip
        seconds = time.perf_counter() - start
    mean, variance = _sample_variance(out.rgb.numpy())
    return {"mean": mean, "variance": variance, "seconds": seconds}


def mitsuba_available() -> bool:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def mitsuba_sphere(resolution: int, spp: int, seed: int, passes: int = 8) -> dict:
    """The sphere by Mitsuba 3 ``scalar_rgb`` ``volpath`` on one thread, in ``passes``
    independent renders (their spread gives the per-sample variance)."""
    import drjit
    import mitsuba

    mitsuba.set_variant("scalar_rgb")
    drjit.set_thread_count(1)
    s = SPHERE
    transform = mitsuba.ScalarTransform4f().look_at(
        origin=list(s["eye"]), target=[0, 0, 0], up=[0, 0, 1]
    )
    scene = mitsuba.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": s["max_depth"] + 1},
            "sensor": {
                "type": "perspective",
                "fov": s["fov_deg"],
                "fov_axis": "x",
                "to_world": transform,
                "film": {
                    "type": "hdrfilm",
                    "width": resolution,
                    "height": resolution,
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                },
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "environment": {
                "type": "constant",
                "radiance": {"type": "rgb", "value": list(s["environment"])},
            },
            "sun": {
                "type": "directional",
                "direction": list(s["sun_direction"]),
                "irradiance": {"type": "rgb", "value": list(s["sun_irradiance"])},
            },
            "sphere": {
                "type": "sphere",
                "radius": 1.0,
                "bsdf": {"type": "null"},
                "interior": {
                    "type": "homogeneous",
                    "albedo": {"type": "rgb", "value": [s["albedo"]] * 3},
                    "sigma_t": s["sigma_t"],
                    "phase": {"type": "hg", "g": s["g"]},
                },
            },
        }
    )
    per_pass = max(1, spp // passes)
    start = time.perf_counter()
    images = [
        np.array(mitsuba.render(scene, seed=seed * passes + k, spp=per_pass), dtype=np.float64)
        for k in range(passes)
    ]
    seconds = time.perf_counter() - start
    mean, pass_variance = _sample_variance(np.stack(images))
    return {
        "mean": mean,
        "variance": pass_variance * per_pass,
        "seconds": seconds,
        "spp": per_pass * passes,
    }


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


def preset_view(
    preset: str, resolution: int | None = None, tracking: str | None = None, native: bool = True
) -> dict[str, Any]:
    """The first training view of a scene preset, rendered as the dataset writer does
    (``tracking`` overrides the scene's free-flight sampling; ``native=False`` runs the volume
    walks in PyTorch)."""
    from nerf.reference import native as native_walks
    from nerf.resources import find_preset
    from nerf.scene.build import build_scene, make_render_fn
    from nerf.scene.dataset import render_view
    from nerf.scene.description import load_scene_description, resolve
    from nerf.scene.rig import make_rig

    description = resolve(
        load_scene_description(find_preset(preset, "scenes")),
        seed=None, resolution=resolution, spp=None, views=None,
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
            render_fn, views.intrinsics, views.poses[0], 0, settings.chunk_rays, spp
        )
        seconds = time.perf_counter() - start
    pixels = views.intrinsics.width * views.intrinsics.height
    return {
        "preset": preset,
        "tracking": settings.tracking if built.media else None,
        "walks": ("native" if native and native_walks.available() else "pytorch")
        if built.media
        else "-",
        "resolution": views.intrinsics.width,
        "spp": spp,
        "seconds_per_view": round(seconds, 3),
        "paths_per_second": round(pixels * spp / seconds),
        "mean_stderr": float(image.rgb_error.mean()) if image.rgb_error is not None else None,
    }


def renderer_benchmarks(quick: bool, presets: list[str]) -> dict[str, Any]:
    """The renderer section of ``bench.json`` (one thread; see the module docstring)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        sphere = sphere_benchmark(12 if quick else 48, 16 if quick else 256)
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
    finally:
        torch.set_num_threads(before)
    return {"threads": 1, "sphere": sphere, "presets": views}
