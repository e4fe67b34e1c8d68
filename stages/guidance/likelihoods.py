"""Observation likelihoods over a decoder's occupancy logits: the paper's voxel likelihood
and a sub-voxel one whose optimum is the ground truth's occupancy.

A likelihood does two things. ``observe`` turns one object's fixed rays into count grids,
once (the expensive traversal never runs inside the sampling loop). ``grid_logits`` maps
the decoder's (B, R, R, R) logits onto the grid those counts live on, ``lattice_factor``
times finer than the decoder's. The energy of a batch is then
``ray_nll_terms(likelihood.grid_logits(logits), observations)``, so both likelihoods share the
batched, sparse energy of :mod:`stages.guidance.ray_likelihood` (on CPU, the compiled kernel of
:mod:`stages.guidance.lattice_kernel` computes the same on ``lattice_factor`` in one pass).

``VoxelLikelihood`` is the paper's: the voxel holding the observed point is occupied and
every voxel the segment crosses before it is free (an optional ``free_margin`` shortens
the free segment). At a coarse grid it contradicts the ground truth: a ray that grazes
the shell before reaching its own surface voxel claims true surface voxels free.

``SubvoxelLikelihood`` reads the logits between voxel centres. The decoder's surface is
the level set logit = 0 of its trilinearly interpolated logits (what marching cubes
extracts), so the logits are interpolated onto a lattice ``upsample`` times finer, and:

- occupancy: the lattice cell holding the point ``surface_depth`` voxels *behind* the
  observed point along its ray must be occupied;
- free space: every lattice cell the segment from the camera to the point crosses must
  be empty, weighted by ``1 / upsample`` (its length in voxels, so the free term keeps
  the scale of the voxel likelihood), except cells whose centre lies within
  ``free_band`` voxels (Euclidean, in the canonical frame) of *any* observed point of the
  object. That band is where a grid of voxels of side 1 / R can hold surface although the
  ray saw free space there: in front of its own point (its incidence angle does not
  matter: the band is a ball, not a distance along the ray), and along a grazed surface
  that other rays observed. Background rays (pixels that saw nothing) add free cells
  with the same band.

``violations`` states, per ray, whether an occupancy grid contradicts the likelihood (a
cell claimed free lies inside, or the cell claimed occupied lies outside): the rate at
which the ground truth's own grid violates a likelihood says whether its optimum can be
the truth.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from scipy.spatial import cKDTree

from stages.guidance.ray_likelihood import (ArrayLike, RayObservations, paired_rays, traverse_halflines,
                                            traverse_segments)
from stages.guidance.upsample import upsample_trilinear

GT_LOGIT = 10.0
"""Magnitude of the logits an occupancy grid is given when it is scored as a decoder output."""


def occupancy_logits(occupancy: torch.Tensor | np.ndarray) -> torch.Tensor:
    """A boolean occupancy grid as decoder-like logits +-GT_LOGIT, float32, same shape."""
    occ = torch.as_tensor(np.asarray(occupancy) if not torch.is_tensor(occupancy) else occupancy)
    return torch.where(occ.bool(), GT_LOGIT, -GT_LOGIT).float()


@dataclass(frozen=True)
class Rays:
    """One object's observed rays in the canonical frame: surface segments origins -> points
    and optional background half-lines (origins, directions) that saw nothing."""

    origins: torch.Tensor
    points: torch.Tensor
    background_origins: torch.Tensor | None = None
    background_dirs: torch.Tensor | None = None
    dropped: int = 0

    @classmethod
    def make(cls, origins: ArrayLike, points: ArrayLike, background_origins: ArrayLike | None = None,
             background_dirs: ArrayLike | None = None) -> "Rays":
        """Validated float64 rays: non-finite rays and points outside the cube are dropped
        (counted); origins may be one shared (3,) centre."""
        origins_t, points_t = paired_rays(origins, points, "origins", "points")
        origins_t = origins_t.expand_as(points_t)
        valid = (torch.isfinite(origins_t).all(dim=1) & torch.isfinite(points_t).all(dim=1)
                 & (points_t.abs() <= 0.5).all(dim=1))
        dropped = int((~valid).sum())
        bg_o = bg_d = None
        if (background_origins is None) != (background_dirs is None):
            raise ValueError("background_origins and background_dirs must be given together")
        if background_dirs is not None:
            bg_o, bg_d = paired_rays(background_origins, background_dirs, "background_origins", "background_dirs")
            bg_o = bg_o.expand_as(bg_d)
            norm = bg_d.norm(dim=1)
            ok = torch.isfinite(bg_o).all(dim=1) & torch.isfinite(bg_d).all(dim=1) & (norm > 0)
            dropped += int((~ok).sum())
            bg_o, bg_d = bg_o[ok], bg_d[ok] / norm[ok, None]
        return cls(origins_t[valid], points_t[valid], bg_o, bg_d, dropped)

    @property
    def has_background(self) -> bool:
        """Whether background half-lines are part of the observation."""
        return self.background_dirs is not None and self.background_dirs.shape[0] > 0


def flat_cells(points: torch.Tensor, resolution: int) -> torch.Tensor:
    """Flat index of the cell of a resolution^3 lattice holding each point (clamped into it)."""
    ijk = torch.floor((points + 0.5) * resolution).clamp_(0, resolution - 1).long()
    return (ijk[:, 0] * resolution + ijk[:, 1]) * resolution + ijk[:, 2]


def _cell_centres(flat: torch.Tensor, resolution: int) -> np.ndarray:
    """Canonical centres (K, 3) of flat lattice cells."""
    i, rem = flat // (resolution * resolution), flat % (resolution * resolution)
    ijk = torch.stack([i, rem // resolution, rem % resolution], dim=1).double()
    return ((ijk + 0.5) / resolution - 0.5).numpy()


class Likelihood(Protocol):
    """What guidance, the observations stage and ``pipeline.quality`` need of a likelihood:
    ``VoxelLikelihood`` and ``SubvoxelLikelihood`` are two, and one's own is a
    ``guidance.likelihoods`` entry whose class has these four."""

    @property
    def lattice_factor(self) -> int:
        """Cells of the likelihood's grid per voxel side (1: the decoder's own grid)."""

    def observe(self, rays: Rays, resolution: int) -> RayObservations:
        """One object's fixed rays as count grids on the likelihood's grid (computed once)."""

    def grid_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """The decoder's (B, R, R, R) logits on the likelihood's grid."""

    def violations(self, rays: Rays, occupancy: torch.Tensor) -> torch.Tensor:
        """Per ray: does an (R, R, R) boolean occupancy grid contradict the likelihood?"""


LIKELIHOOD_MEMBERS = tuple(name for name in vars(Likelihood) if not name.startswith("_"))
"""The members a likelihood must have, as :class:`Likelihood` declares them."""


@dataclass(frozen=True)
class VoxelLikelihood:
    """The paper's ray likelihood on the decoder's own grid.

    Fields:
        free_margin: voxels before the observed point where the free segment stops
            (0 = the paper's likelihood).
        background: whether rays that saw no surface add free voxels.
    """

    free_margin: float = 0.0
    background: bool = False

    def __post_init__(self) -> None:
        """Refuse a negative or non-finite margin."""
        if not np.isfinite(self.free_margin) or self.free_margin < 0:
            raise ValueError(f"free_margin must be finite and >= 0, got {self.free_margin}")

    def observe(self, rays: Rays, resolution: int) -> RayObservations:
        """Hit and free counts on the R^3 grid (exact traversal)."""
        bg = rays.has_background and self.background
        obs = RayObservations.from_points(rays.origins, rays.points, resolution, free_margin=self.free_margin,
                                          background_origins=rays.background_origins if bg else None,
                                          background_dirs=rays.background_dirs if bg else None)
        return RayObservations.from_counts(obs.hit_counts, obs.free_counts, obs.num_rays,
                                           obs.num_dropped + rays.dropped, obs.num_background)

    @property
    def lattice_factor(self) -> int:
        """Cells of the likelihood's grid per voxel side: 1, the decoder's own grid."""
        return 1

    def grid_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """The decoder's logits as they are."""
        return logits

    def violations(self, rays: Rays, occupancy: torch.Tensor) -> torch.Tensor:
        """Per ray (surface rays, then background rays): does ``occupancy`` (R, R, R) bool
        contradict the likelihood (its surface voxel empty, or a free voxel occupied)?"""
        resolution = occupancy.shape[-1]
        occ = occupancy.reshape(-1).double()
        surface = flat_cells(rays.points, resolution)
        ends, last = rays.points, surface
        if self.free_margin > 0:
            seg = rays.points - rays.origins
            length = seg.norm(dim=1, keepdim=True)
            ends = rays.origins + seg * ((length - self.free_margin / resolution).clamp_min(0) / length.clamp_min(1e-12))
            last = torch.where((ends.abs() <= 0.5).all(dim=1), flat_cells(ends, resolution), -1)
        _, per_ray = traverse_segments(rays.origins, ends, resolution, last, occ)
        bad = (occ[surface] == 0) | (per_ray > 0)
        if rays.has_background and self.background:
            _, _, bg = traverse_halflines(rays.background_origins, rays.background_dirs, resolution, occ)
            bad = torch.cat([bad, bg > 0])
        return bad


@dataclass(frozen=True)
class SubvoxelLikelihood:
    """Ray likelihood read between voxel centres (see the module docstring).

    Fields:
        upsample: lattice cells per voxel side; the logits are trilinearly interpolated
            onto it (2: half-voxel cells).
        surface_depth: voxels behind the observed point, along its ray, of the point that
            must be occupied.
        free_band: voxels (Euclidean) around every observed point where no cell is
            claimed free.
        background: whether rays that saw no surface add free cells.
    """

    upsample: int = 2
    surface_depth: float = 0.25
    free_band: float = 1.0
    background: bool = False

    def __post_init__(self) -> None:
        """Refuse settings that make the lattice or the band meaningless."""
        if isinstance(self.upsample, bool) or not isinstance(self.upsample, int) or self.upsample < 1:
            raise ValueError(f"upsample must be an integer >= 1, got {self.upsample!r}")
        for name in ("surface_depth", "free_band"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {value}")

    @property
    def lattice_factor(self) -> int:
        """Cells of the likelihood's lattice per voxel side (``upsample``)."""
        return self.upsample

    def grid_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, R, R, R) logits trilinearly interpolated at the lattice cell centres
        (B, sR, sR, sR); cell j of the lattice has its centre at (j + 0.5) / (sR) - 0.5."""
        if self.upsample == 1:
            return logits
        return upsample_trilinear(logits, self.upsample)

    def _probe_points(self, rays: Rays, resolution: int) -> torch.Tensor:
        """The points that must be occupied: surface_depth voxels behind each observed point."""
        direction = rays.points - rays.origins
        direction = direction / direction.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return (rays.points + direction * (self.surface_depth / resolution)).clamp(-0.5, 0.5)

    def _outside_band(self, rays: Rays, flat: torch.Tensor, lattice: int, resolution: int) -> torch.Tensor:
        """Whether each lattice cell's centre lies at least free_band voxels from every observed point
        (the query on every core: the same distances, about half the time on two)."""
        if flat.numel() == 0 or self.free_band == 0:
            return torch.ones(flat.shape[0], dtype=torch.bool)
        band = self.free_band / resolution
        dist, _ = cKDTree(rays.points.numpy()).query(_cell_centres(flat, lattice), distance_upper_bound=band,
                                                     workers=-1)
        return torch.from_numpy(dist >= band)

    def _free_mask(self, rays: Rays, free: torch.Tensor, lattice: int, resolution: int) -> torch.Tensor:
        """A float (lattice^3,) mask: 1 on cells crossed by rays outside the band, else 0."""
        crossed = free.nonzero()[:, 0]
        mask = torch.zeros(lattice ** 3, dtype=torch.float64)
        mask[crossed[self._outside_band(rays, crossed, lattice, resolution)]] = 1.0
        return mask

    def _uses_background(self, rays: Rays) -> bool:
        return self.background and rays.has_background

    def _free_crossings(self, rays: Rays, lattice: int, field: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, int, torch.Tensor | None]:
        """Free-crossing counts on the lattice (segments up to their point's cell, then
        background half-lines), how many background rays cross the cube, and with ``field``
        each ray's sum of it (surface rays, then background rays)."""
        free, per_ray = traverse_segments(rays.origins, rays.points, lattice, flat_cells(rays.points, lattice), field)
        if not self._uses_background(rays):
            return free, 0, per_ray
        bg_free, n_bg, bg_per_ray = traverse_halflines(rays.background_origins, rays.background_dirs, lattice, field)
        return free + bg_free, n_bg, None if field is None else torch.cat([per_ray, bg_per_ray])

    def observe(self, rays: Rays, resolution: int) -> RayObservations:
        """Occupancy and band-masked free counts on the (upsample * R)^3 lattice."""
        lattice = self.upsample * resolution
        hits = torch.bincount(flat_cells(self._probe_points(rays, resolution), lattice),
                              minlength=lattice ** 3).double()
        free, n_bg, _ = self._free_crossings(rays, lattice)
        free = free.double() * self._free_mask(rays, free, lattice, resolution) / self.upsample
        shape = (lattice,) * 3
        return RayObservations.from_counts(hits.reshape(shape), free.reshape(shape), rays.points.shape[0],
                                           rays.dropped, n_bg)

    def violations(self, rays: Rays, occupancy: torch.Tensor) -> torch.Tensor:
        """Per ray (surface rays, then background rays): does the grid ``occupancy`` (R, R, R)
        bool, read as logits +-GT_LOGIT through grid_logits, contradict the likelihood?"""
        resolution = occupancy.shape[-1]
        lattice = self.upsample * resolution
        inside = (self.grid_logits(occupancy_logits(occupancy)[None])[0] > 0).reshape(-1)
        free, _, _ = self._free_crossings(rays, lattice)
        field = inside.double() * self._free_mask(rays, free, lattice, resolution)
        _, _, per_ray = self._free_crossings(rays, lattice, field)
        probe_inside = inside[flat_cells(self._probe_points(rays, resolution), lattice)]
        if self._uses_background(rays):
            probe_inside = torch.cat([probe_inside, torch.ones(rays.background_dirs.shape[0], dtype=torch.bool)])
        return ~probe_inside | (per_ray > 0)
