"""Ray-consistent observation likelihood over an occupancy-logit grid.

Implements the energy of the paper's section "Ray-Consistent Observation Likelihood":
an observed ray r whose surface lies in voxel s_r, after crossing the voxels F_r, has
likelihood pi(s_r) * prod_{v in F_r} (1 - pi(v)) with pi = sigmoid(logit). Summing the
negative log over rays only needs, per voxel, how many rays end in it (``hit_counts``)
and how many rays cross it before their surface (``free_counts``), so the rays are
traversed once (:meth:`RayObservations.from_points`) and the energy costs
O(#voxels touched by any ray) per evaluation (:func:`ray_nll`).

Conventions: canonical object frame is the cube [-0.5, 0.5]^3 (z up); voxel i of a grid
of resolution R spans [i / R - 0.5, (i + 1) / R - 0.5) per axis (centre (i + 0.5) / R -
0.5); grid tensor dims (-3, -2, -1) are axes (x, y, z), so the flat index of voxel
(i, j, k) is i * R^2 + j * R + k.

Traversal rule (exact 3D DDA, Amanatides-Woo, all rays in lockstep): a voxel belongs to a
segment when the segment overlaps the voxel's open box with positive length; F_r is every
such voxel except s_r (when the segment enters s_r, s_r is its last voxel, so nothing after
the surface is counted). Plane crossings at the same ray parameter (up to TIE_TOL: an edge
or a corner, even when rounding separates them by a few ulps) advance all those axes in one
step, so voxels touched only at an edge or a corner are not counted. Degenerate rules:
a ray lying exactly in a grid plane takes the voxels on the positive side of that plane
(floor rule; a ray in the cube's face x = 0.5, or y, z, therefore touches nothing); a
surface point exactly on a voxel face belongs to the voxel on its positive side (floor),
clamped into the grid for points on the cube's upper faces.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx

ArrayLike = np.ndarray | torch.Tensor

REDUCTIONS = ("sum", "mean", "per_ray")
TERMS = ("both", "occupancy", "free")
DENSE_FRACTION = 0.1
"""Above this fraction of active voxels, batched observations keep dense count grids instead of
the active voxels' lists."""
LAYOUTS = ("auto", "dense", "sparse")
TIE_TOL = 1e-9
"""Ray-parameter tolerance of the traversal (t runs over [0, 1] along a surface segment,
over world length along a background ray): plane crossings closer than this are one
crossing (an edge or corner), and overlaps shorter than this are not counted."""


def _as_rays(x: ArrayLike, name: str) -> torch.Tensor:
    """Float64 CPU tensor of shape (N, 3) (a single (3,) vector broadcasts later)."""
    t = torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x)
    t = t.detach().to(device="cpu", dtype=torch.float64)
    if t.shape[-1] != 3 or t.dim() not in (1, 2):
        raise ValueError(f"{name} must have shape (N, 3) or (3,), got {tuple(t.shape)}")
    return t.reshape(-1, 3)


def paired_rays(starts: ArrayLike, rows: ArrayLike, starts_name: str,
                 rows_name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) rows and their (N, 3) or shared (1, 3) starts, as float64 tensors."""
    starts_t, rows_t = _as_rays(starts, starts_name), _as_rays(rows, rows_name)
    if starts_t.shape[0] not in (1, rows_t.shape[0]):
        raise ValueError(f"{starts_name} ({starts_t.shape[0]}) and {rows_name} ({rows_t.shape[0]}) "
                         "differ in length")
    return starts_t, rows_t


def _axis_params(u0: torch.Tensor, du: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-axis (step, inv, offset) with crossing time T(plane) = plane * inv + offset.

    Layout is (3, N) (one contiguous row per axis). Every crossing time of the module
    (cube entry/exit, DDA steps) is evaluated with this one formula, so the traversal
    never leaves the interval computed by :func:`_slab_interval`. Axes with du = 0 never
    cross a plane: inv = 0 and offset = +inf.
    """
    step = torch.sign(du)
    moving = step != 0
    inv = torch.where(moving, 1.0 / du, 0.0)
    offset = torch.where(moving, -u0 * inv, math.inf)
    return step, inv, offset


def _slab_interval(u0: torch.Tensor, inv: torch.Tensor, offset: torch.Tensor,
                   resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray-parameter interval [t_in, t_out] of u0 + t * du inside the grid box [0, R]^3.

    Coordinates are in voxel units, tensors (3, N). An axis with du = 0 keeps the ray
    inside its slab when 0 <= u0 < R (the floor rule for rays lying in a grid plane),
    otherwise the interval is empty (t_in = +inf).
    """
    moving = inv != 0
    t_lo = offset
    t_hi = torch.addcmul(offset, torch.full_like(inv, float(resolution)), inv)
    t_near = torch.where(moving, torch.minimum(t_lo, t_hi), -math.inf)
    t_far = torch.where(moving, torch.maximum(t_lo, t_hi), math.inf)
    inside = (u0 >= 0) & (u0 < resolution)
    t_near = torch.where(moving | inside, t_near, math.inf)
    return t_near.max(dim=0).values, t_far.min(dim=0).values


def _start_planes(u0: torch.Tensor, du: torch.Tensor, t0: torch.Tensor, step: torch.Tensor,
                  inv: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Per axis, the first plane the ray crosses after parameter t0 + TIE_TOL, (3, N).

    Estimated from the position at t0, then corrected by one plane using the
    crossing-time formula itself, so the start agrees with :func:`_slab_interval` and
    the DDA steps. An axis with du = 0 keeps floor(u0).
    """
    ahead = (step > 0).to(u0.dtype)
    pos = u0 + t0 * du
    plane = torch.where(step < 0, torch.ceil(pos) - 1, torch.floor(pos)) + ahead

    def passed(planes: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(offset, planes, inv) <= t0 + TIE_TOL

    plane = plane + passed(plane) * step
    return plane - ~passed(plane - step) * step


def _traverse(u0: torch.Tensor, du: torch.Tensor, t_max: float, exclude: torch.Tensor,
              resolution: int, field: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, int, torch.Tensor | None]:
    """Count, per voxel, the rays u0 + t * du, 0 <= t <= t_max, crossing it inside the cube.

    u0, du: (3, N) float64 start and direction in voxel units; t_max: 1 for segments,
    inf for half-lines; exclude: (N,) flat voxel not to count for that ray (its surface
    voxel; -1 for none). The ray is clipped to the grid box (:func:`_slab_interval`);
    all rays then advance in lockstep, one voxel per step (at most 3R + 1 steps), each
    step counting the voxel a ray leaves; crossings within TIE_TOL of the earliest one
    are taken together (edge/corner ties). A finished ray stops in the voxel holding
    its end, which is counted (unless excluded) when finished rays are compacted away,
    once they are a quarter of the batch. Returns int64 (R^3,) counts, the number of
    rays that cross the cube and, when ``field`` (a float64 (R^3,) value per voxel) is
    given, each ray's sum of field over the voxels counted for it, (N,) in input order
    (0 for rays that miss the cube); otherwise None.
    """
    n_vox = resolution**3
    counts = torch.zeros(n_vox + 1, dtype=torch.int64)
    step, inv, offset = _axis_params(u0, du)
    t_in, t_out = _slab_interval(u0, inv, offset, resolution)
    t0, t1 = t_in.clamp(min=0.0), t_out.clamp(max=t_max)
    n_rays = t0.shape[0]
    keep = (t0 + TIE_TOL < t1).nonzero()[:, 0]
    if keep.shape[0] < n_rays:
        u0, du, step, inv, offset = (x.index_select(1, keep) for x in (u0, du, step, inv, offset))
        t0, t1, exclude = t0[keep], t1[keep], exclude[keep]
    state = _dda_state(u0, du, t0, t1, exclude, step, inv, offset, resolution)
    state = torch.cat([state, keep[None].to(torch.float64)])
    per_ray = None if field is None else torch.zeros(n_rays, dtype=torch.float64)
    padded = None if field is None else torch.cat([field.to(torch.float64), field.new_zeros(1, dtype=torch.float64)])
    advance = torch.empty_like(state[0:3])
    ones = torch.ones(state.shape[1], dtype=torch.int64)
    while state.shape[1] > 0:
        n = state.shape[1]
        crossings, slope, offset, strides, base, t_stop = (
            state[0:3], state[3:6], state[6:9], state[9:12], state[12], state[13])
        t_next = torch.addcmul(offset, crossings, slope)
        t_min = torch.minimum(torch.minimum(t_next[0], t_next[1]), t_next[2])
        alive = t_min < t_stop
        flat = (base + (crossings * strides).sum(dim=0)).long()
        counted = torch.where(alive, flat, n_vox)
        counts.scatter_add_(0, counted, ones[:n])
        if per_ray is not None:
            per_ray.index_add_(0, state[15].long(), padded[counted])
        torch.le(t_next, torch.where(alive, t_min + TIE_TOL, -math.inf), out=advance[:, :n])
        crossings += advance[:, :n]
        if int(alive.sum()) < 0.75 * n:
            last, excluded = flat[~alive], state[14, ~alive].long()
            counted = torch.where(last == excluded, n_vox, last)
            counts.scatter_add_(0, counted, ones[:last.shape[0]])
            if per_ray is not None:
                per_ray.index_add_(0, state[15, ~alive].long(), padded[counted])
            state = state.index_select(1, alive.nonzero()[:, 0])
    return counts[:n_vox], keep.shape[0], per_ray


def _dda_state(u0: torch.Tensor, du: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor,
               exclude: torch.Tensor, step: torch.Tensor, inv: torch.Tensor, offset: torch.Tensor,
               resolution: int) -> torch.Tensor:
    """Packed (15, N) float64 DDA state, one row per quantity so compaction is one gather.

    Rows: crossings c (3; planes crossed so far, counted along the ray's direction),
    slope |1 / du| (3) and offset (3) with next-crossing time c * slope + offset (bitwise
    equal to :func:`_axis_params`' formula), signed flat strides (3), flat base (1)
    with voxel = base + sum(c * strides), stop time t1 - TIE_TOL (1), excluded voxel (1).
    """
    plane = _start_planes(u0, du, t0, step, inv, offset)
    strides = torch.tensor([[resolution * resolution], [resolution], [1]], dtype=torch.float64)
    start_voxel = ((plane - (step > 0).to(plane.dtype)) * strides).sum(dim=0)
    crossings, signed_strides = plane * step, step * strides
    base = start_voxel - (crossings * signed_strides).sum(dim=0)
    return torch.cat([crossings, inv * step, offset, signed_strides, base[None],
                      t1[None] - TIE_TOL, exclude[None].to(torch.float64)])


def _hit_voxels(points: torch.Tensor, resolution: int) -> torch.Tensor:
    """Flat index of the voxel containing each point (floor rule, clamped into the grid)."""
    ijk = torch.floor((points + 0.5) * resolution).clamp_(0, resolution - 1).long()
    return (ijk[:, 0] * resolution + ijk[:, 1]) * resolution + ijk[:, 2]


def _voxel_frame(origins: torch.Tensor, ends: torch.Tensor,
                 resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxel-unit (3, N) start and direction of the segments origins -> ends."""
    u0 = ((origins + 0.5) * resolution).T.contiguous()
    return u0, ((ends + 0.5) * resolution).T - u0


def _surface_counts(origins: torch.Tensor, points: torch.Tensor, resolution: int,
                    free_margin: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Hit and free counts of one chunk of surface rays, plus (kept, dropped) numbers.

    With free_margin > 0 (voxel lengths) the free segment ends that far before the point.
    """
    origins = origins.expand_as(points)
    finite = torch.isfinite(origins).all(dim=1) & torch.isfinite(points).all(dim=1)
    valid = finite & (points.abs() <= 0.5).all(dim=1)
    n_valid, n_dropped = int(valid.sum()), int((~valid).sum())
    if n_dropped:
        origins, points = origins[valid], points[valid]
    surface = _hit_voxels(points, resolution)
    ends = _pull_back(origins, points, free_margin / resolution) if free_margin > 0 else points
    last = torch.where((ends.abs() <= 0.5).all(dim=1), _hit_voxels(ends, resolution), -1)
    free, _, _ = _traverse(*_voxel_frame(origins, ends, resolution), 1.0, last, resolution)
    return torch.bincount(surface, minlength=resolution**3), free, n_valid, n_dropped


def _background_counts(origins: torch.Tensor, dirs: torch.Tensor,
                       resolution: int) -> tuple[torch.Tensor, int, int]:
    """Free counts of one chunk of background rays, plus (used, dropped) numbers.

    A background ray is used when its half-line crosses the cube with positive length;
    non-finite or zero directions are dropped.
    """
    origins = origins.expand_as(dirs)
    norm = dirs.norm(dim=1, keepdim=True)
    valid = torch.isfinite(origins).all(dim=1) & torch.isfinite(dirs).all(dim=1) & (norm[:, 0] > 0)
    origins, dirs = origins[valid], dirs[valid] / norm[valid]
    none = torch.full((dirs.shape[0],), -1, dtype=torch.int64)
    free, used, _ = _traverse(*_voxel_frame(origins, origins + dirs, resolution), math.inf, none, resolution)
    return free, used, int((~valid).sum())


def traverse_segments(origins: torch.Tensor, ends: torch.Tensor, resolution: int,
                      exclude: torch.Tensor | None = None, field: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Crossing counts (R^3,) int64 of the segments origins[i] -> ends[i] (float64 (N, 3),
    canonical frame), each ray's own ``exclude`` voxel (flat index, -1 for none) not
    counted; with ``field`` (R^3,) also each ray's sum of it over its counted voxels (N,)."""
    none = torch.full((ends.shape[0],), -1, dtype=torch.int64)
    counts, _, per_ray = _traverse(*_voxel_frame(origins.expand_as(ends), ends, resolution), 1.0,
                                   none if exclude is None else exclude, resolution, field)
    return counts, per_ray


def traverse_halflines(origins: torch.Tensor, dirs: torch.Tensor, resolution: int,
                       field: torch.Tensor | None = None) -> tuple[torch.Tensor, int, torch.Tensor | None]:
    """Crossing counts (R^3,) of the half-lines origins[i] + s dirs[i], s >= 0 (unit or not),
    the number of them that cross the cube, and with ``field`` each one's sum of it (N,)."""
    none = torch.full((dirs.shape[0],), -1, dtype=torch.int64)
    origins = origins.expand_as(dirs)
    return _traverse(*_voxel_frame(origins, origins + dirs, resolution), math.inf, none, resolution, field)


def _pull_back(origins: torch.Tensor, points: torch.Tensor, distance: float) -> torch.Tensor:
    """Points moved ``distance`` back towards their origins (not past them)."""
    seg = points - origins
    length = seg.norm(dim=-1, keepdim=True)
    return origins + seg * ((length - distance).clamp_min(0) / length.clamp_min(1e-12))


def _chunks(n: int, chunk_size: int) -> range:
    """Start offsets of chunks of at most chunk_size rays."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return range(0, n, chunk_size)


def _pick(x: torch.Tensor, start: int, chunk_size: int) -> torch.Tensor:
    """Rows [start, start + chunk_size) of x, or x itself when it is one shared row."""
    return x if x.shape[0] == 1 else x[start:start + chunk_size]


def _moved(obj: AnyObservations, device: torch.device | str) -> AnyObservations:
    """A copy of a frozen observations dataclass with every tensor field on device."""
    return replace(obj, **{f.name: getattr(obj, f.name).to(device) for f in fields(obj)
                           if torch.is_tensor(getattr(obj, f.name))})


@dataclass(frozen=True)
class RayObservations:
    """Per-voxel ray counts of a fixed set of observed rays for a grid of resolution R.

    hit_counts[v] is the number of rays whose surface voxel s_r is v; free_counts[v] the
    number of rays whose segment crosses v before reaching s_r (plus background rays
    crossing v). The sparse views (active_index, active_hits, active_free) list only the
    voxels with a non-zero count, so :func:`ray_nll` gathers O(#active) logits;
    total_hits / total_free are the count sums (normalisers of reduction "mean"). Build it
    with :meth:`from_points`, :meth:`from_depth` or :meth:`from_counts`; combine several
    with :meth:`merge` / :meth:`concat`.
    """

    hit_counts: torch.Tensor
    free_counts: torch.Tensor
    num_rays: int
    num_dropped: int
    num_background: int
    resolution: int
    active_index: torch.Tensor
    active_hits: torch.Tensor
    active_free: torch.Tensor
    total_hits: float
    total_free: float

    @classmethod
    def from_counts(cls, hit_counts: torch.Tensor, free_counts: torch.Tensor, num_rays: int,
                    num_dropped: int = 0, num_background: int = 0) -> "RayObservations":
        """Wrap dense (R, R, R) count grids and derive the sparse active views."""
        hit_counts = torch.as_tensor(hit_counts, dtype=torch.float32)
        free_counts = torch.as_tensor(free_counts, dtype=torch.float32, device=hit_counts.device)
        r = hit_counts.shape[-1]
        if hit_counts.shape != (r, r, r) or free_counts.shape != (r, r, r):
            raise ValueError(f"count grids must be (R, R, R), got {tuple(hit_counts.shape)} "
                             f"and {tuple(free_counts.shape)}")
        hits, free = hit_counts.reshape(-1), free_counts.reshape(-1)
        active = ((hits > 0) | (free > 0)).nonzero()[:, 0]
        return cls(hit_counts, free_counts, int(num_rays), int(num_dropped), int(num_background), r,
                   active, hits[active], free[active], float(hits.sum()), float(free.sum()))

    @classmethod
    def from_points(cls, origins: ArrayLike, points: ArrayLike, resolution: int,
                    chunk_size: int = 1_000_000, background_origins: ArrayLike | None = None,
                    background_dirs: ArrayLike | None = None, free_margin: float = 0.0) -> "RayObservations":
        """Count hits and free-space crossings of the segments origins[i] -> points[i].

        origins: (N, 3) camera centres (or one shared (3,) centre), anywhere in space;
        points: (N, 3) observed surface points; both in the canonical frame, numpy or
        torch. s_r is the voxel containing the point; F_r every other voxel whose open box
        the segment crosses with positive length inside the cube (exact DDA, see module
        docstring). Rays with non-finite coordinates or with the point outside the cube
        are dropped and counted in num_dropped. Optional background rays (origins and
        directions, no surface seen) add every voxel their half-line crosses to
        free_counts; those crossing the cube are counted in num_background. Rays are
        processed chunk_size at a time, so memory stays bounded for any N.

        free_margin (in voxel lengths, default 0 = the paper's likelihood) stops the free
        segment that far before the point, so voxels the ray grazes just in front of the
        surface (which a coarse grid often marks occupied) are not claimed empty; as in
        the truncation band of TSDF fusion.
        """
        if free_margin < 0:
            raise ValueError(f"free_margin must be >= 0, got {free_margin}")
        if resolution < 1:
            raise ValueError(f"resolution must be >= 1, got {resolution}")
        if (background_origins is None) != (background_dirs is None):
            raise ValueError("background_origins and background_dirs must be given together")
        origins, points = paired_rays(origins, points, "origins", "points")
        n_vox = resolution**3
        hits = torch.zeros(n_vox, dtype=torch.int64)
        free = torch.zeros(n_vox, dtype=torch.int64)
        kept = dropped = used_bg = 0
        for start in _chunks(points.shape[0], chunk_size):
            chunk_origins, chunk_points = _pick(origins, start, chunk_size), points[start:start + chunk_size]
            h, f, k, d = _surface_counts(chunk_origins, chunk_points, resolution, free_margin)
            hits, free, kept, dropped = hits + h, free + f, kept + k, dropped + d
        if background_dirs is not None:
            bg_origins, bg_dirs = paired_rays(background_origins, background_dirs,
                                               "background_origins", "background_dirs")
            for start in _chunks(bg_dirs.shape[0], chunk_size):
                f, u, d = _background_counts(_pick(bg_origins, start, chunk_size),
                                             bg_dirs[start:start + chunk_size], resolution)
                free, used_bg, dropped = free + f, used_bg + u, dropped + d
        shape = (resolution,) * 3
        return cls.from_counts(hits.reshape(shape), free.reshape(shape), kept, dropped, used_bg)

    @classmethod
    def from_depth(cls, depth: ArrayLike, intrinsics: ArrayLike, cam_to_world: ArrayLike,
                   resolution: int, background: bool = False,
                   chunk_size: int = 1_000_000) -> "RayObservations":
        """Observations of one metric z-depth map (OpenCV pinhole camera).

        depth: (H, W) z-depth along the camera's forward axis, 0 (or non-finite) where
        nothing was hit; intrinsics: 3x3 K with fx, fy, cx, cy, pixel (row i, column j)
        centred at (u, v) = (j + 0.5, i + 0.5); cam_to_world: 4x4 OpenCV camera (x right,
        y down, z forward) to canonical frame. A pixel back-projects to
        X_cam = ((u - cx) / fx * z, (v - cy) / fy * z, z) and the ray starts at the camera
        centre cam_to_world[:3, 3]. With background=True, pixels without depth add their
        viewing rays as background (free-space) rays.
        """
        depth_t = torch.as_tensor(np.asarray(depth) if not torch.is_tensor(depth) else depth)
        depth_t = depth_t.detach().to("cpu", torch.float64)
        k = torch.as_tensor(np.asarray(intrinsics, dtype=np.float64))
        pose = torch.as_tensor(np.asarray(cam_to_world, dtype=np.float64))
        if depth_t.dim() != 2 or k.shape != (3, 3) or pose.shape != (4, 4):
            raise ValueError(f"need depth (H, W), intrinsics (3, 3), cam_to_world (4, 4); got "
                             f"{tuple(depth_t.shape)}, {tuple(k.shape)}, {tuple(pose.shape)}")
        h, w = depth_t.shape
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5,
                              torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
        rays_cam = torch.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], torch.ones_like(u)], dim=-1)
        rays_world = rays_cam.reshape(-1, 3) @ pose[:3, :3].T
        z = depth_t.reshape(-1)
        seen = torch.isfinite(z) & (z > 0)
        centre = pose[:3, 3]
        points = centre + rays_world[seen] * z[seen, None]
        bg_dirs = rays_world[~seen] if background else None
        return cls.from_points(centre, points, resolution, chunk_size=chunk_size,
                               background_origins=centre if background else None,
                               background_dirs=bg_dirs)

    @property
    def is_empty(self) -> bool:
        """True when no ray contributes any count (the energy is then identically 0)."""
        return self.active_index.numel() == 0

    def to(self, device: torch.device | str) -> "RayObservations":
        """A copy with all tensors on device."""
        return _moved(self, device)

    def merge(self, other: "RayObservations") -> "RayObservations":
        """Observations of both ray sets (counts summed); resolutions must match."""
        return RayObservations.concat([self, other])

    @classmethod
    def concat(cls, observations: Sequence["RayObservations"]) -> "RayObservations":
        """Sum the counts of several observation sets with the same resolution."""
        if not observations:
            raise ValueError("concat needs at least one RayObservations")
        resolutions = sorted({o.resolution for o in observations})
        if len(resolutions) > 1:
            raise ValueError(f"cannot merge observations of different resolutions {resolutions}")
        device = observations[0].hit_counts.device
        return cls.from_counts(sum(o.hit_counts.to(device) for o in observations),
                               sum(o.free_counts.to(device) for o in observations),
                               sum(o.num_rays for o in observations),
                               sum(o.num_dropped for o in observations),
                               sum(o.num_background for o in observations))


@dataclass(frozen=True)
class BatchedRayObservations:
    """Different observations for each of B batch elements, flattened for one gather.

    Sparse layout: entry e says that batch element batch_index[e] has hit_counts hits[e] and
    free counts free[e] at flat voxel voxel_index[e]. Dense layout (the sparse fields are
    then None), used when more than DENSE_FRACTION of the grid is active: the free counts as
    a (B, R^3) grid (dense_free), so the free-space term is computed with elementwise
    operations over the whole grid, several times faster than a gather and scatter of most
    of it; the hits, which lie on the observed surface only (a few percent of the cells), as
    (B, K) lists padded with zero counts (hit_voxel, hit_count). A batch of 30 objects at five
    views takes about 35 MB against 154 MB of lists. Per-element normalisers (total hits,
    total free, rays + background rays) are kept as (B,) float tensors for the reductions.
    """

    batch_index: torch.Tensor | None
    voxel_index: torch.Tensor | None
    hits: torch.Tensor | None
    free: torch.Tensor | None
    total_hits: torch.Tensor
    total_free: torch.Tensor
    total_rays: torch.Tensor
    resolution: int
    dense_free: torch.Tensor | None = None
    hit_voxel: torch.Tensor | None = None
    hit_count: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """Number of batch elements B."""
        return self.total_rays.shape[0]

    @classmethod
    def from_list(cls, observations: Sequence[RayObservations], layout: str = "auto") -> "BatchedRayObservations":
        """Stack one RayObservations per batch element (all with the same resolution), in the
        dense or sparse layout (``layout="auto"``: dense above DENSE_FRACTION active voxels)."""
        if not observations:
            raise ValueError("from_list needs at least one RayObservations")
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; valid: {', '.join(LAYOUTS)}")
        resolutions = sorted({o.resolution for o in observations})
        if len(resolutions) > 1:
            raise ValueError(f"cannot batch observations of different resolutions {resolutions}")
        device = observations[0].active_index.device
        active = sum(o.active_index.numel() for o in observations)
        dense = layout == "dense" or (layout == "auto" and active > DENSE_FRACTION * len(observations) * resolutions[0] ** 3)

        def per_element(values: list[float]) -> torch.Tensor:
            return torch.tensor(values, dtype=torch.float32, device=device)

        totals = (per_element([o.total_hits for o in observations]), per_element([o.total_free for o in observations]),
                  per_element([o.num_rays + o.num_background for o in observations]), resolutions[0])
        if dense:
            free = torch.stack([o.free_counts.reshape(-1).to(device, torch.float32) for o in observations])
            return cls(None, None, None, None, *totals, free, *_padded_hits(observations, device))

        def stacked(field: str) -> torch.Tensor:
            return torch.cat([getattr(o, field).to(device) for o in observations])

        batch = torch.cat([torch.full_like(o.active_index, b).to(device) for b, o in enumerate(observations)])
        return cls(batch, stacked("active_index"), stacked("active_hits"), stacked("active_free"), *totals)

    def to(self, device: torch.device | str) -> "BatchedRayObservations":
        """A copy with all tensors on device."""
        return _moved(self, device)

    def rows(self, start: int, stop: int) -> "BatchedRayObservations":
        """The observations of batch elements start, ..., stop - 1, in the same layout."""
        totals = (self.total_hits[start:stop], self.total_free[start:stop], self.total_rays[start:stop],
                  self.resolution)
        if self.dense_free is not None:
            return BatchedRayObservations(None, None, None, None, *totals, self.dense_free[start:stop],
                                          self.hit_voxel[start:stop], self.hit_count[start:stop])
        keep = (self.batch_index >= start) & (self.batch_index < stop)
        return BatchedRayObservations(self.batch_index[keep] - start, self.voxel_index[keep], self.hits[keep],
                                      self.free[keep], *totals)


def _padded_hits(observations: Sequence[RayObservations], device: torch.device | str
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Each element's hit voxels and counts as (B, K) rows, K the largest number of hit
    voxels, padded with voxel 0 and count 0 (which adds nothing to the energy or its gradient)."""
    hit = [o.active_hits > 0 for o in observations]
    sizes = [int(h.sum()) for h in hit]
    voxel = torch.zeros(len(observations), max([1, *sizes]), dtype=torch.long, device=device)
    count = torch.zeros(voxel.shape, dtype=torch.float32, device=device)
    for row, (o, h, n) in enumerate(zip(observations, hit, sizes)):
        voxel[row, :n] = o.active_index[h].to(device)
        count[row, :n] = o.active_hits[h].to(device, torch.float32)
    return voxel, count


AnyObservations = RayObservations | BatchedRayObservations
Observations = AnyObservations | Sequence[RayObservations]


def observation_rows(obs: Observations, start: int, stop: int) -> Observations:
    """The observations of batch elements start, ..., stop - 1 (one shared RayObservations is
    every element's)."""
    if isinstance(obs, RayObservations):
        return obs
    if isinstance(obs, BatchedRayObservations):
        return obs.rows(start, stop)
    return list(obs)[start:stop]


def _check_logits(logits: torch.Tensor, resolution: int) -> None:
    """Raise ValueError unless logits is (B, R, R, R) with the observations' R."""
    if logits.dim() != 4:
        raise ValueError(f"logits must be (B, R, R, R) (squeeze a channel dim first), "
                         f"got {tuple(logits.shape)}")
    if tuple(logits.shape[-3:]) != (resolution,) * 3:
        raise ValueError(f"logits resolution {tuple(logits.shape[-3:])} does not match the "
                         f"observations' resolution {resolution}")


def normalisers(obs: AnyObservations, reduction: str,
                 like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Divisors of the (occupancy, free) sums for a reduction, each broadcastable to (B,)."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"unknown reduction {reduction!r}; valid: {', '.join(REDUCTIONS)}")
    if isinstance(obs, RayObservations):
        hits, free, rays = (torch.tensor(float(x)) for x in (obs.total_hits, obs.total_free,
                                                              obs.num_rays + obs.num_background))
    else:
        hits, free, rays = obs.total_hits, obs.total_free, obs.total_rays
    hits, free, rays = (x.to(like).clamp(min=1.0) for x in (hits, free, rays))
    if reduction == "sum":
        return torch.ones_like(hits), torch.ones_like(free)
    if reduction == "mean":
        return hits, free
    return rays, rays


class DenseRayNLL(torch.autograd.Function):
    """Both ray NLL sums of the dense layout in few passes over the grid, each (B,).

    free = -sum free * log sigmoid(-l) = sum free * softplus(l) elementwise over the whole
    grid (softplus costs half of logsigmoid on CPU), summed pairwise as torch.sum does (a
    batched dot product accumulates 10^5 terms to 1e-4 relative error); occupancy = sum hits *
    softplus(-l) over the (B, K) hit lists only. Neither graph is kept: the backward is the
    closed form d free / dl = free * sigmoid(l) over the grid and d occupancy / dl = -hits *
    (1 - sigmoid(l)) scattered at the hit voxels, from the sigmoid saved by the forward. The
    guided step's energy costs a fraction of what autograd through the same expression costs,
    with gradients equal to float rounding.
    """

    @staticmethod
    def forward(ctx: FunctionCtx, logits: torch.Tensor, free: torch.Tensor, hit_voxel: torch.Tensor,
                hit_count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N) logits and free counts, (B, K) hit voxels and counts -> (occupancy, free) sums."""
        occupancy = (hit_count * F.softplus(-logits.gather(1, hit_voxel))).sum(dim=1)
        free_term = F.softplus(logits).mul_(free).sum(dim=1)
        ctx.save_for_backward(torch.sigmoid(logits), free, hit_voxel, hit_count)
        return occupancy, free_term

    @staticmethod
    def backward(ctx: FunctionCtx, grad_occupancy: torch.Tensor, grad_free: torch.Tensor
                 ) -> tuple[torch.Tensor, None, None, None]:
        """free * g_free * sigmoid over the grid, plus g_occ * hits * (sigmoid - 1) at the hit
        voxels; the counts get no gradient."""
        p, free, hit_voxel, hit_count = ctx.saved_tensors
        grad = (free * grad_free[:, None]).mul_(p)
        at_hits = (p.gather(1, hit_voxel) - 1).mul_(hit_count).mul_(grad_occupancy[:, None])
        return grad.scatter_add_(1, hit_voxel, at_hits), None, None, None


def ray_nll_terms(logits: torch.Tensor, obs: Observations, reduction: str = "sum") -> dict[str, torch.Tensor]:
    """Reduced, unweighted occupancy and free-space terms of the ray NLL, each (B,).

    occupancy = -sum_v hit[v] log sigmoid(l_v), free = -sum_v free[v] log sigmoid(-l_v)
    (= -sum_r sum_{v in F_r} log(1 - pi_v)), computed with logsigmoid (finite for any
    logit) on the active voxels only. reduction: "sum"; "mean" (occupancy / total hits,
    free / total free count); "per_ray" (both / (num_rays + num_background), so the
    strength does not grow with the number of rays while the free term keeps its
    natural weight relative to the occupancy term). obs is one RayObservations shared by
    the batch, a BatchedRayObservations, or a list of B RayObservations.
    """
    if not isinstance(obs, (RayObservations, BatchedRayObservations)):
        obs = BatchedRayObservations.from_list(list(obs))
    _check_logits(logits, obs.resolution)
    occ_div, free_div = normalisers(obs, reduction, logits)
    flat = logits.reshape(logits.shape[0], -1)
    if isinstance(obs, RayObservations):
        values = flat.index_select(1, obs.active_index.to(logits.device))
        hits, free = obs.active_hits.to(logits), obs.active_free.to(logits)
        occupancy = -(hits * F.logsigmoid(values)).sum(dim=1)
        free_term = -(free * F.logsigmoid(-values)).sum(dim=1)
    else:
        if obs.batch_size != logits.shape[0]:
            raise ValueError(f"batched observations have B={obs.batch_size} "
                             f"but logits have B={logits.shape[0]}")
        if obs.dense_free is not None:
            occupancy, free_term = DenseRayNLL.apply(flat, obs.dense_free.to(logits), obs.hit_voxel.to(logits.device),
                                                     obs.hit_count.to(logits))
        else:
            batch, voxel = obs.batch_index.to(logits.device), obs.voxel_index.to(logits.device)
            values = flat[batch, voxel]
            zeros = logits.new_zeros(logits.shape[0])
            occupancy = -zeros.index_add(0, batch, obs.hits.to(logits) * F.logsigmoid(values))
            free_term = -zeros.index_add(0, batch, obs.free.to(logits) * F.logsigmoid(-values))
    return {"occupancy": occupancy / occ_div, "free": free_term / free_div}


def ray_nll(logits: torch.Tensor, obs: Observations, lambda_free: float = 1.0,
            reduction: str = "sum", terms: str = "both") -> torch.Tensor:
    """Ray-consistent negative log-likelihood J of the observations, per batch element (B,).

    J = occupancy + lambda_free * free with the terms of :func:`ray_nll_terms`;
    terms="occupancy" or "free" keeps only one of them (ablations; the free term stays
    weighted by lambda_free). Differentiable in logits; zero for empty observations.
    """
    if terms not in TERMS:
        raise ValueError(f"unknown terms {terms!r}; valid: {', '.join(TERMS)}")
    parts = ray_nll_terms(logits, obs, reduction)
    if terms == "occupancy":
        return parts["occupancy"]
    if terms == "free":
        return lambda_free * parts["free"]
    return parts["occupancy"] + lambda_free * parts["free"]
