"""Partial observations: rays (camera origin -> observed surface point) in the canonical frame.

Simulated ones come from the rendered depth of the selected views; users can bring their
own as a point cloud with origins or as depth maps with cameras (a small JSON, see README).
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from stages.rendering.cameras import POSE_MISREADINGS, Camera, backproject, check_principal_point


@dataclass
class RaySet:
    """Observed rays: origins (N,3), surface points (N,3), and how many inputs were dropped."""

    origins: np.ndarray
    points: np.ndarray
    dropped_nonfinite: int = 0
    background_origins: np.ndarray | None = None
    background_dirs: np.ndarray | None = None
    dropped_invalid_depth: int = 0
    origins_among_points: int = 0
    dropped_outside_mask: int = 0

    def counts(self) -> dict[str, int]:
        """How many rays were kept, how many inputs were dropped, by reason (a depth view's readings
        outside its mask: `dropped_outside_mask`), and how many rays start among the object's own
        points (`origins_among_points`)."""
        return {"rays": len(self), "dropped_nonfinite": self.dropped_nonfinite,
                "dropped_invalid_depth": self.dropped_invalid_depth, "dropped_outside_mask": self.dropped_outside_mask,
                "origins_among_points": self.origins_among_points}

    def __post_init__(self) -> None:
        if self.origins.shape != self.points.shape or self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"origins and points must both be (N, 3), got {self.origins.shape} and {self.points.shape}")

    def __len__(self) -> int:
        return len(self.points)


def background_rays(depth: np.ndarray, camera: Camera, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions of pixels that saw no surface (free-space evidence)."""
    rows, cols = np.nonzero(depth[::stride, ::stride] <= 0)
    u, v = cols * stride + 0.5, rows * stride + 0.5
    K = camera.K
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=1)
    d = d_cam @ camera.cam_to_world[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(camera.center, d.shape).copy(), d


def from_views(depths: np.ndarray | Sequence[np.ndarray], cameras: list[Camera], indices: list[int],
               depth_noise: float = 0.0, pixel_stride: int = 1, seed: int = 0, background: bool = False) -> RaySet:
    """Back-project the visible depth of the chosen views, each point keeping its camera origin;
    with ``background``, also the rays of pixels that saw nothing. The views may differ in size
    (a list of depth maps: two sensors of one object)."""
    if pixel_stride < 1:
        raise ValueError(f"render.pixel_stride must be >= 1, got {pixel_stride}")
    rng = np.random.default_rng(seed)
    origins, points = [], []
    for i in indices:
        depth = depths[i].astype(np.float64).copy()
        keep = np.zeros_like(depth, dtype=bool)
        keep[::pixel_stride, ::pixel_stride] = True
        depth[~keep] = 0
        if depth_noise > 0:
            depth = depth * (1 + rng.normal(0, depth_noise, depth.shape)) * (depth > 0)
        pts, _ = backproject(depth, cameras[i])
        points.append(pts)
        origins.append(np.broadcast_to(cameras[i].center, pts.shape))
    rays = clean(np.concatenate(origins), np.concatenate(points))
    if background:
        bg = [background_rays(depths[i], cameras[i], pixel_stride) for i in indices]
        rays.background_origins = np.concatenate([b[0] for b in bg])
        rays.background_dirs = np.concatenate([b[1] for b in bg])
    return rays


def clean(origins: np.ndarray, points: np.ndarray) -> RaySet:
    """Drop rays with non-finite coordinates (counted); raise if nothing usable is left."""
    origins, points = np.asarray(origins, np.float64), np.asarray(points, np.float64)
    if len(points) == 0:
        raise ValueError("observation has no points")
    ok = np.isfinite(origins).all(axis=1) & np.isfinite(points).all(axis=1)
    if not ok.any():
        raise ValueError(f"observation has no finite points ({len(points)} given, all NaN/inf)")
    if ok.all():
        return RaySet(origins, points, 0)
    return RaySet(origins[ok], points[ok], int((~ok).sum()))


def load_user_observation(path: str | Path, to_canonical: np.ndarray | None = None) -> RaySet:
    """A user's observation file, checked before any sampling; with ``to_canonical`` (a 4x4
    similarity) the file is in another frame (its mesh file's) and its rays are moved by it first.

    ``.npz`` with ``points`` (N,3) and either ``origins`` (N,3) or ``origin`` (3,); or a
    ``.json`` listing views {"depth": "<file.npy>", "K": 3x3, "cam_to_world": 4x4} (OpenCV
    camera axes, metric z-depth, 0 = no hit), paths relative to the JSON file; a 16-bit
    ``.png`` depth (a sensor's raw units) needs the view's ``"depth_scale"`` (depth = value x scale),
    and a view's optional ``"mask"`` (an image, non-zero on the object) drops the readings of
    everything else (a table, other objects; ``dropped_outside_mask``). Rays with
    non-finite coordinates are dropped and counted (``dropped_nonfinite``); a file without
    any point inside the canonical cube [-0.5, 0.5]^3 raises, naming the file. Memory is
    linear in N (float64 points and origins, about 50 B a point with one shared origin);
    the ray traversal itself runs in bounded chunks.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"observation file not found: {path}")
    try:
        rays = _read_observation(path)
    except (KeyError, ValueError, OSError) as err:
        raise ValueError(f"observation file {path}: {err}") from err
    if to_canonical is not None:
        rays = moved(rays, to_canonical)
    if not inside_cube(rays.points).any():
        hint = pose_hint(path, to_canonical) if path.suffix == ".json" else ""
        frame = ("is it in the object's canonical frame? one in its mesh file's frame needs observations.frame=mesh"
                 if to_canonical is None else "moved from its mesh file's frame, observations.frame=mesh: are its "
                 "units and axes the mesh file's?")
        raise ValueError(f"observation file {path}: none of its {len(rays)} points lies inside the canonical "
                         f"cube [-0.5, 0.5]^3 ({frame}){hint}")
    rays.origins_among_points = int(origins_among_points(rays).sum())
    if rays.origins_among_points > MAX_ORIGINS_AMONG_POINTS * len(rays):
        raise ValueError(f"observation file {path}: {rays.origins_among_points} of its {len(rays)} rays start inside "
                         "the bounding box of the object's points (those in the canonical cube), yet every ray claims "
                         "free space from its origin to its point, so guidance would hollow the object: the origins "
                         "must be the camera centres, outside the object, in the canonical frame (not zeros or the "
                         "camera's own frame)")
    return rays


def moved(rays: RaySet, similarity: np.ndarray) -> RaySet:
    """The rays with their origins and points moved by a 4x4 similarity (rotation, uniform scale,
    translation), their drop counts kept; rays made only in the canonical frame (background
    half-lines) must not be present."""
    if rays.background_origins is not None:
        raise ValueError("background rays are made in the canonical frame and cannot be moved")
    linear, shift = np.asarray(similarity, np.float64)[:3, :3], np.asarray(similarity, np.float64)[:3, 3]
    return replace(rays, origins=rays.origins @ linear.T + shift, points=rays.points @ linear.T + shift)


MAX_ORIGINS_AMONG_POINTS = 0.5
"""A user's file in which more than this fraction of the rays start among the object's own points
is refused; fewer are counted (`origins_among_points`)."""


def origins_among_points(rays: RaySet) -> np.ndarray:
    """Whether each ray of positive length starts inside the axis-aligned bounding box of the
    points that lie in the canonical cube: a camera cannot see an object from inside it, so such
    origins are almost always wrong (zeros, or the camera frame's), and each such ray claims the
    object's inside free. Points outside the cube (a room's walls) do not widen the box, and a
    zero-length ray (origin at its point) claims no free space and is not counted."""
    inner = rays.points[inside_cube(rays.points)]
    if len(inner) == 0:
        return np.zeros(len(rays), dtype=bool)
    low, high = inner.min(axis=0), inner.max(axis=0)
    among = np.all((rays.origins >= low) & (rays.origins <= high), axis=1)
    return among & np.any(rays.origins != rays.points, axis=1)


MAX_INVALID_DEPTH_FRACTION = 0.5
"""A depth view with more than this fraction of negative or non-finite pixels is refused."""


VIEW_FORMAT = ('{"views": [{"depth": "<file.npy>" (or a 16-bit "<file.png>" with "depth_scale"), "K": 3x3, '
               '"cam_to_world": 4x4, optional "mask": "<file.png>"}, ...]}')
"""The shape of a depth-view observation file (README, 'Your own data')."""


def _read_observation(path: Path) -> RaySet:
    if path.suffix == ".npz":
        return _read_points(path)
    if path.suffix != ".json":
        raise ValueError("expected a .npz point file or a .json list of depth views")
    depths, cams, invalid, outside = _read_views(path)
    if not any((d > 0).any() for d in depths):
        raise ValueError(f"none of its {len(depths)} depth views has a reading (every pixel is 0 or invalid, or "
                         "outside its mask)")
    rays = from_views(depths, cams, list(range(len(cams))))
    rays.dropped_invalid_depth, rays.dropped_outside_mask = invalid, outside
    return rays


def _read_views(path: Path) -> tuple[list[np.ndarray], list[Camera], int, int]:
    """A depth-view file's depth maps (masked), cameras, and the counts of invalid pixels and of
    readings outside the masks."""
    depths, cams, invalid, outside = [], [], 0, 0
    for k, view in enumerate(_view_entries(path)):
        depth, bad = _depth_view(path.parent / view["depth"], k, _depth_scale(view, k))
        depth, masked = _masked(depth, view, path.parent, k)
        cams.append(_view_camera(view, depth.shape, k))
        depths.append(depth)
        invalid += bad
        outside += masked
    return depths, cams, invalid, outside


def pose_hint(path: Path, to_canonical: np.ndarray | None = None) -> str:
    """For a depth-view file none of whose points lies in the cube: the first common misreading of
    its poses (POSE_MISREADINGS) under which most of its points would, as advice ('' if none)."""
    depths, cams, _, _ = _read_views(path)
    for reading, mend, pose in POSE_MISREADINGS:
        rays = from_views(depths, [replace(c, cam_to_world=pose(c.cam_to_world)) for c in cams], list(range(len(cams))))
        rays = rays if to_canonical is None else moved(rays, to_canonical)
        share = float(inside_cube(rays.points).mean())
        if share > 0.5:
            return f"; with the poses read {reading}, {share:.0%} of them would: {mend}"
    return ""


def _masked(depth: np.ndarray, view: dict, folder: Path, index: int) -> tuple[np.ndarray, int]:
    """The view's depth with the readings outside its ``"mask"`` (when it has one) set to 0, and
    how many readings that dropped."""
    if "mask" not in view:
        return depth, 0
    from stages.capture.io import read_mask

    mask = read_mask(folder / view["mask"])
    if mask.shape != depth.shape:
        raise ValueError(f"view {index}: mask {view['mask']} is {mask.shape[1]}x{mask.shape[0]}, its depth "
                         f"{depth.shape[1]}x{depth.shape[0]} (width x height): they must match")
    return np.where(mask, depth, 0.0), int(((depth > 0) & ~mask).sum())


def _read_points(path: Path) -> RaySet:
    """An .npz of ``points`` (N, 3) with ``origins`` (N, 3) or one ``origin`` (3,)."""
    with np.load(path) as data:
        if "points" not in data:
            raise ValueError(f"no `points` array (N, 3) among {sorted(data.files)}")
        points = np.asarray(data["points"], np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {points.shape}")
        if "origins" in data:
            origins = np.asarray(data["origins"], np.float64)
            if origins.shape != points.shape:
                raise ValueError(f"origins {origins.shape} and points {points.shape} differ: give one origin "
                                 "per point, or a single `origin` (3,)")
        elif "origin" in data:
            origin = np.asarray(data["origin"], np.float64)
            if origin.size != 3:
                raise ValueError(f"origin must hold 3 numbers (the camera centre), got shape {origin.shape}")
            origins = np.broadcast_to(origin.reshape(3), points.shape)
        else:
            raise ValueError("the rays' origins are missing: add `origins` (N, 3), one per point, or a single "
                             f"`origin` (3,) (found {sorted(data.files)})")
    return clean(origins, points)


def _view_entries(path: Path) -> list[dict]:
    """The views of a depth-view file, each a dict naming its depth file, K and cam_to_world."""
    try:
        spec = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"not valid JSON ({err})") from err
    views = spec.get("views") if isinstance(spec, dict) else None
    if not isinstance(views, list) or not views:
        raise ValueError(f"expected a non-empty list of views: {VIEW_FORMAT}")
    for k, view in enumerate(views):
        missing = [key for key in ("depth", "K", "cam_to_world") if not isinstance(view, dict) or key not in view]
        if missing:
            raise ValueError(f"view {k} lacks {missing}: {VIEW_FORMAT}")
        if not isinstance(view["depth"], str):
            raise ValueError(f'view {k}: "depth" must be the name of a .npy or 16-bit .png file, got {view["depth"]!r}')
        if not isinstance(view.get("mask", ""), str):
            raise ValueError(f'view {k}: "mask" must be the name of an image file, got {view["mask"]!r}')
    return views


def _view_camera(view: dict, shape: tuple[int, int], index: int) -> Camera:
    """One view's camera, its intrinsics checked against the depth map's size."""
    try:
        camera = Camera.from_dict({"K": view["K"], "cam_to_world": view["cam_to_world"],
                                   "width": shape[1], "height": shape[0]})
        check_principal_point(camera.K, camera.width, camera.height)
    except (TypeError, ValueError) as err:
        raise ValueError(f"view {index}: {err}") from err
    return camera


def _depth_scale(view: dict, index: int) -> float | None:
    """A view's ``depth_scale`` (the frame's units per raw PNG value): required for a .png depth,
    refused for a .npy one (which holds the units themselves)."""
    png = Path(view["depth"]).suffix.lower() == ".png"
    if "depth_scale" not in view:
        if png:
            raise ValueError(f'view {index}: the 16-bit PNG depth {view["depth"]} needs "depth_scale" (depth = value x '
                             "depth_scale in the file's frame units; 0.001 for millimetres to metres)")
        return None
    scale = view["depth_scale"]
    if not png:
        raise ValueError(f'view {index}: "depth_scale" applies only to a .png depth; {view["depth"]} holds the depth '
                         "itself")
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
        raise ValueError(f'view {index}: "depth_scale" must be a positive number, got {scale!r}')
    return float(scale)


def _depth_view(path: Path, index: int, scale: float | None = None) -> tuple[np.ndarray, int]:
    """One view's z-depth (a .npy array, or a 16-bit .png times ``scale``) with negative and
    non-finite pixels set to 0 (no reading), and their count; a view that is mostly invalid is refused."""
    if not path.is_file():
        raise FileNotFoundError(f"view {index}: depth file {path} not found")
    if scale is not None:
        from stages.capture.io import read_depth_png

        return read_depth_png(path) * scale, 0
    try:
        depth = np.load(path)
    except (ValueError, OSError) as err:
        raise ValueError(f"view {index}: cannot read {path.name} as a .npy array ({err})") from err
    if not isinstance(depth, np.ndarray) or not np.issubdtype(depth.dtype, np.number):
        raise ValueError(f"view {index}: {path.name} must hold one numeric (H, W) array of z-depths in metres")
    depth = depth.astype(np.float64)
    if depth.ndim != 2:
        raise ValueError(f"view {index}: depth {path.name} must be (H, W), got {depth.shape}")
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.mean() > MAX_INVALID_DEPTH_FRACTION:
        raise ValueError(f"view {index}: {int(bad.sum())} of {depth.size} pixels of {path.name} are negative or "
                         "non-finite (0 means no reading); is it a depth map in metres?")
    return np.where(bad, 0.0, depth), int(bad.sum())


def inside_cube(points: np.ndarray) -> np.ndarray:
    """Whether each point lies in the canonical cube [-0.5, 0.5]^3."""
    return (np.abs(points) <= 0.5).all(axis=1)


def observation_file(root: str | Path, object_id: str) -> Path:
    """The user's observation file of one object: <root>/<object_id>.npz or .json."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"observations.root={str(root)!r} is not a folder")
    found = [root / f"{object_id}{ext}" for ext in (".npz", ".json") if (root / f"{object_id}{ext}").is_file()]
    if not found:
        raise FileNotFoundError(f"no observation file for object {object_id!r} in {root} "
                                f"(expected {object_id}.npz or {object_id}.json)")
    return found[0]


def files_digest(paths: list[Path]) -> str:
    """sha256 over the contents of the given observation files (and the depth maps a JSON
    names), so a cache key changes exactly when what the files say changes."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
        if path.suffix == ".json":
            for named in _view_files(path):
                digest.update(named.read_bytes())
    return digest.hexdigest()


def _view_files(path: Path) -> list[Path]:
    """The depth maps and masks a depth-view file names, the file's structure checked and each present."""
    try:
        views = _view_entries(path)
    except ValueError as err:
        raise ValueError(f"observation file {path}: {err}") from err
    named = []
    for k, view in enumerate(views):
        for role in ("depth", "mask"):
            if role in view:
                named.append(path.parent / view[role])
                if not named[-1].is_file():
                    raise FileNotFoundError(f"observation file {path}: view {k}: {role} file {named[-1]} not found")
    return named


def voxelize_points(points: np.ndarray, resolution: int) -> np.ndarray:
    """Occupancy grid of the voxels holding at least one point (points outside are ignored)."""
    idx = np.floor((points + 0.5) * resolution).astype(np.int64)
    idx = idx[np.all((idx >= 0) & (idx < resolution), axis=1)]
    grid = np.zeros((resolution,) * 3, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid
