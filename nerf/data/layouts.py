"""Dataset layouts on disk: which frames, cameras and bounds a split has.

Two layouts are read (and written by ``nerf-make-scene --layout``):

* **Blender** (the NeRF synthetic scenes): ``transforms_{train,val,test}.json``, one per split,
  with ``camera_angle_x`` (or ``fl_x``...) and ``frames`` whose ``file_path`` may omit the
  extension.
* **nerfstudio / instant-ngp**: one ``transforms.json`` for every frame, as ``ns-process-data``
  writes it: intrinsics at the top level or per frame (``fl_x, fl_y, cx, cy, w, h``;
  ``camera_model`` PINHOLE or OPENCV with ``k1 k2 k3 p1 p2``), ``file_path`` with its
  extension. The splits are ``train_filenames`` / ``val_filenames`` / ``test_filenames`` when
  the file lists them, else every ``split_every``-th frame (0, 8, 16, ... by default) is held
  out as the test and validation split and the rest trains. ``applied_transform`` (what
  ns-process-data applied to the poses: they already include it) is recorded;
  ``orientation_override`` is refused with a message. Per-frame ``mask_path`` images (0:
leave the pixel out, as nerfstudio reads them) exclude pixels from training and from the scores.

Both use OpenGL / Blender camera axes (+X right, +Y up, looking down -Z) and camera-to-world
``transform_matrix``. Optional ``near``, ``far`` and ``aabb`` bound the scene; a nerfstudio file
without them gets bounds from its camera positions (:func:`camera_bounds`), stated in the notes
a run records.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from nerf.cameras import Intrinsics
from nerf.distortion import distort, undistort
from nerf.errors import DatasetError

__all__ = [
    "CAMERA_MODELS",
    "IMAGE_SUFFIXES",
    "NERFSTUDIO_FILE",
    "SplitSource",
    "camera_bounds",
    "detect_layout",
    "frame_intrinsics",
    "frame_pose",
    "has_split",
    "image_file",
    "json_bounds",
    "number",
    "read_json",
    "split_source",
]

NERFSTUDIO_FILE = "transforms.json"
CAMERA_MODELS = ("PINHOLE", "OPENCV")
"""The camera models read: the ideal pinhole and OpenCV's radial + tangential distortion."""
IMAGE_SUFFIXES = (".png", ".exr", ".jpg", ".jpeg")


@dataclass
class SplitSource:
    """The frames of one split as its layout describes them.

    Attributes:
        layout: ``blender`` or ``nerfstudio``.
        json_path: the file they come from (for messages).
        meta: the file's top-level keys (default intrinsics, bounds).
        frames: the split's frame objects (``file_path``, ``transform_matrix``, per-frame
            intrinsics), in file order.
        notes: what was decided while reading (split rule, bounds' origin, applied transforms),
            for the run's records.
    """

    layout: str
    json_path: Path
    meta: dict
    frames: list[dict]
    notes: dict[str, Any] = field(default_factory=dict)


def read_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: cannot read ({error})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise DatasetError(
            f"{path}: malformed JSON at line {error.lineno}, column {error.colno}: {error.msg}"
        ) from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level")
    return data


def number(value, what: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DatasetError(f"{path}: {what} must be a finite number, got {value!r}")
    return float(value)


def frame_pose(frame: dict, index: int, path: Path) -> torch.Tensor:
    where = f"frame {index} ({frame.get('file_path', '?')})"
    matrix = frame.get("transform_matrix")
    if matrix is None:
        raise DatasetError(f"{path}: {where} has no transform_matrix")
    try:
        c2w = torch.tensor(matrix, dtype=torch.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: {where}: transform_matrix is not a numeric matrix") from None
    if c2w.shape not in ((4, 4), (3, 4)):
        raise DatasetError(
            f"{path}: {where}: transform_matrix must be 4x4 or 3x4, got {tuple(c2w.shape)}"
        )
    if not bool(torch.isfinite(c2w).all()):
        raise DatasetError(f"{path}: {where}: transform_matrix has non-finite values")
    if c2w.shape == (3, 4):
        c2w = torch.cat([c2w, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    rotation = c2w[:3, :3]
    # Relative to the axes' lengths, so a uniformly scaled pose is fine but a rank-deficient one
    # (two equal axes, a zero axis) is caught.
    scale = rotation.norm(dim=0).prod()
    if float(scale) == 0.0 or abs(float(torch.linalg.det(rotation) / scale)) < 1e-6:
        raise DatasetError(f"{path}: {where}: transform_matrix is not invertible")
    if not torch.allclose(c2w[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise DatasetError(f"{path}: {where}: transform_matrix's last row must be 0 0 0 1")
    return c2w


def frame_intrinsics(meta: dict, frame: dict, width: int, height: int, path: Path) -> Intrinsics:
    """The camera of one frame of an image ``width x height``; per-frame keys override the
    top-level ones (nerfstudio style). ``fl_x``/``fl_y``/``cx``/``cy`` in pixels (and ``w``/``h``
    checked against the image), else ``camera_angle_x`` (Blender); ``camera_model`` PINHOLE, or
    OPENCV with ``k1 k2 k3 p1 p2``."""

    def get(key):
        return frame.get(key, meta.get(key))

    model = get("camera_model") or "PINHOLE"
    if model not in CAMERA_MODELS:
        raise DatasetError(
            f"{path}: camera_model {model!r} is not supported (supported: "
            f"{', '.join(CAMERA_MODELS)}; fisheye and equirectangular cameras are not)"
        )
    coefficients = [get(key) for key in ("k1", "k2", "p1", "p2", "k3")]
    extra = [key for key in ("k4", "k5", "k6") if get(key) not in (None, 0, 0.0)]
    if extra:
        raise DatasetError(
            f"{path}: distortion coefficient {extra[0]} is not supported (the OPENCV model here "
            "has k1 k2 k3 p1 p2)"
        )
    distortion = None
    if any(c not in (None, 0, 0.0) for c in coefficients):
        if model == "PINHOLE":
            raise DatasetError(f"{path}: camera_model PINHOLE with distortion coefficients")
        distortion = tuple(
            0.0 if c is None else number(c, "distortion", path) for c in coefficients
        )
    if get("fl_x") is not None:
        fx = number(get("fl_x"), "fl_x", path)
        fy = number(get("fl_y"), "fl_y", path) if get("fl_y") is not None else fx
        cx = number(get("cx"), "cx", path) if get("cx") is not None else 0.5 * width
        cy = number(get("cy"), "cy", path) if get("cy") is not None else 0.5 * height
        for key, size in (("w", width), ("h", height)):
            if get(key) is not None and number(get(key), key, path) != size:
                raise DatasetError(
                    f"{path}: {key}={get(key)} does not match the image size {width}x{height}"
                )
        try:
            camera = Intrinsics(fx, fy, cx, cy, width, height, distortion)
        except ValueError as error:
            raise DatasetError(f"{path}: {error}") from None
        _check_invertible(camera, path)
        return camera
    if get("camera_angle_x") is None:
        raise DatasetError(f"{path}: no camera_angle_x and no fl_x: cannot tell the focal length")
    angle_x = number(get("camera_angle_x"), "camera_angle_x", path)
    angle_y = get("camera_angle_y")
    angle_y = None if angle_y is None else number(angle_y, "camera_angle_y", path)
    try:
        k = Intrinsics.from_camera_angle_x(angle_x, width, height, angle_y)
    except ValueError as error:
        raise DatasetError(f"{path}: {error}") from None
    return k if distortion is None else dataclasses.replace(k, distortion=distortion)


def _check_invertible(camera: Intrinsics, path: Path) -> None:
    """Refuses a distortion that cannot be undone over the image: along the image's border (where
    distortion is largest), undistorting and distorting again must return the pixel."""
    if camera.distortion is None:
        return
    w, h = camera.width, camera.height
    u = torch.cat([torch.linspace(0, w, 65), torch.full((65,), float(w)), torch.zeros(65)])
    v = torch.cat([torch.zeros(65), torch.linspace(0, h, 65), torch.linspace(0, h, 65)])
    u, v = u.double(), v.double()
    xd, yd = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    coefficients = torch.tensor(camera.distortion, dtype=torch.float64)
    x, y = undistort(xd, yd, coefficients)
    xr, yr = distort(x, y, coefficients)
    error = torch.maximum((xr - xd).abs() * camera.fx, (yr - yd).abs() * camera.fy)
    if not bool(torch.isfinite(error).all()) or float(error.max()) > 1e-3:
        raise DatasetError(
            f"{path}: the distortion {list(camera.distortion)} (k1 k2 p1 p2 k3) cannot be undone "
            "over the whole image (it folds back inside it)"
        )


def image_file(root: Path, file_path: str, json_path: Path, index: int) -> Path:
    if not isinstance(file_path, str) or not file_path:
        raise DatasetError(f"{json_path}: frame {index} has no file_path")
    base = root / file_path
    if base.suffix.lower() in IMAGE_SUFFIXES:
        return base
    for suffix in IMAGE_SUFFIXES:
        candidate = base.with_name(base.name + suffix)
        if candidate.exists():
            return candidate
        if os.path.lexists(candidate):  # a dangling link must not let the next suffix win
            raise DatasetError(
                f"{candidate}: a symbolic link to {os.readlink(candidate)!r}, which does not "
                f"exist (frame {index} of {json_path.name})"
            )
    return base.with_name(base.name + ".png")  # missing: read_image names it in its error


def json_bounds(meta: dict, path: Path) -> tuple[float | None, float | None, list[float] | None]:
    near = number(meta["near"], "near", path) if meta.get("near") is not None else None
    far = number(meta["far"], "far", path) if meta.get("far") is not None else None
    if near is not None and far is not None and not 0 <= near < far:
        raise DatasetError(f"{path}: need 0 <= near < far, got near={near}, far={far}")
    aabb = meta.get("aabb")
    if aabb is not None:
        flat = aabb
        if isinstance(aabb, list) and len(aabb) == 2 and all(isinstance(c, list) for c in aabb):
            flat = [*aabb[0], *aabb[1]]
        if not isinstance(flat, list) or len(flat) != 6:
            raise DatasetError(f"{path}: aabb must be [[x0, y0, z0], [x1, y1, z1]], got {aabb!r}")
        flat = [number(v, "aabb", path) for v in flat]
        if not all(flat[i] < flat[i + 3] for i in range(3)):
            raise DatasetError(f"{path}: aabb minimum must be below its maximum, got {aabb!r}")
        aabb = flat
    return near, far, aabb


def _blender_json(root: Path, split: str) -> Path:
    return root / f"transforms_{split}.json"


def detect_layout(root: Path) -> str:
    """``blender`` when a ``transforms_{split}.json`` exists, else ``nerfstudio`` when
    ``transforms.json`` does.

    Raises:
        DatasetError: the folder is missing or holds neither.
    """
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    if _blender_json(root, "train").is_file() or any(root.glob("transforms_*.json")):
        return "blender"
    if (root / NERFSTUDIO_FILE).is_file():
        return "nerfstudio"
    raise DatasetError(
        f"{_blender_json(root, 'train')}: no such file (expected the Blender "
        f"transforms_*.json layout, or one nerfstudio {NERFSTUDIO_FILE})"
    )


def has_split(root: Path, split: str, *, split_every: int = 8) -> bool:
    """Whether the dataset has the split ``split``."""
    if detect_layout(root) == "blender":
        return _blender_json(root, split).is_file()
    return split in ("train", "val", "test")


def _frames(meta: dict, path: Path) -> list[dict]:
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{path}: needs a non-empty 'frames' list")
    if not all(isinstance(f, dict) for f in frames):
        raise DatasetError(f"{path}: every entry of 'frames' must be an object")
    return frames


def _name(file_path: Any) -> str:
    text = str(file_path)
    return text[2:] if text.startswith("./") else text


def split_source(root: Path, split: str, *, split_every: int = 8) -> SplitSource:
    """The frames of ``split`` in the dataset at ``root`` (either layout).

    Args:
        root: the dataset folder.
        split: ``train``, ``val``, ``test`` (or any Blender split name).
        split_every: in a nerfstudio file without ``*_filenames``, every ``split_every``-th
            frame is held out for test and validation.

    Raises:
        DatasetError: no such layout or split, malformed JSON, an unsupported field, or a
            split list naming a frame the file does not have.
    """
    layout = detect_layout(root)
    if layout == "blender":
        path = _blender_json(root, split)
        if not path.is_file():
            raise DatasetError(
                f"{path}: no such file (expected the Blender transforms_*.json layout)"
            )
        meta = read_json(path)
        return SplitSource("blender", path, meta, _frames(meta, path))
    path = root / NERFSTUDIO_FILE
    meta = read_json(path)
    frames = _frames(meta, path)
    notes: dict[str, Any] = {}
    if "orientation_override" in meta:
        raise DatasetError(
            f"{path}: orientation_override is not supported (re-run ns-process-data without it, "
            "or bake it into the transform_matrix of every frame)"
        )
    if meta.get("applied_transform") is not None:
        notes["applied_transform"] = meta["applied_transform"]
        notes["applied_transform_note"] = "already part of every transform_matrix (nerfstudio)"
    masked = sum(1 for f in frames if f.get("mask_path"))
    if masked and masked != len(frames):
        raise DatasetError(
            f"{path}: {masked} of {len(frames)} frames have a mask_path: all or none"
        )
    if masked:
        notes["masks"] = "mask_path: pixels where the mask is 0 are left out of training and scores"
    if split not in ("train", "val", "test"):
        raise DatasetError(
            f"{path}: a nerfstudio file has the splits train, val and test, not {split!r}"
        )
    chosen, notes["split"] = _split_frames(meta, frames, split, split_every, path)
    if not chosen:
        raise DatasetError(f"{path}: the {split} split has no frames")
    return SplitSource("nerfstudio", path, meta, chosen, notes)


def _listed(meta: dict, frames: list[dict], split: str, path: Path) -> list[dict] | None:
    names = meta.get(f"{split}_filenames")
    if names is None:
        return None
    if not isinstance(names, list):
        raise DatasetError(f"{path}: {split}_filenames must be a list of file paths")
    by_name = {_name(f.get("file_path")): f for f in frames}
    missing = [name for name in names if _name(name) not in by_name]
    if missing:
        raise DatasetError(f"{path}: {split}_filenames lists {missing[0]!r}, which no frame has")
    return [by_name[_name(name)] for name in names]


def _split_frames(
    meta: dict, frames: list[dict], split: str, split_every: int, path: Path
) -> tuple[list[dict], str]:
    """The frames of ``split`` and the rule that chose them.

    With split lists in the file: a split without its own list takes the other held-out list
    (val <-> test), and the training split without a list takes every frame not held out; a
    frame listed for training and for evaluation is an error. Without lists: frames sorted by
    ``file_path`` (as nerfstudio sorts them), every ``split_every``-th held out for both.
    """
    lists = {s: _listed(meta, frames, s, path) for s in ("train", "val", "test")}
    if any(v is not None for v in lists.values()):
        held = lists["val"] if lists["val"] is not None else lists["test"]
        other = lists["test"] if lists["test"] is not None else lists["val"]
        evaluation = {id(f) for f in (held or []) + (other or [])}
        train = lists["train"]
        if train is None:
            train = [f for f in frames if id(f) not in evaluation]
        if not evaluation:
            training = {id(f) for f in train}
            evaluation = {id(f) for f in frames if id(f) not in training}
            held = other = [f for f in frames if id(f) in evaluation]
        overlap = [f for f in train if id(f) in evaluation]
        if overlap:
            raise DatasetError(
                f"{path}: {overlap[0].get('file_path')!r} is listed for training and for evaluation"
            )
        chosen = {"train": train, "val": held, "test": other}[split]
        own = lists[split] is not None
        rule = f"{split}_filenames" if own else f"{split}: frames not listed for the other splits"
        if not own and split in ("val", "test") and lists["val" if split == "test" else "test"]:
            rule = f"{split}: {'test' if split == 'val' else 'val'}_filenames (no {split} list)"
        return chosen, rule
    if split_every < 2:
        raise DatasetError(f"{path}: data.split_every must be >= 2, got {split_every}")
    ordered = sorted(frames, key=lambda f: _name(f.get("file_path")))
    held_out = [i % split_every == 0 for i in range(len(ordered))]
    keep = [not h for h in held_out] if split == "train" else held_out
    chosen = [f for f, k in zip(ordered, keep, strict=True) if k]
    rule = (
        f"every {split_every}th frame by file_path (0, {split_every}, ...) held out for test "
        "and val"
    )
    return chosen, rule


def camera_bounds(c2w: torch.Tensor) -> tuple[float, float, list[float]] | None:
    """Bounds of a captured scene from its cameras: ``(near, far, aabb)``, or ``None`` when the
    cameras do not look in at a common centre.

    The scene centre is the point closest (least squares) to every camera's optical axis; the
    cameras' median distance ``R`` to it is the scene's radius. The box is the centre +- ``R``,
    ``near = 0.02 R`` and ``far`` the largest camera distance plus the box's half-diagonal
    ``sqrt(3) R``: every point of the box lies within ``[near, far]`` of every camera. The
    centre must lie in front of at least 80 % of the cameras; forward-facing or inside-out
    captures (no such centre) get ``None``, and need bounds in the file.
    """
    c2w = c2w.to(torch.float64)
    origins, axes = c2w[:, :3, 3], -c2w[:, :3, 2]
    axes = axes / axes.norm(dim=-1, keepdim=True)
    projector = torch.eye(3, dtype=torch.float64) - axes[:, :, None] * axes[:, None, :]
    a, b = projector.sum(0), (projector @ origins[:, :, None]).sum(0)[:, 0]
    if torch.linalg.cond(a) > 1e8:
        return None
    centre = torch.linalg.solve(a, b)
    in_front = (((centre - origins) * axes).sum(-1) > 0).double().mean()
    if float(in_front) < 0.8:
        return None
    distances = (origins - centre).norm(dim=-1)
    radius = float(distances.median().clamp_min(1e-6))
    aabb = [*(centre - radius).tolist(), *(centre + radius).tolist()]
    return 0.02 * radius, float(distances.max()) + math.sqrt(3.0) * radius, aabb
