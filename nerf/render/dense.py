"""The discrete volume renderer: emission-absorption quadrature as pure functions over tensors.

Along a ray ``r(t) = o + t d`` through a medium of density ``sigma`` (1/length) and emitted colour
``c``, the radiance reaching the camera is

    C = int_near^far T(t) sigma(t) c(t) dt + T(far) C_bg,     T(t) = exp(-int_near^t sigma(s) ds).

With intervals ``[t_i, t_{i+1}]`` of length ``delta_i`` over which sigma and c are constant, the
integral is exact as the quadrature

    alpha_i = 1 - exp(-sigma_i delta_i),   T_i = exp(-sum_{j<i} sigma_j delta_j),
    w_i = T_i alpha_i,                       C = sum_i w_i c_i + T_n C_bg.

Transmittance is computed in log space, as the exponential of an exclusive cumulative sum of
optical depths: stable for ``sigma`` from 0 to 1e6 and any interval length, with finite gradients.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from nerf.cameras import Rays, ray_aabb_intersect
from nerf.render.sampling import hierarchical_samples, interval_midpoints, stratified_samples
from nerf.render.shards import uniform

__all__ = [
    "BACKGROUNDS",
    "FieldFn",
    "RenderOptions",
    "RenderOutput",
    "accumulate_along_rays",
    "alpha_from_density",
    "background_color",
    "composite_background",
    "optical_depth",
    "render_from_samples",
    "render_rays",
    "render_rays_chunked",
    "transmittance_from_density",
    "weights_from_alpha",
    "weights_from_density",
]

FieldFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""A radiance field: ``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``."""


def optical_depth(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Optical depth ``tau_i = sigma_i * delta_i`` of each interval, ``(..., n_samples)``.

    Interval lengths are clamped at zero so that a degenerate (repeated) edge adds nothing.
    """
    if sigma.shape != deltas.shape:
        raise ValueError(f"sigma {tuple(sigma.shape)} and deltas {tuple(deltas.shape)} differ")
    return sigma.clamp_min(0.0) * deltas.clamp_min(0.0)


def alpha_from_density(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Opacity of each interval, ``alpha_i = 1 - exp(-sigma_i delta_i)`` in ``[0, 1]``.

    Args:
        sigma: ``(..., n_samples)`` density (1/length), non-negative.
        deltas: ``(..., n_samples)`` interval lengths.

    Returns:
        ``(..., n_samples)`` alpha, computed as ``-expm1(-tau)`` to keep precision for small tau.
    """
    return -torch.expm1(-optical_depth(sigma, deltas))


def transmittance_from_density(
    sigma: torch.Tensor, deltas: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Transmittance up to each interval and through the whole ray.

    ``T_i = exp(-sum_{j<i} sigma_j delta_j)`` (an exclusive cumulative sum of optical depths).

    Args:
        sigma, deltas: ``(..., n_samples)``.

    Returns:
        ``(transmittance, final_transmittance)``: ``(..., n_samples)`` with ``T_0 = 1`` and
        ``(...,)`` equal to ``exp(-sum_j sigma_j delta_j)``.
    """
    tau = optical_depth(sigma, deltas)
    cumulative = torch.cumsum(tau, dim=-1)  # (..., n_samples), inclusive
    exclusive = torch.cat([torch.zeros_like(cumulative[..., :1]), cumulative[..., :-1]], dim=-1)
    return torch.exp(-exclusive), torch.exp(-cumulative[..., -1])


def weights_from_density(
    sigma: torch.Tensor, deltas: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rendering weights ``w_i = T_i alpha_i`` from density.

    Args:
        sigma: ``(..., n_samples)`` density.
        deltas: ``(..., n_samples)`` interval lengths.

    Returns:
        ``(weights, transmittance, alpha)``, each ``(..., n_samples)``. ``sum_i w_i`` equals
        ``1 - exp(-sum_i sigma_i delta_i)`` exactly (a telescoping sum).
    """
    transmittance, _ = transmittance_from_density(sigma, deltas)
    alpha = alpha_from_density(sigma, deltas)
    return transmittance * alpha, transmittance, alpha


def weights_from_alpha(alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rendering weights from opacities, ``w_i = alpha_i prod_{j<i} (1 - alpha_j)``.

    Prefer :func:`weights_from_density`; this form is for fields that predict alpha directly.
    The product is taken in log space, ``log(1 - alpha)`` via ``log1p``.

    Args:
        alpha: ``(..., n_samples)`` opacities in ``[0, 1]``.

    Returns:
        ``(weights, transmittance)``, each ``(..., n_samples)``.
    """
    log_survival = torch.log1p(-alpha.clamp(0.0, 1.0 - 1e-7))
    cumulative = torch.cumsum(log_survival, dim=-1)
    exclusive = torch.cat([torch.zeros_like(cumulative[..., :1]), cumulative[..., :-1]], dim=-1)
    transmittance = torch.exp(exclusive)
    return transmittance * alpha, transmittance


def accumulate_along_rays(
    weights: torch.Tensor, values: torch.Tensor | None = None
) -> torch.Tensor:
    """Weighted sum along rays, ``sum_i w_i v_i``.

    Args:
        weights: ``(..., n_samples)``.
        values: ``(..., n_samples, C)`` or ``(..., n_samples)``; ``None`` sums the weights
            (the accumulated opacity).

    Returns:
        ``(..., C)``, ``(...)`` respectively.
    """
    if values is None:
        return weights.sum(dim=-1)
    if values.shape == weights.shape:
        return (weights * values).sum(dim=-1)
    if values.shape[:-1] != weights.shape:
        raise ValueError(
            f"values {tuple(values.shape)} do not match weights {tuple(weights.shape)}"
        )
    return (weights[..., None] * values).sum(dim=-2)


def background_color(
    background: str | Sequence[float] | torch.Tensor,
    n_rays: int,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Background radiance per ray, ``(n_rays, 3)``.

    Args:
        background: ``"white"``, ``"black"``, ``"random"`` (uniform per ray and channel, the
            training trick that keeps density from explaining the background), an RGB triple, or
            a tensor of shape ``(3,)`` or ``(n_rays, 3)``.
        generator: randomness for ``"random"``.
    """
    if isinstance(background, str):
        if background == "white":
            return torch.ones(n_rays, 3, dtype=dtype, device=device)
        if background == "black":
            return torch.zeros(n_rays, 3, dtype=dtype, device=device)
        if background == "random":
            return uniform(generator, n_rays, 3, dtype=dtype, device=device)
        raise ValueError(
            f"unknown background {background!r}; use 'white', 'black', 'random' or an RGB triple"
        )
    color = torch.as_tensor(background, dtype=dtype, device=device)
    if color.shape == (3,):
        return color.expand(n_rays, 3)
    if color.shape == (n_rays, 3):
        return color
    raise ValueError(f"background must be (3,) or ({n_rays}, 3), got {tuple(color.shape)}")


def composite_background(
    rgb: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor
) -> torch.Tensor:
    """``rgb + (1 - opacity) * background``: the light from behind the volume, attenuated.

    Args:
        rgb: ``(..., 3)`` accumulated (premultiplied) colour.
        opacity: ``(...)`` accumulated opacity ``1 - T_final``.
        background: ``(..., 3)`` or ``(3,)``.
    """
    return rgb + (1.0 - opacity)[..., None] * background


BACKGROUNDS = ("white", "black", "random")
"""The named backgrounds of :func:`background_color` (or an RGB triple)."""


@dataclass
class RenderOptions:
    """How rays are sampled and composited (the ``render`` section of a training config)."""

    n_coarse: int = 64
    """Stratified samples per ray for the coarse pass."""
    n_fine: int = 128
    """Importance samples per ray added for the fine pass (0: no hierarchical sampling)."""
    near: float = 2.0
    """Start of every ray (distance along the unit direction)."""
    far: float = 6.0
    """End of every ray."""
    scene_aabb: list[float] | None = None
    """Optional box ``[xmin, ymin, zmin, xmax, ymax, zmax]``: rays are clipped to it."""
    spacing: str = "linear"
    """``linear`` (even in depth) or ``disparity`` (even in inverse depth)."""
    perturb: bool = True
    """Stratified jitter during training (evaluation always uses midpoints)."""
    padding: float = 0.01
    """Uniform weight mixed into the coarse weights before inverse-CDF resampling."""
    background: str | list[float] = "white"
    """Background for rendering: white, black, random (training only) or an RGB triple."""

    def __post_init__(self) -> None:
        if self.n_coarse < 1 or self.n_fine < 0:
            raise ValueError(
                f"need n_coarse >= 1 and n_fine >= 0, got {self.n_coarse}, {self.n_fine}"
            )
        if not 0 <= self.near < self.far:
            raise ValueError(f"need 0 <= near < far, got near={self.near}, far={self.far}")
        if self.scene_aabb is not None:
            if len(self.scene_aabb) != 6:
                raise ValueError(f"scene_aabb needs 6 numbers, got {self.scene_aabb}")
            box = self.scene_aabb
            if not all(lo < hi for lo, hi in zip(box[:3], box[3:], strict=True)):
                raise ValueError(f"scene_aabb needs min < max on every axis, got {box}")
        if self.spacing not in ("linear", "disparity"):
            raise ValueError(f"spacing must be linear or disparity, got {self.spacing!r}")
        if self.spacing == "disparity" and not self.near > 0:
            raise ValueError("spacing: disparity (even in 1 / depth) needs near > 0")
        if not 0 <= self.padding < 1:
            raise ValueError(f"padding must be in [0, 1), got {self.padding}")
        if isinstance(self.background, str):
            if self.background not in BACKGROUNDS:
                raise ValueError(
                    f"background must be {', '.join(BACKGROUNDS)} or an RGB triple, "
                    f"got {self.background!r}"
                )
        elif len(self.background) != 3 or not all(c >= 0 for c in self.background):
            raise ValueError(f"background must be an RGB triple >= 0, got {self.background}")


@dataclass
class RenderOutput:
    """What one pass of the renderer returns for ``n_rays`` rays.

    Attributes:
        rgb: ``(n_rays, 3)`` colour composited over the background.
        depth: ``(n_rays,)`` expected termination distance ``sum w_i t_i / sum w_i`` (distance
            along the ray; ``far`` where the ray is empty).
        opacity: ``(n_rays,)`` accumulated opacity ``sum_i w_i = 1 - T_final``.
        weights: ``(n_rays, n_samples)`` rendering weights.
        t_edges: ``(n_rays, n_samples + 1)`` interval edges used.
        background: ``(n_rays, 3)`` background radiance composited behind the volume.
        coarse: the coarse pass, when a fine pass was run.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: torch.Tensor
    t_edges: torch.Tensor
    background: torch.Tensor
    coarse: RenderOutput | None = field(default=None, repr=False)


def render_from_samples(
    field_fn: FieldFn,
    rays: Rays,
    t_edges: torch.Tensor,
    background: torch.Tensor,
) -> RenderOutput:
    """Evaluate a field at interval midpoints and composite.

    Args:
        field_fn: ``(positions (N, 3), directions (N, 3)) -> (rgb (N, 3), sigma (N,))``.
        rays: ``(n_rays,)`` rays.
        t_edges: ``(n_rays, n_samples + 1)`` sorted edges.
        background: ``(n_rays, 3)``.
    """
    n_rays, n_samples = t_edges.shape[0], t_edges.shape[1] - 1
    t_mid = interval_midpoints(t_edges)  # (n_rays, n_samples)
    deltas = t_edges[:, 1:] - t_edges[:, :-1]
    positions = rays.at(t_mid).reshape(-1, 3)  # (n_rays * n_samples, 3)
    directions = rays.directions[:, None, :].expand(n_rays, n_samples, 3).reshape(-1, 3)
    rgb, sigma = field_fn(positions, directions)
    rgb = rgb.float().reshape(n_rays, n_samples, 3)
    sigma = sigma.float().reshape(n_rays, n_samples)
    weights, _, _ = weights_from_density(sigma, deltas)
    opacity = accumulate_along_rays(weights)
    color = composite_background(accumulate_along_rays(weights, rgb), opacity, background)
    depth_sum = accumulate_along_rays(weights, t_mid)
    depth = torch.where(
        opacity > 1e-6, depth_sum / opacity.clamp_min(1e-6), t_edges[:, -1].to(depth_sum.dtype)
    )
    return RenderOutput(color, depth, opacity, weights, t_edges, background)


def _ray_bounds(rays: Rays, options: RenderOptions) -> tuple[torch.Tensor, torch.Tensor]:
    n_rays = len(rays)
    near = torch.full((n_rays,), options.near, dtype=rays.origins.dtype)
    far = torch.full((n_rays,), options.far, dtype=rays.origins.dtype)
    if options.scene_aabb is not None:
        box = torch.tensor(options.scene_aabb, dtype=rays.origins.dtype)
        t_in, t_out, hit = ray_aabb_intersect(rays, box[:3], box[3:])
        near = torch.where(hit, torch.maximum(near, t_in), near)
        far = torch.where(hit, torch.minimum(far, t_out), near + 1e-4)
        far = torch.maximum(far, near + 1e-4)  # empty rays get one tiny interval
    return near, far


def render_rays(
    field_fn: FieldFn,
    rays: Rays,
    options: RenderOptions,
    *,
    fine_field_fn: FieldFn | None = None,
    generator: torch.Generator | None = None,
    background: torch.Tensor | None = None,
) -> RenderOutput:
    """Render rays with NeRF's coarse-to-fine scheme.

    The coarse pass evaluates ``field_fn`` on ``n_coarse`` stratified intervals; when
    ``n_fine > 0`` the fine pass evaluates ``fine_field_fn`` (or ``field_fn``) on the union of the
    coarse edges and ``n_fine`` edges drawn from the coarse weights by inverse-CDF sampling.

    Args:
        field_fn: coarse field, ``(positions, directions) -> (rgb, sigma)``.
        rays: ``(n_rays,)`` rays with unit directions.
        options: sampling and compositing options.
        fine_field_fn: field for the fine pass (defaults to ``field_fn``).
        generator: randomness for the jitter, the importance samples and a random background;
            ``None`` renders deterministically (as in evaluation).
        background: ``(n_rays, 3)`` or ``(3,)`` background overriding ``options.background``.

    Returns:
        The fine pass (or the coarse pass when ``n_fine == 0``) with ``.coarse`` set.
    """
    if rays.origins.ndim != 2:
        raise ValueError(
            f"render_rays takes flat rays (n_rays, 3), got {tuple(rays.origins.shape)}"
        )
    n_rays = len(rays)
    dtype = rays.origins.dtype
    bg = background_color(
        options.background if background is None else background,
        n_rays,
        generator=generator,
        dtype=dtype,
    )
    near, far = _ray_bounds(rays, options)
    jitter = generator if options.perturb else None
    t_coarse = stratified_samples(
        near, far, options.n_coarse, spacing=options.spacing, generator=jitter, dtype=dtype
    )
    coarse = render_from_samples(field_fn, rays, t_coarse, bg)
    if options.n_fine == 0:
        return coarse
    t_fine = hierarchical_samples(
        t_coarse, coarse.weights, options.n_fine, generator=jitter, padding=options.padding
    )
    fine = render_from_samples(fine_field_fn or field_fn, rays, t_fine, bg)
    fine.coarse = coarse
    return fine


def render_rays_chunked(
    render_fn: Callable[[Rays], RenderOutput], rays: Rays, chunk: int = 4096
) -> dict[str, torch.Tensor]:
    """Render many rays in chunks without keeping per-sample tensors.

    Args:
        render_fn: maps ``(n,)`` rays to a :class:`RenderOutput`.
        rays: rays of any shape ``(...)``.
        chunk: rays per call.

    Returns:
        ``{"rgb": (..., 3), "depth": (...), "opacity": (...)}``.
    """
    shape = rays.shape
    flat = rays.reshape(-1)
    parts: dict[str, list[torch.Tensor]] = {"rgb": [], "depth": [], "opacity": []}
    for start in range(0, len(flat), chunk):
        out = render_fn(flat[start : start + chunk])
        parts["rgb"].append(out.rgb.detach())
        parts["depth"].append(out.depth.detach())
        parts["opacity"].append(out.opacity.detach())
    return {
        "rgb": torch.cat(parts["rgb"]).reshape(*shape, 3),
        "depth": torch.cat(parts["depth"]).reshape(shape),
        "opacity": torch.cat(parts["opacity"]).reshape(shape),
    }
