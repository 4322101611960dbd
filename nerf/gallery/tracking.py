"""Delta vs. spectral vs. decomposition tracking at equal time on a chromatic heterogeneous
volume (Kutz et al. 2017), each scored by its relMSE against a high-spp reference.

Equal time: each tracker renders rounds until ``tracker_seconds`` of tracing are spent
(:func:`nerf.gallery.equal_time.render_for_seconds`). The table reports the seconds each
render took and relMSE x seconds (the inverse efficiency: lower is better, and fair even where
a budget was over- or undershot).
"""

from __future__ import annotations

from nerf.metrics import RELATIVE_MSE_EPSILON

from .compare import comparison_panels, reference_numbers, scored_numbers
from .equal_time import extend_reference, render_for_seconds
from .figure import Figure, GalleryContext
from .lighting import VIEW
from .scenes import camera_rays, chromatic_variant

__all__ = ["ALBEDO", "SIGMA_T_RGB_SCALE", "TRACKERS", "tracking_at_equal_time"]

BASE_SCENE = "cloud"
"""The preset whose fBm cloud is made chromatic (configs/scenes/cloud.yaml)."""
SIGMA_T_RGB_SCALE = (2.0, 1.0, 0.4)
"""Per-channel extinction multipliers: red light is stopped five times sooner than blue."""
ALBEDO = (0.95, 0.85, 0.7)
"""Per-channel single-scattering albedo of the chromatic cloud."""
MAX_DEPTH = 8
"""Scattering vertices per path: deep enough that multiple scattering (where the trackers
differ most) carries much of the light."""
TRACKERS = ("delta", "spectral", "decomposition")
FIRST_ROUND_SHARE = 0.85
"""The share of the equal time a tracker's first round is sized for, at the reference's rate
(the rest absorbs a slower tracker and the first round's latency, or holds further rounds)."""
REFERENCE_TRACKING = "spectral"
"""The reference's tracker (any unbiased one would do; its seed is its own): the one with the
least noise per second on this chromatic cloud, which carries all three channels on every path."""


def _expected_relmse(result, reference) -> float:
    """relMSE the two renders' standard errors predict if both are unbiased:
    ``mean((stderr_x^2 + stderr_r^2) / (r^2 + eps))``."""
    variance = result.rgb_error.square() + reference.rgb_error.square()
    return float((variance / (reference.rgb.square() + RELATIVE_MSE_EPSILON)).mean())


def tracking_at_equal_time(context: GalleryContext) -> Figure:
    """The three trackers at equal time, their relMSE heat maps and the reference."""
    name = "tracking"
    size = context.size
    scene = chromatic_variant(context.preset(BASE_SCENE), SIGMA_T_RGB_SCALE, ALBEDO)
    rays = camera_rays(scene, size.tracking_resolution, VIEW)
    # One untimed path per pixel first: the first render of a process pays for warm-up.
    context.render(scene, rays, (name, "warm-up"), spp=1, max_depth=MAX_DEPTH)
    reference = context.render(
        scene,
        rays,
        (name, "reference"),
        spp=size.reference_spp,
        max_depth=MAX_DEPTH,
        tracking=REFERENCE_TRACKING,
    )
    # The first round of each tracker: FIRST_ROUND_SHARE of the time at the reference's rate.
    per_spp = float(reference.stats["trace_seconds"]) / size.reference_spp
    first_spp = max(1, int(FIRST_ROUND_SHARE * size.tracker_seconds / per_spp))
    reference, reference_spp = extend_reference(
        lambda spp: context.render(
            scene, rays, (name, "reference", "round 2"), spp=spp, max_depth=MAX_DEPTH,
            tracking=REFERENCE_TRACKING,
        ),
        reference,
        size.reference_spp,
        size.tracker_seconds,
    )  # fmt: skip
    renders, maps, rows, round_log = {}, {}, [], {}
    for tracker in TRACKERS:

        def render(spp: int, index: int, tracker: str = tracker):
            key = (name, tracker, f"round {index}")
            return context.render(scene, rays, key, spp=spp, max_depth=MAX_DEPTH, tracking=tracker)

        result, rounds = render_for_seconds(render, size.tracker_seconds, first_spp=first_spp)
        row, maps[tracker] = scored_numbers(tracker, result, reference, rounds, max_depth=MAX_DEPTH)
        row["relmse_expected_from_stderr"] = _expected_relmse(result, reference)
        renders[tracker], round_log[tracker] = result, rounds
        rows.append(row)
    reference_row = reference_numbers(
        f"reference ({REFERENCE_TRACKING})", reference, spp=reference_spp, max_depth=MAX_DEPTH
    )
    panels = comparison_panels(
        {tracker: f"{tracker} tracking" for tracker in TRACKERS},
        renders,
        rows,
        maps,
        reference,
        reference_row,
        f"Reference: {reference_spp} spp {REFERENCE_TRACKING} tracking",
    )
    caption = (
        f"The `{BASE_SCENE}` preset's fBm cloud made chromatic (extinction x "
        f"{list(SIGMA_T_RGB_SCALE)} per RGB channel, albedo {list(ALBEDO)}), test view {VIEW}, "
        f"{size.tracking_resolution}x{size.tracking_resolution} pixels, up to {MAX_DEPTH} "
        f"scattering vertices. Each tracker has a budget of {size.tracker_seconds:g} s of path "
        f"tracing: a first round of {first_spp} spp (85 % of the budget at the reference's "
        "measured rate), then further rounds where the rest is sure to hold one, pooled into "
        "one image; the seconds each took are in the table. Delta and decomposition tracking "
        "follow one hero channel per path (weight 3), spectral tracking carries all three "
        f"channels. relMSE = mean over pixels and channels of (L - L_ref)^2 / (L_ref^2 + "
        f"{RELATIVE_MSE_EPSILON:g}) against an independent {reference_spp}-spp reference, "
        "whose own variance adds its own relMSE to every measured one; 'expected' is what the two "
        "renders' standard errors predict for unbiased estimators. The heat maps share one "
        "colour scale (the 99th percentile of the three)."
    )
    settings = {
        "scene": f"{BASE_SCENE} (chromatic variant)",
        "base_scene_description": scene.resolved(),
        "sigma_t_rgb_scale": list(SIGMA_T_RGB_SCALE),
        "albedo": list(ALBEDO),
        "view": VIEW,
        "resolution": size.tracking_resolution,
        "max_depth": MAX_DEPTH,
        "tracker_seconds": size.tracker_seconds,
        "first_round_spp": first_spp,
        "reference_spp": reference_spp,
        "reference_tracking": REFERENCE_TRACKING,
        "relmse_epsilon": RELATIVE_MSE_EPSILON,
        "rounds": round_log,
    }
    return Figure(
        name,
        "Delta vs. spectral vs. decomposition tracking at equal time",
        caption,
        panels,
        [*rows, reference_row],
        settings,
        {**renders, "reference": reference},
    )
