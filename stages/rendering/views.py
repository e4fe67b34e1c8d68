"""Turning rendered (or user-supplied) RGB-D views into model inputs and point clouds."""
from __future__ import annotations

import numpy as np

from stages.rendering.cameras import Camera


def pointmap_from_depth(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Per-pixel canonical XYZ (H,W,3) from metric z-depth; NaN where depth is 0 or invalid."""
    H, W = depth.shape
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    K = camera.K
    z = depth.astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    pw = pc @ camera.cam_to_world[:3, :3].T + camera.cam_to_world[:3, 3]
    pw[~(np.isfinite(z) & (z > 0))] = np.nan
    return pw.astype(np.float32)


def downsample_view(rgb: np.ndarray, mask: np.ndarray, depth: np.ndarray, camera: Camera,
                    size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, Camera]:
    """Area-average RGB and mask to size x size; the pointmap keeps exact surface points
    (one full-resolution pixel per block, NaN where that pixel saw nothing)."""
    H, W = depth.shape
    f = H // size
    if H != W or H % size:
        raise ValueError(f"view of {H}x{W} cannot be reduced to {size}x{size}")
    small_rgb = rgb.reshape(size, f, size, f, 3).mean(axis=(1, 3)) / 255.0
    small_mask = mask.reshape(size, f, size, f).mean(axis=(1, 3))
    pointmap = pointmap_from_depth(depth, camera)[f // 2::f, f // 2::f]
    return small_rgb.astype(np.float32), small_mask.astype(np.float32), pointmap, camera.scaled(size, size)
