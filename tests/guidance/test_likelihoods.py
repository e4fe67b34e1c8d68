"""The voxel and sub-voxel likelihoods against brute-force references (plain loops over rays,
cells and points), a gradcheck, and their consistency with a known occupancy grid."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stages.guidance.likelihoods import GT_LOGIT, Rays, SubvoxelLikelihood, VoxelLikelihood, occupancy_logits
from stages.guidance.ray_likelihood import ray_nll_terms
from tests.guidance.test_ray_likelihood import brute_force_sets, random_rays


def _cell(point: np.ndarray, lattice: int) -> int:
    ijk = np.clip(np.floor((point + 0.5) * lattice), 0, lattice - 1).astype(int)
    return int((ijk[0] * lattice + ijk[1]) * lattice + ijk[2])


def _centre(flat: int, lattice: int) -> np.ndarray:
    ijk = np.array([flat // lattice**2, (flat // lattice) % lattice, flat % lattice])
    return (ijk + 0.5) / lattice - 0.5


def brute_force_subvoxel(lik: SubvoxelLikelihood, origins: np.ndarray, points: np.ndarray,
                         resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Hit and free counts of the sub-voxel likelihood by loops: the probe point's cell; every
    lattice cell the segment crosses before its point's cell, kept when its centre lies at least
    free_band voxels from every observed point, weighted 1 / upsample."""
    lattice = lik.upsample * resolution
    hits, free = np.zeros(lattice**3), np.zeros(lattice**3)
    for o, p in zip(origins, points):
        d = (p - o) / np.linalg.norm(p - o)
        hits[_cell(np.clip(p + d * lik.surface_depth / resolution, -0.5, 0.5), lattice)] += 1
        _, crossed = brute_force_sets(o, p, lattice)
        for flat in crossed:
            nearest = min(np.linalg.norm(_centre(flat, lattice) - q) for q in points)
            if nearest >= lik.free_band / resolution:
                free[flat] += 1.0 / lik.upsample
    return hits, free


@pytest.mark.parametrize("upsample,band,depth", [(2, 1.0, 0.25), (3, 0.6, 0.5), (1, 0.0, 0.0)])
def test_subvoxel_counts_match_brute_force(upsample, band, depth):
    resolution = 4
    origins, points = random_rays(40, 5)
    lik = SubvoxelLikelihood(upsample, depth, band)
    obs = lik.observe(Rays.make(origins, points), resolution)
    hits, free = brute_force_subvoxel(lik, origins, points, resolution)
    np.testing.assert_allclose(obs.hit_counts.numpy().reshape(-1), hits)
    np.testing.assert_allclose(obs.free_counts.numpy().reshape(-1), free, rtol=1e-6)
    assert obs.num_rays == 40


def test_grid_logits_are_the_trilinear_interpolation_at_lattice_centres():
    """Value at lattice cell j: trilinear interpolation of the voxel-centre values, clamped at the border."""
    resolution, s = 5, 2
    logits = torch.randn(1, resolution, resolution, resolution, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    fine = SubvoxelLikelihood(upsample=s).grid_logits(logits)[0]
    grid = logits[0].numpy()
    for j in [(0, 0, 0), (3, 7, 9), (9, 9, 9), (4, 1, 6)]:
        x = (np.array(j) + 0.5) / (s * resolution) * resolution - 0.5
        lo = np.clip(np.floor(x).astype(int), 0, resolution - 1)
        hi = np.clip(lo + 1, 0, resolution - 1)
        w = np.clip(x - lo, 0, 1)
        expected = 0.0
        for corner in range(8):
            bits = [(corner >> a) & 1 for a in range(3)]
            idx = tuple(hi[a] if bits[a] else lo[a] for a in range(3))
            expected += np.prod([w[a] if bits[a] else 1 - w[a] for a in range(3)]) * grid[idx]
        assert fine[j].item() == pytest.approx(expected, abs=1e-12)


def test_subvoxel_energy_gradcheck():
    resolution = 3
    origins, points = random_rays(20, 2)
    lik = SubvoxelLikelihood(2, 0.25, 0.5)
    obs = lik.observe(Rays.make(origins, points), resolution)
    logits = torch.randn(2, resolution, resolution, resolution, dtype=torch.float64, requires_grad=True)

    def energy(lg: torch.Tensor) -> torch.Tensor:
        terms = ray_nll_terms(lik.grid_logits(lg), obs, reduction="per_ray")
        return terms["occupancy"] + 2.0 * terms["free"]

    assert torch.autograd.gradcheck(energy, (logits,))


def _sphere_rays(radius: float, cameras: int, per_camera: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rays from cameras around a sphere to the points of it each camera sees (p . (c - p) > 0)."""
    rng = np.random.default_rng(seed)
    origins, points = [], []
    for c in rng.normal(size=(cameras, 3)):
        c = 1.5 * c / np.linalg.norm(c)
        dirs = rng.normal(size=(4 * per_camera, 3))
        surface = radius * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        seen = surface[(surface * (c - surface)).sum(axis=1) > 0][:per_camera]
        points.append(seen)
        origins.append(np.broadcast_to(c, seen.shape))
    return np.concatenate(origins), np.concatenate(points)


def test_the_ground_truth_satisfies_the_subvoxel_likelihood_and_not_the_voxel_one():
    """A ball seen from 6 cameras: its voxelised occupancy violates almost no ray of the sub-voxel
    likelihood, while the paper's voxel likelihood claims many of its surface voxels free."""
    import trimesh

    from stages.datasets.meshing import occupancy_grid

    origins, points = _sphere_rays(0.3, 6, 1500)
    rays = Rays.make(origins, points)
    gt = torch.from_numpy(occupancy_grid(trimesh.creation.icosphere(4, radius=0.3), 16))
    sub = SubvoxelLikelihood(2, 0.25, 1.0).violations(rays, gt).float().mean()
    vox = VoxelLikelihood(0.0).violations(rays, gt).float().mean()
    assert sub < 0.02 < vox
    assert sub < 0.5 * VoxelLikelihood(1.0).violations(rays, gt).float().mean()


def test_violations_match_a_direct_check_of_the_counted_cells():
    """A ray violates exactly when its probe cell is outside the grid's level set or a cell it
    claims free is inside it (counted through the likelihood's own observation)."""
    resolution = 6
    origins, points = random_rays(60, 7)
    occupancy = torch.from_numpy(np.random.default_rng(3).random((resolution,) * 3) < 0.3)
    lik = SubvoxelLikelihood(2, 0.25, 0.5)
    bad = lik.violations(Rays.make(origins, points), occupancy)
    inside = (lik.grid_logits(occupancy_logits(occupancy)[None])[0] > 0).reshape(-1).numpy()
    lattice = 2 * resolution
    for k, (o, p) in enumerate(zip(origins, points)):
        d = (p - o) / np.linalg.norm(p - o)
        probe_outside = not inside[_cell(np.clip(p + d * 0.25 / resolution, -0.5, 0.5), lattice)]
        _, crossed = brute_force_sets(o, p, lattice)
        kept = [c for c in crossed if min(np.linalg.norm(_centre(c, lattice) - q) for q in points) >= 0.5 / resolution]
        assert bool(bad[k]) == (probe_outside or any(inside[c] for c in kept)), k


def test_occupancy_logits_and_refused_settings():
    assert occupancy_logits(np.array([True, False])).tolist() == [GT_LOGIT, -GT_LOGIT]
    for kwargs in ({"upsample": 0}, {"upsample": 1.5}, {"free_band": -1.0}, {"surface_depth": math.inf}):
        with pytest.raises(ValueError):
            SubvoxelLikelihood(**kwargs)
    with pytest.raises(ValueError, match="free_margin"):
        VoxelLikelihood(free_margin=-1.0)
