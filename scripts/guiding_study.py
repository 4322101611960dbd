"""Volume path guiding against the unguided renderer, at equal time and at equal samples.

    python scripts/guiding_study.py --out bench/guiding [--scenes backlit_cloud,room]
        [--size 32] [--seconds 30] [--reference-spp 2048] [--quick]

For each scene preset, one camera made for the study (the cloud seen against the sun; the room
from inside), and each method — unguided (delta tracking), guided directions only, guided
Russian roulette and splitting only, both, guided distances only, all three — it measures:

- **equal samples**: every method at the spp that fills ``--seconds`` for the unguided
  renderer (a short calibration run sets it): relMSE, seconds, and the efficiency gain, the
  ratio of relMSE x seconds against the unguided one's (the equal-time gain without the noise
  of a calibration);
- **equal time**: every method rendered with the spp its equal-samples run says fills
  ``--seconds`` (the cache's training rounds are part of that time), and its relMSE.

relMSE is ``mean((x - ref)^2 / (ref^2 + 0.01))`` over pixels and channels (Müller et al. 2017's
denominator). The reference is the unguided renderer at ``--reference-spp`` with another seed;
its own expected relMSE (from its standard errors) is reported beside it, and subtracted from
nothing: a figure near it means "as good as the reference can tell". Guided distance sampling
(the paper's third component, ``Guiding(distance=True)``) is measured alone and with the other
two.

Writes ``OUT/guiding.json`` (figures, settings, versions), ``OUT/guiding.md`` (the tables) and per
scene ``OUT/<scene>.png``: unguided | guided | reference | error of each at equal time. The
renderer runs one intra-op thread (its per-operation overhead makes two slower); run it on an
idle machine, since a second process on two cores changes every time here.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nerf.cameras import Intrinsics, look_at, pixel_rays
from nerf.io import apply_colormap, atomic_write_json, atomic_write_text, image_grid, write_image
from nerf.reference import path_trace
from nerf.reference.guiding import Guiding
from nerf.runtime import environment_info
from nerf.scene.build import build_scene
from nerf.scene.description import load_scene_description, resolve

CAMERAS = {
    "backlit_cloud": {"eye": (-2.2, -2.2, 0.3), "target": (0.0, 0.0, 0.0), "fov": 0.9},
    "room": {"eye": (0.9, -0.9, -0.3), "target": (-0.3, 0.3, 0.2), "fov": 1.2},
}
"""The study's camera per scene: the cloud with the sun behind it, the room from inside."""

METHODS = {
    "unguided": None,
    "guided directions": Guiding(roulette=False),
    "guided roulette + splitting": Guiding(directional=False),
    "guided (both)": Guiding(),
    "guided distances": Guiding(directional=False, roulette=False, distance=True),
    "guided (all three)": Guiding(distance=True),
}


def rel_mse(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float(((x - ref) ** 2 / (ref**2 + 1e-2)).mean())


def render(scene, rays, spp, max_depth, seed, guiding):
    start = time.perf_counter()
    result = path_trace(
        scene, rays, spp=spp, max_depth=max_depth, seed=seed, progress=False,
        num_threads=1, guiding=guiding,
    )  # fmt: skip
    return result, time.perf_counter() - start


def study_scene(name, args, log):
    description = resolve(load_scene_description(name))
    built = build_scene(description)
    camera = CAMERAS[name]
    intrinsics = Intrinsics.from_camera_angle_x(camera["fov"], args.size, args.size)
    c2w = look_at(camera["eye"], camera["target"])
    rays = pixel_rays(intrinsics, c2w, dtype=torch.float64).reshape(-1)
    max_depth = description.render.max_depth
    log(f"{name}: reference, {args.reference_spp} spp at {args.size}x{args.size}")
    ref, ref_seconds = render(built.scene, rays, args.reference_spp, max_depth, 1000, None)
    ref_rgb = ref.rgb
    ref_own = float((ref.rgb_error**2 / (ref_rgb**2 + 1e-2)).mean())
    rows, images = [], {}
    _, t_cal = render(built.scene, rays, args.calibration_spp, max_depth, 7, None)
    equal_spp = max(args.calibration_spp, round(args.calibration_spp * args.seconds / t_cal))
    for method, guiding in METHODS.items():
        # Equal samples first (the unguided equal-time spp); its time calibrates equal time.
        same, same_seconds = render(built.scene, rays, equal_spp, max_depth, 13, guiding)
        spp = max(2, round(equal_spp * args.seconds / max(same_seconds, 1e-6)))
        result, seconds = render(built.scene, rays, spp, max_depth, 11, guiding)
        stats = result.stats.get("guiding", {})
        same_rel = rel_mse(same.rgb, ref_rgb)
        rows.append(
            {
                "method": method,
                "equal_time": {
                    "spp": spp,
                    "seconds": seconds,
                    "rel_mse": rel_mse(result.rgb, ref_rgb),
                    "training_seconds": stats.get("training_seconds", 0.0),
                },
                "equal_spp": {
                    "spp": equal_spp,
                    "seconds": same_seconds,
                    "rel_mse": same_rel,
                    "rel_mse_x_seconds": same_rel * same_seconds,
                },
                "guiding": {k: v for k, v in stats.items()},
            }
        )
        images[method] = result.rgb
        log(
            f"  {method}: equal time {spp} spp, {seconds:.1f} s, relMSE "
            f"{rows[-1]['equal_time']['rel_mse']:.4g}; equal spp {equal_spp}: "
            f"{same_seconds:.1f} s, relMSE {same_rel:.4g}"
        )
    base = rows[0]["equal_time"]["rel_mse"]
    base_product = rows[0]["equal_spp"]["rel_mse_x_seconds"]
    for row in rows:
        row["equal_time"]["gain"] = base / max(row["equal_time"]["rel_mse"], 1e-300)
        row["equal_spp"]["efficiency_gain"] = base_product / max(
            row["equal_spp"]["rel_mse_x_seconds"], 1e-300
        )
    write_figure(args.out / f"{name}.png", images, ref_rgb, args.size)
    return {
        "scene": name,
        "camera": camera,
        "size": args.size,
        "max_depth": max_depth,
        "reference": {"spp": args.reference_spp, "seconds": ref_seconds, "own_rel_mse": ref_own},
        "methods": rows,
    }


def write_figure(path, images, ref, size):
    def show(rgb):
        x = rgb.reshape(size, size, 3).clamp_min(0.0).float()
        return (x / (1.0 + x)) ** (1.0 / 2.2)  # Reinhard, then display gamma

    def error(rgb):
        e = ((rgb - ref) ** 2 / (ref**2 + 1e-2)).mean(-1).reshape(size, size)
        return apply_colormap(e.sqrt(), "inferno", vmin=0.0, vmax=1.0)

    unguided, guided = images["unguided"], images["guided (both)"]
    tiles = [show(unguided), show(guided), show(ref), error(unguided), error(guided)]
    grid = image_grid([t[..., :3].float() for t in tiles], ncols=5)
    scale = max(1, 192 // size)
    grid = grid.repeat_interleave(scale, 0).repeat_interleave(scale, 1)
    write_image(path, grid)


def markdown(results) -> str:
    lines = []
    for r in results:
        ref = r["reference"]
        lines += [
            f"### {r['scene']} ({r['size']}x{r['size']}, max depth {r['max_depth']})",
            "",
            f"Reference: unguided, {ref['spp']} spp, {ref['seconds']:.0f} s; its own expected "
            f"relMSE {ref['own_rel_mse']:.2g}.",
            "",
            f"| method | equal spp ({r['methods'][0]['equal_spp']['spp']}): s | relMSE | "
            "efficiency gain | equal time: spp | s | relMSE | gain | training s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for m in r["methods"]:
            t, s = m["equal_time"], m["equal_spp"]
            lines.append(
                f"| {m['method']} | {s['seconds']:.1f} | {s['rel_mse']:.4g} | "
                f"{s['efficiency_gain']:.2f}x | {t['spp']} | {t['seconds']:.1f} | "
                f"{t['rel_mse']:.4g} | {t['gain']:.2f}x | {t['training_seconds']:.1f} |"
            )
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scenes", default="backlit_cloud,room")
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--reference-spp", type=int, default=2048)
    parser.add_argument("--calibration-spp", type=int, default=8)
    parser.add_argument("--quick", action="store_true", help="tiny sizes (a smoke run)")
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.seconds, args.reference_spp, args.calibration_spp = 8, 2.0, 64, 4
    scenes = [s for s in args.scenes.split(",") if s]
    unknown = [s for s in scenes if s not in CAMERAS]
    if unknown:
        print(f"guiding_study: no study camera for {unknown}; known: {sorted(CAMERAS)}")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)

    def log(message):
        print(message, flush=True)

    results = [study_scene(name, args, log) for name in scenes]
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    methods = {k: None if g is None else dataclasses.asdict(g) for k, g in METHODS.items()}
    record = {
        "settings": settings,
        "methods": methods,
        "environment": environment_info(),
        "results": results,
    }
    atomic_write_json(args.out / "guiding.json", record)
    atomic_write_text(args.out / "guiding.md", markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
