"""The conditioning view of a capture: the photo as the backbone's training views framed objects.

The backbone was trained on square views from orbit cameras looking at the object's centre
(no roll, canonical z up) at `distance` with focal `focal` for `size` pixels, the object on
white. The virtual camera keeps the capture camera's centre (so the photo maps into it exactly,
by the homography H = K_capture R K_virtual^-1 of a pure rotation and zoom), looks at the
estimated object centre with the training cameras' orientation, and zooms to the training
framing: its focal is `focal` x (its distance to the centre, in canonical units) / `distance`,
so the object spans as many pixels as in training wherever it stood. The backbone is
conditioned on that camera's K and pose in the canonical frame, which are exact.

The view's depth feeds the guidance rays (stages.observations.from_views): each measured point
is splatted into the virtual pixel its ray crosses (the nearest point per pixel; its z in the
virtual camera, so it moves sideways by at most half a pixel onto the pixel's centre ray);
pixels outside the warped mask that the capture saw are 0 (no object: free-space rays); pixels
inside the mask without a point, and pixels the capture did not see, are NaN (unknown: neither
a point nor free space).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages.capture.frame import ObjectFrame
from stages.rendering.cameras import CUBE_HALF_DIAGONAL, Camera, look_at

WHITE = 255.0


@dataclass(frozen=True)
class ViewSettings:
    """The training framing the virtual view reproduces.

    Fields:
        size: the square view's side in pixels (a multiple of the backbone's 64).
        focal: the training cameras' focal length for `size` pixels.
        distance: the training cameras' distance to the object's centre (canonical units).
    """

    size: int = 256
    focal: float = 280.0
    distance: float = 1.6

    def __post_init__(self) -> None:
        """Refuse sizes the backbone cannot take, non-positive optics, and a framing whose camera
        would stand inside the object's cube (the training cameras stood outside it)."""
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 64 or self.size % 64:
            raise ValueError(f"size={self.size!r}: must be a positive multiple of 64 (the backbone's input side)")
        if not np.isfinite(self.focal) or not self.focal > 0:
            raise ValueError(f"focal={self.focal!r}: must be a positive number of pixels")
        if not np.isfinite(self.distance) or not self.distance > CUBE_HALF_DIAGONAL:
            raise ValueError(f"distance={self.distance!r}: must exceed {CUBE_HALF_DIAGONAL:.3f}, the canonical cube's "
                             "half-diagonal (the training cameras' distance to the object's centre, outside its cube)")


@dataclass
class ConditioningView:
    """One capture seen by the virtual camera.

    Fields:
        rgb: (S, S, 3) uint8 photo warped in, the object on white outside the mask.
        mask: (S, S) bool warped mask (bilinear weight >= 0.5).
        depth: (S, S) float32 z-depth in the virtual camera's canonical units: > 0 a measured point,
            0 free (no object), NaN unknown.
        camera: the virtual camera in the canonical frame.
        to_capture: (3, 3) rotation of virtual camera axes into capture camera axes.
        homography: (3, 3) virtual pixel coordinates -> capture pixel coordinates.
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    camera: Camera
    to_capture: np.ndarray
    homography: np.ndarray


def virtual_camera(frame: ObjectFrame, settings: ViewSettings = ViewSettings()) -> tuple[Camera, np.ndarray]:
    """The virtual camera (canonical frame) and the rotation of its axes into the capture camera's."""
    eye = frame.to_canonical(np.zeros((1, 3)))[0]
    focal = settings.focal * float(np.linalg.norm(eye)) / settings.distance
    K = np.array([[focal, 0.0, settings.size / 2], [0.0, focal, settings.size / 2], [0.0, 0.0, 1.0]])
    pose = look_at(eye)
    return Camera(K, pose, settings.size, settings.size), frame.rotation @ pose[:3, :3]


def homography(K_capture: np.ndarray, to_capture: np.ndarray, K_virtual: np.ndarray) -> np.ndarray:
    """H mapping homogeneous virtual pixel coordinates to capture pixel coordinates (same centre)."""
    return K_capture @ to_capture @ np.linalg.inv(K_virtual)


def pixel_centres(size: int) -> np.ndarray:
    """(size, size, 3) homogeneous pixel-centre coordinates (x = col + 0.5, y = row + 0.5, 1)."""
    rows, cols = np.indices((size, size))
    return np.stack([cols + 0.5, rows + 0.5, np.ones((size, size))], axis=-1)


def map_pixels(H: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capture coordinates (x, y) of every virtual pixel centre, and whether its ray points forward."""
    mapped = pixel_centres(size) @ H.T
    forward = mapped[..., 2] > 1e-12
    w = np.where(forward, mapped[..., 2], 1.0)
    return mapped[..., 0] / w, mapped[..., 1] / w, forward


def warp(image: np.ndarray, H: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (size, size, C) of an (h, w, C) image at the virtual pixels' capture
    coordinates (0 outside), and which virtual pixels land inside the image."""
    x, y, forward = map_pixels(H, size)
    h, w = image.shape[:2]
    inside = forward & (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
    coords = [y - 0.5, x - 0.5]
    channels = [ndimage.map_coordinates(image[..., c].astype(np.float64), coords, order=1, mode="nearest")
                for c in range(image.shape[2])]
    return np.where(inside[..., None], np.stack(channels, axis=-1), 0.0), inside


def splat_depth(points: np.ndarray, to_capture: np.ndarray, K_virtual: np.ndarray, size: int,
                scale: float) -> np.ndarray:
    """(size, size) z-depth in canonical units of camera-frame points (N, 3) splatted into the
    virtual camera (the nearest per pixel), NaN where no point lands."""
    local = points @ to_capture
    z = local[:, 2]
    cols = np.floor(K_virtual[0, 0] * local[:, 0] / z + K_virtual[0, 2]).astype(np.int64)
    rows = np.floor(K_virtual[1, 1] * local[:, 1] / z + K_virtual[1, 2]).astype(np.int64)
    ok = (z > 0) & (cols >= 0) & (cols < size) & (rows >= 0) & (rows < size)
    depth = np.full(size * size, np.inf)
    np.minimum.at(depth, rows[ok] * size + cols[ok], z[ok] / scale)
    return np.where(np.isfinite(depth), depth, np.nan).reshape(size, size)


def conditioning_view(rgb: np.ndarray, mask: np.ndarray, points: np.ndarray, K: np.ndarray, frame: ObjectFrame,
                      settings: ViewSettings = ViewSettings()) -> ConditioningView:
    """The capture's photo (H, W, 3), object mask (H, W) and measured camera-frame points (N, 3)
    seen by the virtual camera of ``frame`` (module docstring)."""
    camera, to_capture = virtual_camera(frame, settings)
    H = homography(K, to_capture, camera.K)
    colour, inside = warp(rgb, H, settings.size)
    alpha = warp(mask.astype(np.float64)[..., None], H, settings.size)[0][..., 0]
    composite = alpha[..., None] * colour + (1 - alpha[..., None]) * WHITE
    warped_mask = alpha >= 0.5
    splat = splat_depth(points, to_capture, camera.K, settings.size, frame.scale)
    depth = np.where(np.isfinite(splat), splat, np.where(inside & ~warped_mask, 0.0, np.nan))
    return ConditioningView(np.clip(np.round(composite), 0, 255).astype(np.uint8), warped_mask,
                            depth.astype(np.float32), camera, to_capture, H)
