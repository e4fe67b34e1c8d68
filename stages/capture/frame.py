"""The object's frame in a capture: the similarity from the canonical cube to the camera frame.

`ObjectFrame.object_to_camera` maps canonical points (the cube [-0.5, 0.5]^3, z up) to the
capture's camera frame (OpenCV axes, metres): p_cam = s R p_can + t. It is estimated from the
measured points, never asked for:

- rotation: canonical z is gravity `up` (camera.json's, else the default camera y axis up,
  [0, -1, 0] in OpenCV camera axes); canonical x is the horizontal direction from the object's
  centre towards the camera, so the capture camera sits at azimuth 0 of an orbit around the
  object, as the backbone's training cameras do (any azimuth is as good: yaw is arbitrary);
- translation and scale: the canonical object is its bounding box (in those axes) centred at
  the origin with its largest side `extent` (the backbone's training normalisation), so t is
  the box's centre and s its largest side / extent.

The box of the initial estimate (`initial_frame`) is the box of the object's points, trimmed by
the `trim` quantile on each side, with the unseen depth filled in: one view sees only the front,
so the extent along canonical x (towards the camera) is taken as the larger of the seen one and
the lateral (y) extent, measured back from the front (with several views, whose points are in
the reference view's camera frame, the back was seen: the trimmed box itself). The object's points are the measured ones
and, for the mask pixels without a reading (grazing surfaces, dropouts: often the underside),
`silhouette_points`: the pixel's ray at the depth of the nearest measured pixel, so the box
spans the whole silhouette. `refined_frame` replaces that guess by a
reconstruction: the box of the measured points and of the occupied voxels of a shape decoded in
the previous frame (the alternation of guided sampling and similarity fit of the capture graph).
Each box is re-fitted once after the rotation follows the new centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages.rendering.cameras import Camera, backproject

DEFAULT_UP = (0.0, -1.0, 0.0)
"""Gravity up in OpenCV camera axes when a capture gives none: the camera's y axis up (held level)."""
UP_FROM_CAPTURE = "camera.json"
UP_DEFAULT_NOTE = "default: camera y axis up ([0, -1, 0] in OpenCV camera axes); camera.json has no \"up\""


@dataclass(frozen=True)
class FrameSettings:
    """How the frame is estimated.

    Fields:
        extent: the canonical object's largest side (the backbone's training normalisation, 0.9).
        default_up: gravity up in camera axes when the capture has none.
        trim: quantile trimmed off each side of the measured points' box (stray points).
    """

    extent: float = 0.9
    default_up: tuple[float, float, float] = DEFAULT_UP
    trim: float = 0.005

    def __post_init__(self) -> None:
        """Refuse settings that leave no frame."""
        if not 0 < self.extent <= 1:
            raise ValueError(f"extent={self.extent!r}: must be in (0, 1]")
        if not 0 <= self.trim < 0.5:
            raise ValueError(f"trim={self.trim!r}: must be in [0, 0.5) (a quantile trimmed off each side)")
        up = np.asarray(self.default_up, dtype=float)
        if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
            raise ValueError(f"default_up={list(self.default_up)!r}: must be 3 finite numbers, not all zero "
                             "(gravity up in OpenCV camera axes)")


@dataclass(frozen=True)
class ObjectFrame:
    """A similarity from the canonical cube to the camera frame, and where its up came from.

    Fields:
        object_to_camera: (4, 4) p_cam = s R p_can + t.
        up: (3,) unit gravity up in camera axes (R's third column).
        up_source: "camera.json", or the note saying the default was used.
    """

    object_to_camera: np.ndarray
    up: np.ndarray
    up_source: str

    @property
    def scale(self) -> float:
        """s: metres per canonical unit."""
        return float(np.cbrt(np.linalg.det(self.object_to_camera[:3, :3])))

    @property
    def rotation(self) -> np.ndarray:
        """R: canonical axes as columns in camera axes."""
        return self.object_to_camera[:3, :3] / self.scale

    @property
    def translation(self) -> np.ndarray:
        """t: the canonical origin (the object's box centre) in the camera frame."""
        return self.object_to_camera[:3, 3].copy()

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """Canonical points (N, 3) in the camera frame."""
        return points @ self.object_to_camera[:3, :3].T + self.object_to_camera[:3, 3]

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) in the canonical frame."""
        return (points - self.object_to_camera[:3, 3]) @ self.rotation / self.scale

    def seen_from(self, camera_to_reference: np.ndarray) -> "ObjectFrame":
        """The same frame as seen from another camera, given that camera's rigid map into this
        frame's camera (up rotated with it)."""
        to_other = np.linalg.inv(camera_to_reference)
        return ObjectFrame(to_other @ self.object_to_camera, to_other[:3, :3] @ self.up, self.up_source)

    def capture_camera(self, K: np.ndarray, width: int, height: int) -> Camera:
        """The capture's camera in the canonical frame: the same image of the scaled scene."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation.T
        pose[:3, 3] = self.to_canonical(np.zeros((1, 3)))[0]
        return Camera(np.asarray(K, np.float64).copy(), pose, width, height)

    def scaled_about_camera(self, factor: float) -> "ObjectFrame":
        """The frame scaled by ``factor`` about the camera centre (the same image, every depth
        times ``factor``)."""
        T = self.object_to_camera.copy()
        T[:3] *= factor
        return ObjectFrame(T, self.up, self.up_source)

    def scaled_about_centre(self, factor: float) -> "ObjectFrame":
        """The frame scaled by ``factor`` about the object's centre (its translation kept)."""
        T = self.object_to_camera.copy()
        T[:3, :3] *= factor
        return ObjectFrame(T, self.up, self.up_source)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {"object_to_camera": self.object_to_camera.tolist(), "scale": self.scale, "up": self.up.tolist(),
                "up_source": self.up_source}

    @classmethod
    def from_dict(cls, data: dict) -> "ObjectFrame":
        """Inverse of `to_dict`."""
        return cls(np.asarray(data["object_to_camera"], np.float64), np.asarray(data["up"], np.float64),
                   str(data["up_source"]))


def resolve_up(up: np.ndarray | None, settings: FrameSettings) -> tuple[np.ndarray, str]:
    """The capture's unit up and "camera.json", or the default and a note saying so."""
    if up is not None:
        return np.asarray(up, np.float64) / np.linalg.norm(up), UP_FROM_CAPTURE
    default = np.asarray(settings.default_up, np.float64)
    return default / np.linalg.norm(default), UP_DEFAULT_NOTE


def silhouette_points(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (M, 3) of the mask pixels without a depth reading, each on its ray at
    the depth of the nearest (in the image) measured mask pixel; none when nothing is measured."""
    measured = mask & (depth > 0)
    missing = mask & ~measured
    if not measured.any() or not missing.any():
        return np.zeros((0, 3))
    _, (rows, cols) = ndimage.distance_transform_edt(~measured, return_indices=True)
    filled = np.where(missing, depth[rows, cols], 0.0)
    return backproject(filled, Camera(np.asarray(K, np.float64), np.eye(4), depth.shape[1], depth.shape[0]))[0]


def gravity_rotation(up: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """R (columns: canonical x, y, z in camera axes): z = up, x = the horizontal direction from
    ``centre`` (camera frame) towards the camera; when the camera looks straight along up, x is
    the camera's own y axis made horizontal (then its x axis)."""
    z = up / np.linalg.norm(up)
    for toward in (-centre, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        x = toward - (toward @ z) * z
        if np.linalg.norm(x) > 1e-6 * max(1.0, float(np.linalg.norm(toward))):
            break
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _similarity(rotation: np.ndarray, lo: np.ndarray, hi: np.ndarray, extent: float) -> np.ndarray:
    """The similarity whose canonical cube holds the box [lo, hi] (rotated axes, metres) centred,
    its largest side ``extent``."""
    T = np.eye(4)
    T[:3, :3] = rotation * (float(np.max(hi - lo)) / extent)
    T[:3, 3] = rotation @ ((lo + hi) / 2)
    return T


def _trimmed_box(points: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis quantiles ``trim`` and 1 - ``trim`` of (N, 3) points."""
    return np.quantile(points, trim, axis=0), np.quantile(points, 1 - trim, axis=0)


def _front_filled_box(local: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """The trimmed box of one view's points with the unseen depth along x (towards the camera)
    taken as the larger of the seen x extent and the lateral y extent, back from the front."""
    lo, hi = _trimmed_box(local, trim)
    depth = max(hi[0] - lo[0], hi[1] - lo[1])
    lo[0] = hi[0] - depth
    return lo, hi


def _fitted(points: np.ndarray, up: np.ndarray, centre: np.ndarray, box, extent: float) -> np.ndarray:
    """The similarity of ``box`` (a function of rotated points) fitted twice: the rotation of
    ``centre``, then the rotation of the first fit's centre."""
    for _ in range(2):
        rotation = gravity_rotation(up, centre)
        lo, hi = box(points @ rotation)
        T = _similarity(rotation, lo, hi, extent)
        centre = T[:3, 3]
    return T


def initial_frame(points: np.ndarray, up: np.ndarray | None, settings: FrameSettings = FrameSettings(),
                  front_filled: bool = True) -> ObjectFrame:
    """The frame of measured camera-frame points (N, 3) (module docstring); with several views
    (``front_filled`` False) the back was seen, and the box is the points' trimmed box."""
    if len(points) < 4 or not np.isfinite(points).all():
        raise ValueError(f"a frame needs at least 4 finite measured points, got {len(points)}")
    unit_up, source = resolve_up(up, settings)
    box = _front_filled_box if front_filled else _trimmed_box
    T = _fitted(points, unit_up, np.median(points, axis=0), lambda q: box(q, settings.trim), settings.extent)
    return ObjectFrame(T, unit_up, source)


def refined_frame(frame: ObjectFrame, points: np.ndarray, occupied: np.ndarray,
                  settings: FrameSettings = FrameSettings()) -> ObjectFrame:
    """The frame of the object's points (N, 3, camera frame) together with a reconstruction's
    occupied voxel centres (M, 3, canonical in ``frame``): their joint box, the points trimmed
    (a voxel the surface passes through has its centre within half a voxel of it, so the
    centres' box is the surface's, unbiased); ``frame`` when nothing is occupied."""
    if len(occupied) == 0:
        return frame
    shape = frame.to_camera(occupied)

    def box(local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The joint box of the rotated points and voxel centres."""
        lo, hi = _trimmed_box(local[: len(points)], settings.trim)
        voxels = local[len(points):]
        return np.minimum(lo, voxels.min(axis=0)), np.maximum(hi, voxels.max(axis=0))

    T = _fitted(np.concatenate([points, shape]), frame.up, frame.translation, box, settings.extent)
    return ObjectFrame(T, frame.up, frame.up_source)
