"""Pinhole cameras in the canonical object frame.

Convention (used by every module of the project): cameras are OpenCV-style, x right,
y down, z forward; ``cam_to_world`` maps camera coordinates to the canonical frame
([-0.5, 0.5]^3, z up). Intrinsics ``K`` are 3x3 with pixel centres at integer + 0.5.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """One calibrated view: intrinsics, pose and image size."""

    K: np.ndarray
    cam_to_world: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """Camera centre in the canonical frame."""
        return self.cam_to_world[:3, 3].copy()

    @property
    def world_to_cam(self) -> np.ndarray:
        """Inverse pose (canonical -> camera)."""
        return rigid_inverse(self.cam_to_world)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to (width, height)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Camera(K, self.cam_to_world.copy(), width, height)

    def to_dict(self) -> dict:
        """JSON-serialisable form."""
        return {"K": self.K.tolist(), "cam_to_world": self.cam_to_world.tolist(),
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        """Inverse of :meth:`to_dict`; validates the intrinsics and that the pose is rigid."""
        K = np.asarray(d["K"], dtype=np.float64)
        check_intrinsics(K)
        pose = np.asarray(d["cam_to_world"], dtype=np.float64)
        check_rigid(pose)
        return cls(K, pose, int(d["width"]), int(d["height"]))


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])

POSE_MISREADINGS = (
    ("in OpenGL / Blender camera axes (y up, z backward)", "negate the second and third columns of cam_to_world",
     lambda pose: pose @ _FLIP_YZ),
    ("as world-to-camera", "invert cam_to_world", rigid_inverse),
    ("as world-to-camera in OpenGL / Blender camera axes", "invert cam_to_world, then negate its second and third "
     "columns", lambda pose: rigid_inverse(pose) @ _FLIP_YZ),
)
"""The common ways a user's cam_to_world is given wrongly, for the advice of a refusal: (how the
poses would then read, the mend, the pose so read). Blender and NeRF write OpenGL camera axes;
many tools store world-to-camera matrices."""


def check_rigid(T: np.ndarray, tol: float = 1e-4) -> None:
    """Raise ValueError unless T is a finite 4x4 rigid transform (rotation, det +1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"camera pose must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol:
        raise ValueError("camera pose is not a rigid transform (rotation part not orthonormal with det +1)")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError("camera pose last row must be [0, 0, 0, 1]")


def check_intrinsics(K: np.ndarray) -> None:
    """Raise ValueError unless K is a finite pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    with positive focal lengths: a zero, negative or NaN focal length would otherwise back-project
    every pixel to infinity or mirror the image, and a transposed K would put the principal point
    in the last row."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f'"K" must be 3x3, got shape {K.shape}')
    if not np.all(np.isfinite(K)):
        raise ValueError(f'"K" has non-finite entries: {K.tolist()}')
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f'"K" focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}')
    if not np.array_equal(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise ValueError(f'"K" must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (is it transposed?), got {K.tolist()}')
    if K[0, 1] != 0:
        raise ValueError(f'"K" has skew {K[0, 1]}: not supported')


CUBE_HALF_DIAGONAL = float(np.sqrt(3) / 2)
"""The canonical cube's half-diagonal: a camera nearer the origin than this may stand inside the cube."""
PRINCIPAL_POINT_MARGIN = 0.5
"""The principal point may lie outside the image by at most this fraction of its width/height."""


def check_principal_point(K: np.ndarray, width: int, height: int) -> None:
    """Raise ValueError unless the principal point lies within the image grown by
    PRINCIPAL_POINT_MARGIN on each side (a K written for another image size fails here)."""
    m = PRINCIPAL_POINT_MARGIN
    cx, cy = K[0, 2], K[1, 2]
    if not (-m * width <= cx <= (1 + m) * width and -m * height <= cy <= (1 + m) * height):
        raise ValueError(f"principal point ({cx}, {cy}) is far outside the {width}x{height} image "
                         "(is K for another image size?)")


def intrinsics(width: int, height: int, focal: float) -> np.ndarray:
    """Pinhole intrinsics with the principal point at the image centre."""
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray = np.zeros(3), up: np.ndarray = np.array([0, 0, 1.0])) -> np.ndarray:
    """OpenCV cam_to_world for a camera at ``eye`` looking at ``target`` with z up."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-8:
        right = np.cross(forward, np.array([0, 1.0, 0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, eye
    return T


def orbit_camera(azimuth_deg: float, elevation_deg: float, distance: float,
                 width: int = 256, height: int = 256, focal: float = 280.0) -> Camera:
    """Camera on a sphere around the origin (azimuth from +x towards +y, elevation above z=0)."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Camera(intrinsics(width, height, focal), look_at(eye), width, height)


def view_direction(camera: Camera) -> np.ndarray:
    """Unit vector from the origin to the camera centre (the view's direction)."""
    c = camera.center
    return c / np.linalg.norm(c)


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two direction vectors."""
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer pixel columns, rows and camera z-depth of canonical points (no bounds check)."""
    pc = points @ camera.world_to_cam[:3, :3].T + camera.world_to_cam[:3, 3]
    z = np.maximum(pc[:, 2], 1e-6)
    u = np.floor(camera.K[0, 0] * pc[:, 0] / z + camera.K[0, 2]).astype(int)
    v = np.floor(camera.K[1, 1] * pc[:, 1] / z + camera.K[1, 2]).astype(int)
    return u, v, z


def backproject(depth: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Canonical-frame points of pixels with depth > 0 (metric z-depth) and their pixel indices.

    Returns (points (N,3), pixel_index (N,2) as (row, col)).
    """
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols].astype(np.float64)
    u, v = cols + 0.5, rows + 0.5
    K = camera.K
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    pc = np.stack([x, y, z, np.ones_like(z)], axis=1)
    pw = pc @ camera.cam_to_world.T
    return pw[:, :3], np.stack([rows, cols], axis=1)
