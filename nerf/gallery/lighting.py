"""The lecture's two "Results" slides: direct illumination beside path tracing (16 samples) on a
surface scene, and path tracing (50 samples) with volume rendering on media and surfaces."""

from __future__ import annotations

from typing import Any

from nerf import reference as ref
from nerf.metrics import RELATIVE_MSE_EPSILON

from .display import heat_map, luminance, shared_maximum, tonemap
from .figure import Figure, GalleryContext, Panel
from .scenes import camera_rays

__all__ = ["direct_vs_path", "media_and_surfaces", "render_numbers"]

SURFACE_SCENE = "glossy"
"""Glossy objects under a point light, an emissive panel and a dim sky (configs/scenes)."""
MEDIA_SCENE = "cloud"
"""A scattering fBm cloud around an opaque sphere, under a sun and a sky (configs/scenes)."""
VIEW = 0
"""The test view (of the preset's spiral) both figures look through."""
SURFACE_SPP = 16
"""The lecture's "Path tracing (16 times)"."""
MEDIA_SPP = 50
"""The lecture's "Path tracing (50 times) + volume rendering"."""


def render_numbers(label: str, result: ref.RenderResult, **settings: Any) -> dict[str, Any]:
    """One table row: the render's settings, its tracing seconds and paths per second, and its
    image-mean radiance with that mean's standard error."""
    n = result.rgb.numel()
    return {
        "render": label,
        **settings,
        "seconds": round(float(result.stats["trace_seconds"]), 3),
        "paths_per_second": round(float(result.stats["paths_per_second"])),
        "mean_radiance": float(result.rgb.mean()),
        "mean_radiance_stderr": float(result.rgb_error.square().sum().sqrt() / n),
    }


def direct_vs_path(context: GalleryContext) -> Figure:
    """Direct illumination (``max_depth=1``) beside path tracing at 16 spp, and the indirect
    light that separates them."""
    name = "direct-vs-path"
    scene = context.preset(SURFACE_SCENE)
    resolution = context.size.surface_resolution
    rays = camera_rays(scene, resolution, VIEW)
    preset = scene.description.render
    depth, tracking = preset.max_depth, preset.tracking
    direct = context.render(
        scene, rays, (name, "direct"), spp=SURFACE_SPP, max_depth=1, tracking=tracking
    )
    path = context.render(
        scene, rays, (name, "path"), spp=SURFACE_SPP, max_depth=depth, tracking=tracking
    )
    indirect = luminance(path.rgb - direct.rgb).clamp_min(0.0)  # (H, W)
    top = shared_maximum([indirect])
    rows = [
        render_numbers("direct illumination", direct, spp=SURFACE_SPP, max_depth=1),
        render_numbers("path tracing", path, spp=SURFACE_SPP, max_depth=depth),
    ]
    panels = [
        Panel("direct", f"Direct illumination, {SURFACE_SPP} spp", tonemap(direct.rgb), rows[0]),
        Panel(
            "path",
            f"Path tracing ({SURFACE_SPP} times), up to {depth} vertices",
            tonemap(path.rgb),
            rows[1],
        ),
        Panel(
            "indirect",
            f"Indirect light: luminance of path minus direct (black 0, yellow {top:.3g})",
            heat_map(indirect, top),
            {"vmax": top},
        ),
    ]
    caption = (
        f"The `{SURFACE_SCENE}` preset, test view {VIEW}, {resolution}x{resolution} pixels, "
        f"{SURFACE_SPP} paths through each pixel's centre. Direct illumination is "
        "`path_trace(max_depth=1)`: one scattering vertex with next-event estimation of the "
        "point light, the emissive panel and the sky, and its MIS-weighted continuation. Path "
        f"tracing follows up to {depth} vertices (the preset's `max_depth`) with Russian "
        "roulette. The right panel is what those bounces add: light between the floor and the "
        "objects, and their reflections in one another (a difference of two independent "
        "renders, clipped at 0, so it carries both renders' noise)."
    )
    settings = {
        "scene": SURFACE_SCENE,
        "scene_description": scene.resolved(),
        "view": VIEW,
        "resolution": resolution,
        "spp": SURFACE_SPP,
        "max_depth": {"direct": 1, "path": depth},
        "tracking": tracking,
    }
    return Figure(
        name,
        "Direct illumination vs. path tracing (16 samples)",
        caption,
        panels,
        rows,
        settings,
        {"direct": direct, "path": path},
    )


def media_and_surfaces(context: GalleryContext) -> Figure:
    """Path tracing at 50 spp of a scattering volume around a surface, with the per-pixel
    relative error its own Monte Carlo variance implies."""
    name = "media-and-surfaces"
    scene = context.preset(MEDIA_SCENE)
    resolution = context.size.media_resolution
    rays = camera_rays(scene, resolution, VIEW)
    preset = scene.description.render
    depth, tracking = preset.max_depth, preset.tracking
    image = context.render(
        scene, rays, (name, "path"), spp=MEDIA_SPP, max_depth=depth, tracking=tracking
    )
    # The image's own relMSE: the variance of its mean relative to its squared radiance.
    own = image.rgb_error.square() / (image.rgb.square() + RELATIVE_MSE_EPSILON)  # (H, W, 3)
    relative_error = own.mean(-1).sqrt()  # (H, W)
    top = shared_maximum([relative_error])
    row = render_numbers("path tracing + volume rendering", image, spp=MEDIA_SPP, max_depth=depth)
    row["relmse_own_variance"] = float(own.mean())
    panels = [
        Panel(
            "path", f"Path tracing ({MEDIA_SPP} times) + volume rendering", tonemap(image.rgb), row
        ),
        Panel(
            "relative-error",
            f"Its relative standard error per pixel (black 0, yellow {top:.2g})",
            heat_map(relative_error, top),
            {"vmax": top},
        ),
    ]
    caption = (
        f"The `{MEDIA_SCENE}` preset, test view {VIEW}, {resolution}x{resolution} pixels, "
        f"{MEDIA_SPP} paths per pixel centre, up to {depth} scattering vertices "
        f"({tracking} tracking through the baked density grid, Henyey-Greenstein scattering, "
        "next-event estimation of the sun and the sky at every vertex in the medium and on the "
        "sphere). The right panel is the error the render's own variance implies, "
        "sqrt(mean over channels of stderr^2 / (L^2 + 0.01)): the noise left at 50 samples."
    )
    settings = {
        "scene": MEDIA_SCENE,
        "scene_description": scene.resolved(),
        "view": VIEW,
        "resolution": resolution,
        "spp": MEDIA_SPP,
        "max_depth": depth,
        "tracking": tracking,
        "volume_nodes": scene.description.volumes[0].resolution,
    }
    return Figure(
        name,
        "Path tracing (50 samples) with volume rendering",
        caption,
        panels,
        [row],
        settings,
        {"path": image},
    )
