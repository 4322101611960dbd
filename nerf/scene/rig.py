"""Blender-synthetic style camera rigs: hemisphere training/validation views, a spiral test path.

The NeRF synthetic datasets place an object inside ``[-1.5, 1.5]^3`` and photograph it with an
800x800 camera (``camera_angle_x = 0.6911``, Blender's 50 mm lens on a 36 mm sensor) from random
directions on the upper hemisphere at radius ~4, with a circular/spiral path for the test split.
This module reproduces that layout at a configurable resolution and view count.

Near and far planes come from the geometry: every point of the scene box lies between
``radius - half_diagonal`` and ``radius + half_diagonal`` of a camera on a sphere of ``radius``
around the box centre (triangle inequality), so ``[near, far]`` holds the whole box from every view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from nerf.cameras import Intrinsics, hemisphere_poses, spiral_poses

from .procedural import derive_seed

__all__ = ["BLENDER_CAMERA_ANGLE_X", "Rig", "RigConfig", "SplitViews", "ViewCounts", "make_rig"]

BLENDER_CAMERA_ANGLE_X = 0.6911112070083618
"""Horizontal field of view (radians) of the NeRF synthetic scenes: ``2 atan(18 / 50)``."""

SPLITS = ("train", "val", "test")


@dataclass(kw_only=True)
class ViewCounts:
    """Number of views per split."""

    train: int = 100
    """Training views, random on the upper hemisphere."""
    val: int = 10
    """Validation views, random on the upper hemisphere (a separate random stream)."""
    test: int = 20
    """Test views, on a spiral over the hemisphere."""

    def __post_init__(self) -> None:
        if self.train < 1:
            raise ValueError(
                f"train must be >= 1 (a dataset needs training views), got {self.train}"
            )
        for name in ("val", "test"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(kw_only=True)
class RigConfig:
    """The camera rig of a procedural dataset."""

    resolution: int | tuple[int, int] = 100
    """Image size in pixels: one number for square images, or ``[width, height]``."""
    camera_angle_x: float = BLENDER_CAMERA_ANGLE_X
    """Horizontal field of view in radians."""
    radius: float = 4.0
    """Distance of every camera from ``target``."""
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The point all cameras look at."""
    min_elevation_deg: float = 5.0
    """Lowest elevation of the random train/val views above the horizon (degrees)."""
    test_elevation_deg: tuple[float, float] = (15.0, 50.0)
    """Elevation range swept by the test spiral (degrees)."""
    test_turns: float = 1.0
    """Full turns of the test spiral."""
    views: ViewCounts = field(default_factory=ViewCounts)
    """View counts per split."""
    near: float | None = None
    """Near plane; ``null`` derives it from the radius and the scene box."""
    far: float | None = None
    """Far plane; ``null`` derives it from the radius and the scene box."""

    def __post_init__(self) -> None:
        if isinstance(self.resolution, int):
            if self.resolution < 1:
                raise ValueError(f"resolution must be >= 1, got {self.resolution}")
        elif min(self.resolution) < 1:
            raise ValueError(f"resolution must be >= 1, got {list(self.resolution)}")
        if not 0.0 < self.camera_angle_x < math.pi:
            raise ValueError(
                f"camera_angle_x must be in (0, pi) radians, got {self.camera_angle_x}"
            )
        if self.radius <= 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")
        if not -90.0 <= self.min_elevation_deg < 90.0:
            raise ValueError(
                f"min_elevation_deg must be in [-90, 90), got {self.min_elevation_deg}"
            )

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        if isinstance(self.resolution, int):
            return self.resolution, self.resolution
        return int(self.resolution[0]), int(self.resolution[1])


@dataclass
class SplitViews:
    """The cameras of one split.

    Attributes:
        poses: ``(n_views, 4, 4)`` float64 camera-to-world matrices (OpenGL convention).
        intrinsics: the shared pinhole camera.
    """

    poses: torch.Tensor
    intrinsics: Intrinsics

    def __len__(self) -> int:
        return self.poses.shape[0]


@dataclass
class Rig:
    """All cameras of a dataset plus the depth range that holds the scene box.

    Attributes:
        splits: ``{"train", "val", "test"} -> SplitViews``.
        near, far: distances along the rays bounding the scene box from every camera.
    """

    splits: dict[str, SplitViews]
    near: float
    far: float


def make_rig(
    config: RigConfig,
    bbox: tuple[tuple[float, float, float], tuple[float, float, float]],
    seed: int,
) -> Rig:
    """Builds the camera rig of a dataset.

    Train and validation views are uniform in solid angle on the upper hemisphere above
    ``min_elevation_deg`` (independent random streams derived from ``seed``); test views follow
    :func:`nerf.cameras.spiral_poses`.

    Args:
        config: the rig settings.
        bbox: ``(min, max)`` corners of the scene box (for near/far).
        seed: the dataset seed.

    Returns:
        The :class:`Rig`.

    Raises:
        ValueError: ``near >= far`` (explicit planes). A rig whose cameras sit inside the box's
            bounding sphere gets ``near = 0.05 radius``.
    """
    width, height = config.size
    intrinsics = Intrinsics.from_camera_angle_x(config.camera_angle_x, width, height)
    target = tuple(float(v) for v in config.target)
    splits: dict[str, SplitViews] = {}
    for name in ("train", "val"):
        generator = torch.Generator().manual_seed(derive_seed(seed, "rig", name))
        count = getattr(config.views, name)
        poses = (
            hemisphere_poses(
                count,
                config.radius,
                generator=generator,
                min_elevation_deg=config.min_elevation_deg,
                target=target,
            )
            if count
            else torch.zeros(0, 4, 4, dtype=torch.float64)
        )
        splits[name] = SplitViews(poses, intrinsics)
    count = config.views.test
    poses = (
        spiral_poses(
            count,
            config.radius,
            elevation_range_deg=tuple(config.test_elevation_deg),
            n_turns=config.test_turns,
            target=target,
        )
        if count
        else torch.zeros(0, 4, 4, dtype=torch.float64)
    )
    splits["test"] = SplitViews(poses, intrinsics)

    lo = torch.tensor(bbox[0], dtype=torch.float64)
    hi = torch.tensor(bbox[1], dtype=torch.float64)
    box_center = 0.5 * (lo + hi)
    half_diagonal = 0.5 * (hi - lo).norm().item()
    # Cameras sit at `radius` from `target`; measure from the box centre for any target.
    offset = (torch.tensor(target, dtype=torch.float64) - box_center).norm().item()
    near = config.near
    if near is None:
        near = max(config.radius - offset - half_diagonal, 0.05 * config.radius)
    far = config.far if config.far is not None else config.radius + offset + half_diagonal
    if near >= far:
        raise ValueError(f"near ({near}) must be below far ({far})")
    return Rig(splits, float(near), float(far))
