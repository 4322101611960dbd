"""Pinhole cameras, camera-to-world poses and ray generation.

Conventions (the ones of Blender and of the NeRF synthetic datasets):

* Camera space is OpenGL-style: +X right, +Y up, the camera looks down -Z.
* A pose is a camera-to-world matrix ``c2w`` of shape ``(4, 4)`` (or ``(3, 4)``); its columns are
  the camera's right, up and backward axes and its position, in world coordinates.
* Pixel ``(i, j)`` (column ``i``, row ``j``, row 0 at the top) covers ``[i, i+1] x [j, j+1]`` in
  image coordinates. By default rays pass through pixel *centres*, ``(i + 0.5, j + 0.5)``; the
  original NeRF code used the pixel corner ``(i, j)``, available as ``pixel_center=False``.
* Ray directions are unit vectors, so the ray parameter ``t`` is metric distance along the ray
  (not z-depth). ``z_depth = t * cos(angle to the optical axis)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from nerf.distortion import distort, undistort

__all__ = [
    "Intrinsics",
    "Rays",
    "hemisphere_poses",
    "look_at",
    "orbit_poses",
    "pixel_rays",
    "project_points",
    "ray_aabb_intersect",
    "rays_for_pixels",
    "spiral_poses",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, optionally with OpenCV lens distortion.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (image coordinates, origin at the top-left corner).
        width, height: image size in pixels.
        distortion: ``(k1, k2, p1, p2, k3)`` of the OpenCV model (:mod:`nerf.distortion`), or
            ``None`` for an ideal pinhole.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_camera_angle_x(
        cls, camera_angle_x: float, width: int, height: int, camera_angle_y: float | None = None
    ) -> Intrinsics:
        """Intrinsics from a horizontal field of view, as in Blender ``transforms.json``.

        ``fx = 0.5 W / tan(camera_angle_x / 2)``; square pixels (``fy = fx``) unless
        ``camera_angle_y`` is given. The principal point is the image centre.
        """
        if not 0.0 < camera_angle_x < math.pi:
            raise ValueError(f"camera_angle_x must be in (0, pi) radians, got {camera_angle_x}")
        fx = 0.5 * width / math.tan(0.5 * camera_angle_x)
        fy = fx if camera_angle_y is None else 0.5 * height / math.tan(0.5 * camera_angle_y)
        return cls(fx, fy, 0.5 * width, 0.5 * height, int(width), int(height))

    @property
    def camera_angle_x(self) -> float:
        """Horizontal field of view in radians."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (0.5 halves each side).

        Focal lengths and principal point scale with the image; the image size is rounded. The
        scale is applied per axis from the rounded size, so pixel edges stay aligned.
        """
        if factor <= 0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        width = max(1, round(self.width * factor))
        height = max(1, round(self.height * factor))
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.distortion
        )

    def camera_vector(self) -> list[float]:
        """``fx, fy, cx, cy`` and, with distortion, ``k1, k2, p1, p2, k3`` (see
        :func:`rays_for_pixels`)."""
        base = [self.fx, self.fy, self.cx, self.cy]
        return base if self.distortion is None else base + list(self.distortion)

    def matrix(self) -> torch.Tensor:
        """The 3x3 calibration matrix ``K`` (for a camera looking down +Z, OpenCV style)."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
            dtype=torch.float64,
        )


@dataclass
class Rays:
    """A batch of rays ``r(t) = origins + t * directions`` with unit ``directions``.

    Attributes:
        origins: ``(..., 3)`` world-space ray origins.
        directions: ``(..., 3)`` unit world-space directions; ``t`` is distance along the ray.
    """

    origins: torch.Tensor
    directions: torch.Tensor

    def __post_init__(self) -> None:
        if self.origins.shape != self.directions.shape or self.origins.shape[-1:] != (3,):
            raise ValueError(
                f"origins and directions must both be (..., 3), got {tuple(self.origins.shape)} "
                f"and {tuple(self.directions.shape)}"
            )

    @property
    def shape(self) -> torch.Size:
        return self.origins.shape[:-1]

    def __len__(self) -> int:
        return self.origins.shape[0]

    def __getitem__(self, index) -> Rays:
        return Rays(self.origins[index], self.directions[index])

    def reshape(self, *shape: int) -> Rays:
        return Rays(self.origins.reshape(*shape, 3), self.directions.reshape(*shape, 3))

    def to(self, *args, **kwargs) -> Rays:
        return Rays(self.origins.to(*args, **kwargs), self.directions.to(*args, **kwargs))

    def at(self, t: torch.Tensor) -> torch.Tensor:
        """Points at distances ``t`` of shape ``(..., n)``: returns ``(..., n, 3)``."""
        return self.origins[..., None, :] + t[..., :, None] * self.directions[..., None, :]


def _as_c2w(c2w: torch.Tensor) -> torch.Tensor:
    c2w = torch.as_tensor(c2w)
    if c2w.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"a pose must be (..., 4, 4) or (..., 3, 4), got {tuple(c2w.shape)}")
    return c2w[..., :3, :4]


def pixel_rays(
    intrinsics: Intrinsics,
    c2w: torch.Tensor,
    *,
    pixel_center: bool = True,
    offsets: torch.Tensor | None = None,
    dtype: torch.dtype = torch.float32,
) -> Rays:
    """Rays through every pixel of one camera.

    A pixel at image coordinates ``(u, v)`` maps to the camera-space direction
    ``((u - cx) / fx, -(v - cy) / fy, -1)`` (OpenGL: +Y up, looking down -Z), rotated to world
    space by ``c2w[:3, :3]`` and normalised.

    Args:
        intrinsics: the pinhole camera.
        c2w: ``(4, 4)`` or ``(3, 4)`` camera-to-world pose.
        pixel_center: ``True`` puts rays through pixel centres ``(i + 0.5, j + 0.5)``; ``False``
            uses the corner ``(i, j)`` like the original NeRF code.
        offsets: optional ``(..., H, W, 2)`` points inside each pixel, ``(du, dv)`` in
            ``[0, 1)`` (e.g. uniform jitter for area sampling); replaces ``pixel_center``.
            Leading axes give several sets of rays in one call (the passes of an area-sampled
            view), each the rays its own offsets would give alone.
        dtype: floating type of the result.

    Returns:
        Rays of shape ``(..., height, width)``: origins and unit directions ``(..., H, W, 3)``.
    """
    c2w = _as_c2w(c2w).to(torch.float64)
    if c2w.ndim != 2:
        raise ValueError(f"pixel_rays takes one pose, got shape {tuple(c2w.shape)}")
    offset = 0.5 if pixel_center else 0.0
    u = torch.arange(intrinsics.width, dtype=torch.float64) + offset
    v = torch.arange(intrinsics.height, dtype=torch.float64) + offset
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # (H, W)
    if offsets is not None:
        if offsets.shape[-3:] != (intrinsics.height, intrinsics.width, 2):
            raise ValueError(
                f"offsets must be (..., H, W, 2) with (H, W) = ({intrinsics.height}, "
                f"{intrinsics.width}), got {tuple(offsets.shape)}"
            )
        uu = uu - offset + offsets[..., 0].to(torch.float64)
        vv = vv - offset + offsets[..., 1].to(torch.float64)
    x = (uu - intrinsics.cx) / intrinsics.fx
    y = (vv - intrinsics.cy) / intrinsics.fy  # OpenCV's normalised coordinates (+y down)
    if intrinsics.distortion is not None:
        x, y = undistort(x, y, torch.tensor(intrinsics.distortion, dtype=torch.float64))
    dirs_cam = torch.stack([x, -y, -torch.ones_like(uu)], dim=-1)  # (H, W, 3)
    dirs = dirs_cam @ c2w[:3, :3].T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w[:3, 3].expand_as(dirs)
    return Rays(origins.to(dtype).contiguous(), dirs.to(dtype).contiguous())


def project_points(
    points: torch.Tensor, intrinsics: Intrinsics, c2w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        points: ``(..., 3)`` world-space points.
        intrinsics: the pinhole camera.
        c2w: ``(4, 4)`` or ``(3, 4)`` camera-to-world pose.

    Returns:
        ``(uv, z)``: image coordinates ``(..., 2)`` in pixels (pixel centres at ``+0.5``) and the
        depth ``(...)`` in front of the camera (positive for visible points).
    """
    c2w = _as_c2w(c2w).to(points.dtype)
    rotation, position = c2w[:3, :3], c2w[:3, 3]
    p_cam = (points - position) @ rotation  # R^T (p - o), (..., 3)
    z = -p_cam[..., 2]
    if intrinsics.distortion is None:
        u = intrinsics.fx * p_cam[..., 0] / z + intrinsics.cx
        v = -intrinsics.fy * p_cam[..., 1] / z + intrinsics.cy
    else:
        x, y = p_cam[..., 0] / z, -p_cam[..., 1] / z  # OpenCV's normalised coordinates
        x, y = distort(x, y, torch.tensor(intrinsics.distortion, dtype=points.dtype))
        u, v = intrinsics.fx * x + intrinsics.cx, intrinsics.fy * y + intrinsics.cy
    return torch.stack([u, v], dim=-1), z


def look_at(
    eye: torch.Tensor | tuple[float, float, float],
    target: torch.Tensor | tuple[float, float, float] = (0.0, 0.0, 0.0),
    up: torch.Tensor | tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> torch.Tensor:
    """Camera-to-world pose of a camera at ``eye`` looking at ``target`` (Blender convention).

    The camera's -Z axis points at the target, +X is ``forward x up`` (to the right) and +Y
    completes a right-handed frame. ``up`` defaults to world +Z as in Blender scenes.

    Returns:
        ``(4, 4)`` float64 camera-to-world matrix.
    """
    eye = torch.as_tensor(eye, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    up = torch.as_tensor(up, dtype=torch.float64)
    forward = target - eye
    if forward.norm() == 0:
        raise ValueError("look_at: eye and target coincide")
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, up)
    if right.norm() < 1e-9:
        # Looking straight along `up`: pick any perpendicular right vector.
        alt = torch.tensor([0.0, 1.0, 0.0] if abs(forward[1]) < 0.9 else [1.0, 0.0, 0.0])
        right = torch.linalg.cross(forward, alt.to(torch.float64))
    right = right / right.norm()
    cam_up = torch.linalg.cross(right, forward)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -forward, eye
    return c2w


def _spherical(radius: float, azimuth: torch.Tensor, elevation: torch.Tensor) -> torch.Tensor:
    return radius * torch.stack(
        [
            torch.cos(elevation) * torch.cos(azimuth),
            torch.cos(elevation) * torch.sin(azimuth),
            torch.sin(elevation),
        ],
        dim=-1,
    )


def orbit_poses(
    n_views: int,
    radius: float = 4.0,
    elevation_deg: float = 30.0,
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> torch.Tensor:
    """``n_views`` cameras evenly spaced in azimuth on a circle, all looking at ``target``.

    Returns:
        ``(n_views, 4, 4)`` camera-to-world poses (float64).
    """
    azimuth = torch.arange(n_views, dtype=torch.float64) * (2 * math.pi / n_views)
    elevation = torch.full_like(azimuth, math.radians(elevation_deg))
    eyes = _spherical(radius, azimuth, elevation) + torch.tensor(target, dtype=torch.float64)
    return torch.stack([look_at(e, target) for e in eyes])


def spiral_poses(
    n_views: int,
    radius: float = 4.0,
    elevation_range_deg: tuple[float, float] = (15.0, 60.0),
    n_turns: float = 2.0,
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> torch.Tensor:
    """Cameras on a spiral over the upper hemisphere (the test path of Blender-style datasets).

    Azimuth sweeps ``n_turns`` full turns while the elevation goes from the first to the second
    value of ``elevation_range_deg`` and back, so the path starts and ends at the same height.

    Returns:
        ``(n_views, 4, 4)`` camera-to-world poses (float64).
    """
    s = torch.arange(n_views, dtype=torch.float64) / max(n_views, 1)
    azimuth = 2 * math.pi * n_turns * s
    lo, hi = (math.radians(a) for a in elevation_range_deg)
    elevation = lo + (hi - lo) * 0.5 * (1 - torch.cos(2 * math.pi * s))
    eyes = _spherical(radius, azimuth, elevation) + torch.tensor(target, dtype=torch.float64)
    return torch.stack([look_at(e, target) for e in eyes])


def hemisphere_poses(
    n_views: int,
    radius: float = 4.0,
    generator: torch.Generator | None = None,
    min_elevation_deg: float = 0.0,
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> torch.Tensor:
    """Cameras spread over the upper hemisphere (``z > 0``), looking at ``target``.

    With a generator, directions are uniform in solid angle above ``min_elevation_deg``; without
    one, a deterministic Fibonacci spiral gives a near-uniform spread.

    Returns:
        ``(n_views, 4, 4)`` camera-to-world poses (float64).
    """
    z_min = math.sin(math.radians(min_elevation_deg))
    if generator is None:
        k = torch.arange(n_views, dtype=torch.float64) + 0.5
        z = 1 - (1 - z_min) * k / n_views
        azimuth = k * math.pi * (3 - math.sqrt(5))
    else:
        u = torch.rand(n_views, 2, generator=generator, dtype=torch.float64)
        z = z_min + (1 - z_min) * u[:, 0]
        azimuth = 2 * math.pi * u[:, 1]
    elevation = torch.asin(z.clamp(-1, 1))
    eyes = _spherical(radius, azimuth, elevation) + torch.tensor(target, dtype=torch.float64)
    return torch.stack([look_at(e, target) for e in eyes])


def ray_aabb_intersect(
    rays: Rays, aabb_min: torch.Tensor, aabb_max: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test of rays against an axis-aligned box.

    Args:
        rays: rays of shape ``(...)``.
        aabb_min, aabb_max: ``(3,)`` box corners.

    Returns:
        ``(t_near, t_far, hit)`` each of shape ``(...)``: the entry and exit distances (``t_near``
        clamped at 0, so rays starting inside the box enter at 0) and whether the ray meets the
        box in front of its origin.
    """
    lo = torch.as_tensor(aabb_min, dtype=rays.origins.dtype)
    hi = torch.as_tensor(aabb_max, dtype=rays.origins.dtype)
    d = rays.directions
    # Avoid 0 division while keeping the sign, so axis-parallel rays get +-inf slabs.
    inv_d = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12).copysign(d), d)
    t0 = (lo - rays.origins) * inv_d
    t1 = (hi - rays.origins) * inv_d
    t_near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    return t_near, t_far, t_far > t_near


def rays_for_pixels(
    c2w: torch.Tensor,
    cameras: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    offsets: torch.Tensor | None = None,
) -> Rays:
    """Rays through pixel centres ``(cols + 0.5, rows + 0.5)`` of per-ray cameras (or through
    ``(cols, rows) + offsets``).

    The same mapping as :func:`nerf.cameras.pixel_rays`, vectorised over individual pixels of
    different images: direction ``R ((u - cx) / fx, -(v - cy) / fy, -1)``, normalised.

    Args:
        c2w: ``(n_rays, 4, 4)`` (or ``(n_rays, 3, 4)``) camera-to-world poses.
        cameras: ``(n_rays, 4)`` ``fx, fy, cx, cy``, or ``(n_rays, 9)`` with the distortion
            ``k1, k2, p1, p2, k3`` after them (:meth:`Intrinsics.camera_vector`).
        rows, cols: ``(n_rays,)`` integer pixel indices.
        offsets: optional ``(n_rays, 2)`` positions inside the pixels, ``(du, dv)`` in
            ``[0, 1)`` (default: the centre, 0.5).

    Returns:
        ``(n_rays,)`` rays in the dtype of ``c2w``.
    """
    if offsets is None:
        u = cols.to(c2w.dtype) + 0.5
        v = rows.to(c2w.dtype) + 0.5
    else:
        u = cols.to(c2w.dtype) + offsets[:, 0].to(c2w.dtype)
        v = rows.to(c2w.dtype) + offsets[:, 1].to(c2w.dtype)
    cameras = cameras.to(c2w.dtype)
    fx, fy, cx, cy = cameras[:, :4].unbind(-1)
    x, y = (u - cx) / fx, (v - cy) / fy
    if cameras.shape[-1] not in (4, 9):
        raise ValueError(f"cameras must be (n_rays, 4) or (n_rays, 9), got {tuple(cameras.shape)}")
    if cameras.shape[-1] == 9:  # with k1, k2, p1, p2, k3
        x, y = undistort(x.double(), y.double(), cameras[:, 4:].double())
        x, y = x.to(c2w.dtype), y.to(c2w.dtype)
    dirs_cam = torch.stack([x, -y, -torch.ones_like(u)], dim=-1)
    dirs = torch.einsum("nij,nj->ni", c2w[:, :3, :3], dirs_cam)  # (n_rays, 3)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    return Rays(c2w[:, :3, 3].contiguous(), dirs)
