"""Signed-distance primitives for procedural objects (numpy, vectorised over points).

An object is a list of :class:`Part`; its solid is the union of the parts, each part
optionally carving others (``carve=True`` subtracts it). Distances are in the part's own
units; the object is normalised into the canonical cube after meshing.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """Rotation matrix from Euler angles in degrees (applied x, then y, then z)."""
    return _rot("z", z) @ _rot("y", y) @ _rot("x", x)


@dataclass
class Part:
    """One primitive: kind, size parameters, pose, colour, stripe texture, carve flag."""

    kind: str
    size: tuple
    center: tuple = (0.0, 0.0, 0.0)
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    color: tuple = (0.6, 0.6, 0.6)
    stripes: float = 0.0
    carve: bool = False

    def local(self, p: np.ndarray) -> np.ndarray:
        """Points in the part's own frame."""
        return (p - np.asarray(self.center)) @ self.rot

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance of world points (N,3) to this part."""
        return SDF[self.kind](self.local(p), *self.size)

    def radius(self) -> float:
        """Bounding radius around the centre (for meshing bounds)."""
        return float(np.linalg.norm(np.asarray(self.size, dtype=float)[:3])) + 1e-3


def sd_box(q: np.ndarray, hx: float, hy: float, hz: float, r: float = 0.0) -> np.ndarray:
    """Box with half extents (hx, hy, hz) and edge rounding r."""
    d = np.abs(q) - (np.array([hx, hy, hz]) - r)
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0) - r


def sd_cylinder(q: np.ndarray, radius: float, half_height: float, _unused: float = 0.0) -> np.ndarray:
    """Cylinder along the local z axis."""
    d = np.stack([np.linalg.norm(q[:, :2], axis=1) - radius, np.abs(q[:, 2]) - half_height], axis=1)
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)


def sd_ellipsoid(q: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Ellipsoid with semi-axes (a, b, c) (bound-corrected approximation)."""
    r = np.array([a, b, c])
    k0 = np.linalg.norm(q / r, axis=1)
    k1 = np.linalg.norm(q / (r * r), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def sd_torus(q: np.ndarray, major: float, minor: float, _unused: float = 0.0) -> np.ndarray:
    """Torus in the local xy plane."""
    ring = np.linalg.norm(q[:, :2], axis=1) - major
    return np.sqrt(ring ** 2 + q[:, 2] ** 2) - minor


def sd_cone(q: np.ndarray, r_bottom: float, r_top: float, half_height: float) -> np.ndarray:
    """Truncated cone along local z (radius r_bottom at -h, r_top at +h); approximate."""
    h = half_height
    frac = np.clip((q[:, 2] + h) / (2 * h), 0, 1)
    radius = r_bottom + (r_top - r_bottom) * frac
    slope = np.sqrt(1 + ((r_bottom - r_top) / (2 * h)) ** 2)
    side = (np.linalg.norm(q[:, :2], axis=1) - radius) / slope
    cap = np.abs(q[:, 2]) - h
    d = np.stack([side, cap], axis=1)
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)


SDF = {"box": sd_box, "cylinder": sd_cylinder, "ellipsoid": sd_ellipsoid, "torus": sd_torus, "cone": sd_cone}


def union_sdf(parts: list[Part], p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of the object and, per point, the index of the nearest solid part."""
    solid = [i for i, part in enumerate(parts) if not part.carve]
    dists = np.stack([parts[i].sdf(p) for i in solid], axis=1)
    nearest = np.asarray(solid)[dists.argmin(axis=1)]
    d = dists.min(axis=1)
    for part in parts:
        if part.carve:
            d = np.maximum(d, -part.sdf(p))
    return d, nearest
