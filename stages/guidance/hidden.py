"""Hidden cavities: free space of a guided sample that no ray saw and that the observations enclose.

The ray likelihood constrains only what the rays crossed and where they stopped; space behind
every observed surface is left to the prior. A prior that has learnt hollow kinds (cups, mugs,
bowls) can therefore keep a closed cavity inside a shape whose outside the observations fix,
and its inner wall counts as surface for every metric that samples the mesh. A voxel belongs
to a *hidden cavity* when

- the sample calls it free (logit <= threshold),
- no observed ray crossed it (neither a surface ray before its surface voxel nor a
  background half-line),
- its free, unseen component does not reach the grid's boundary (at one view the space
  behind the object is unseen too, but it stays open to the boundary, so it is kept),
- it lies at least ``depth`` voxels (Euclidean, voxel centres) from every seen-free voxel, so
  the unseen rim of a cavity that the rays did look into (a mug's inner corners) is kept, and
- the sample's own occupancy bounds it in at least ``enclosure`` of the six axis directions:
  walking from the voxel along the direction, the first voxel that is not unseen free space
  is occupied (not seen free, not off the grid). A closed cavity is bounded on every side; the
  unseen pocket under a chair's seat is bounded only from above, and is kept.

It applies only when the rays come from at least ``min_views`` distinct origins (camera
centres): the argument is the visual hull's, which needs views around the object; from one
view a shelf's compartments, open away from the camera, would read as cavities.

A *closed void* is stricter and needs no views around the object: free space of the sample
that its own occupancy seals off completely (its free component, seen or not, 6-connected,
does not reach the grid's boundary) and that no ray saw. A compartment the sample leaves open
reaches the boundary through its opening, so only bubbles of the sample qualify. Off by
default: on validation objects the bubbles a prior seals at one or two views are mostly true
pockets (a shelf's, a mug's) whose openings no ray looked at, and filling them removes true
surface (docs/guidance.md).

Filling sets those voxels occupied. It never touches a voxel a ray saw, so it cannot
contradict an observation. The defaults were chosen on validation objects (docs/guidance.md).
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import scipy.ndimage as ndimage
import torch

from stages.guidance.likelihoods import Rays, flat_cells
from stages.guidance.ray_likelihood import traverse_halflines, traverse_segments

FILL_MARGIN = 5.0
"""Filled voxels get the logit ``threshold + FILL_MARGIN`` (well inside the level set)."""


SEEN_FREE_KEPT = 256
"""Seen-free grids a process keeps (32 KB each at 32^3): a sweep's rows decode the same objects'
rays again, and the traversal is 0.27 s of an object's fill at five views."""
_SEEN_FREE: OrderedDict[str, np.ndarray] = OrderedDict()


def rays_digest(rays: Rays, resolution: int) -> str:
    """A digest of the rays' tensors (shapes and values) and the grid's resolution."""
    digest = hashlib.blake2b(str(resolution).encode(), digest_size=16)
    tensors = (rays.origins, rays.points) + ((rays.background_origins, rays.background_dirs) if rays.has_background else ())
    for tensor in tensors:
        digest.update(repr(tuple(tensor.shape)).encode())
        digest.update(tensor.contiguous().numpy().tobytes())
    return digest.hexdigest()


def seen_free(rays: Rays, resolution: int) -> np.ndarray:
    """Bool (R, R, R): voxels some observed ray crossed as free space (surface rays up to, not
    including, their surface voxel; background half-lines everywhere they cross the cube). The
    last :data:`SEEN_FREE_KEPT` grids are kept by :func:`rays_digest` and returned as copies."""
    key = rays_digest(rays, resolution)
    grid = _SEEN_FREE.pop(key, None)
    if grid is None:
        grid = _crossed_free(rays, resolution)
    _SEEN_FREE[key] = grid
    while len(_SEEN_FREE) > SEEN_FREE_KEPT:
        _SEEN_FREE.popitem(last=False)
    return grid.copy()


def _crossed_free(rays: Rays, resolution: int) -> np.ndarray:
    """:func:`seen_free`'s grid, traversed."""
    crossed, _ = traverse_segments(rays.origins, rays.points, resolution, flat_cells(rays.points, resolution))
    if rays.has_background:
        background, _, _ = traverse_halflines(rays.background_origins, rays.background_dirs, resolution)
        crossed = crossed + background
    return (crossed > 0).reshape((resolution,) * 3).numpy()


def _off_boundary(mask: np.ndarray) -> np.ndarray:
    """The voxels of ``mask`` whose 6-connected component does not reach the grid's six faces."""
    labels, _ = ndimage.label(mask)
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    return mask & ~np.isin(labels, np.unique(np.concatenate([f.ravel() for f in faces])))


def _bounded_along(occupied: np.ndarray, seen: np.ndarray, axis: int, reverse: bool) -> np.ndarray:
    """Per voxel: walking along ``axis`` (towards lower indices when ``reverse``), is the first
    voxel after it that is neither free-and-unseen occupied?"""
    occ, vis = np.moveaxis(occupied, axis, 0), np.moveaxis(seen & ~occupied, axis, 0)
    order = range(occ.shape[0]) if reverse else range(occ.shape[0] - 1, -1, -1)
    bounded = np.zeros(occ.shape, bool)
    blocker_is_occupied = np.zeros(occ.shape[1:], bool)
    for i in order:
        bounded[i] = blocker_is_occupied
        blocker_is_occupied = np.where(occ[i], True, np.where(vis[i], False, blocker_is_occupied))
    return np.moveaxis(bounded, 0, axis)


def enclosing_directions(occupied: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Int (R, R, R): in how many of the six axis directions the occupancy bounds each voxel
    (module docstring; off the grid counts as open)."""
    return sum(_bounded_along(occupied, seen, axis, reverse).astype(np.int8)
               for axis in range(3) for reverse in (False, True))


def hidden_cavities(logits: np.ndarray, seen: np.ndarray, threshold: float, depth: float,
                    enclosure: int) -> np.ndarray:
    """Bool (R, R, R): the free voxels of ``logits`` in hidden cavities (module docstring) given
    the seen-free voxels ``seen``."""
    if logits.shape != seen.shape:
        raise ValueError(f"logits {logits.shape} and seen-free mask {seen.shape} differ in shape")
    occupied = logits > threshold
    enclosed = _off_boundary(~occupied & ~seen)
    if not enclosed.any():
        return enclosed
    distance = ndimage.distance_transform_edt(~seen) if seen.any() else np.full(seen.shape, np.inf)
    return enclosed & (distance >= depth) & (enclosing_directions(occupied, seen) >= enclosure)


def closed_voids(logits: np.ndarray, seen: np.ndarray, threshold: float) -> np.ndarray:
    """Bool (R, R, R): the free voxels of ``logits`` whose free component (6-connected) does not
    reach the grid's boundary, less the seen-free voxels ``seen`` (module docstring)."""
    if logits.shape != seen.shape:
        raise ValueError(f"logits {logits.shape} and seen-free mask {seen.shape} differ in shape")
    return _off_boundary(logits <= threshold) & ~seen


def viewpoints(rays: Rays) -> int:
    """How many distinct origins (camera centres) the observed rays start from. A view's rays are
    stored one after another and share its origin, so the rows equal to the one before are
    dropped first (the same set of rows, a handful left); ``torch.unique`` over every ray's row
    took 0.27 s of an object's 0.56 s fill at five views."""
    origins = torch.cat([rays.origins] + ([rays.background_origins] if rays.has_background else []))
    changes = torch.ones(len(origins), dtype=torch.bool)
    changes[1:] = (origins[1:] != origins[:-1]).any(dim=1)
    return int(torch.unique(origins[changes], dim=0).shape[0])


def fill_hidden(logits: np.ndarray, rays: Rays, threshold: float, depth: float, enclosure: int,
                min_views: int, closed: bool = False) -> tuple[np.ndarray, int]:
    """``logits`` (R, R, R) with its hidden cavities filled (set to threshold + FILL_MARGIN), and
    how many voxels were filled. ``depth`` <= 0, or rays from fewer than ``min_views``
    origins, fill no hidden cavity; ``closed`` also fills the closed voids, at any number of views."""
    if not 0 <= enclosure <= 6:
        raise ValueError(f"enclosure counts axis directions: 0 to 6, got {enclosure}")
    cavities_apply = depth > 0 and viewpoints(rays) >= min_views
    if not (cavities_apply or closed):
        return logits, 0
    seen = seen_free(rays, logits.shape[0])
    cavities = np.zeros(logits.shape, bool)
    if cavities_apply:
        cavities |= hidden_cavities(logits, seen, threshold, depth, enclosure)
    if closed:
        cavities |= closed_voids(logits, seen, threshold)
    filled = logits.copy()
    filled[cavities] = np.float32(threshold + FILL_MARGIN)
    return filled, int(cavities.sum())
