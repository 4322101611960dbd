"""Unguided against guided path tracing at equal time (Herholz et al. 2019's volume path
guiding, :mod:`nerf.reference.guiding`), each scored by its relMSE against a reference.

Each render gets the same seconds of tracing, the guided one's training rounds included
(:func:`nerf.gallery.equal_time.render_for_seconds`); the reference is the unguided renderer at
many samples, with its own relMSE reported.
"""

from __future__ import annotations

from nerf.metrics import RELATIVE_MSE_EPSILON
from nerf.reference.guiding import Guiding

from .compare import comparison_panels, reference_numbers, scored_numbers
from .equal_time import extend_reference, render_for_seconds
from .figure import Figure, GalleryContext
from .lighting import VIEW
from .scenes import camera_rays

__all__ = ["GUIDING", "SCENE", "guided_vs_unguided"]

SCENE = "room"
"""A hazy room lit by the sun through a small opening (configs/scenes/room.yaml)."""
GUIDING = Guiding()
"""The guided render's options: directions and roulette/splitting, the defaults."""
FIRST_ROUND_SHARE = 0.85
"""The share of the equal time the first round is sized for, at the reference's rate."""


def guided_vs_unguided(context: GalleryContext) -> Figure:
    """Unguided and guided renders at equal time, their relMSE heat maps and the reference."""
    name = "guiding"
    size = context.size
    scene = context.preset(SCENE)
    depth = scene.description.render.max_depth
    rays = camera_rays(scene, size.guiding_resolution, VIEW)
    context.render(scene, rays, (name, "warm-up"), spp=1, max_depth=depth)
    reference = context.render(
        scene, rays, (name, "reference"), spp=size.guiding_reference_spp, max_depth=depth
    )
    per_spp = float(reference.stats["trace_seconds"]) / size.guiding_reference_spp
    reference, reference_spp = extend_reference(
        lambda spp: context.render(
            scene, rays, (name, "reference", "round 2"), spp=spp, max_depth=depth
        ),
        reference,
        size.guiding_reference_spp,
        size.guiding_seconds,
    )
    first_spp = max(2, int(FIRST_ROUND_SHARE * size.guiding_seconds / per_spp))
    renders, maps, rows = {}, {}, []
    for label, guiding in (("unguided", None), ("guided", GUIDING)):
        learned: list[int] = []

        def render(spp, index, label=label, guiding=guiding, learned=learned):
            key = (name, label, f"round {index}")
            result = context.render(scene, rays, key, spp=spp, max_depth=depth, guiding=guiding)
            if index >= 0 and "guiding" in result.stats:
                learned.append(result.stats["guiding"]["learned_cells"])
            return result

        # A guided render's rate is not the reference's: size its first round by a short pass.
        first = first_spp
        if guiding is not None:
            probe = render(max(2, first_spp // 8), -1)
            rate = float(probe.stats["trace_seconds"]) / max(2, first_spp // 8)
            first = max(2, int(FIRST_ROUND_SHARE * size.guiding_seconds / max(rate, 1e-9)))
        result, rounds = render_for_seconds(render, size.guiding_seconds, first_spp=first)
        row, maps[label] = scored_numbers(label, result, reference, rounds, max_depth=depth)
        if guiding is not None:
            row["learned_cells"] = learned[0]  # of the first (largest) round's cache
        renders[label] = result
        rows.append(row)
    rows[1]["gain_at_equal_time"] = rows[0]["relmse_x_seconds"] / max(
        rows[1]["relmse_x_seconds"], 1e-300
    )
    reference_row = reference_numbers(
        "reference (unguided)", reference, spp=reference_spp, max_depth=depth
    )
    panels = comparison_panels(
        {"unguided": "unguided", "guided": "guided"},
        renders,
        rows,
        maps,
        reference,
        reference_row,
        f"Reference: {reference_spp} spp unguided",
    )
    caption = (
        f"The `{SCENE}` preset, test view {VIEW}, {size.guiding_resolution}x"
        f"{size.guiding_resolution} pixels, up to {depth} vertices. Both renders get "
        f"{size.guiding_seconds:g} s of path tracing (the guided one's training rounds, "
        f"{GUIDING.training_fraction:.0%} of its paths, count against it and its training "
        "paths stay in the image). Guided: directions at medium vertices resampled from "
        f"{GUIDING.candidates} phase-function candidates by the learned incident radiance, "
        "and Russian roulette / splitting in a weight window around the pixel estimate. "
        f"relMSE = mean of (L - L_ref)^2 / (L_ref^2 + {RELATIVE_MSE_EPSILON:g}) against an "
        f"independent {reference_spp}-spp unguided reference, whose own variance "
        "is part of every measured figure. The gain is the ratio of relMSE x seconds."
    )
    settings = {
        "scene": SCENE,
        "scene_description": scene.resolved(),
        "view": VIEW,
        "resolution": size.guiding_resolution,
        "max_depth": depth,
        "seconds": size.guiding_seconds,
        "reference_spp": reference_spp,
        "guiding": {k: getattr(GUIDING, k) for k in GUIDING.__dataclass_fields__},
        "relmse_epsilon": RELATIVE_MSE_EPSILON,
    }
    return Figure(
        name,
        "Unguided vs. guided path tracing at equal time",
        caption,
        panels,
        [*rows, reference_row],
        settings,
        {**renders, "reference": reference},
    )
