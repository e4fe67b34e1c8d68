"""Normalisation, surface sampling and rigid ICP alignment for the geometry metrics.

Protocol (paper, SAM 3D): prediction and ground truth are normalised independently so
their bounding boxes fit [-1, 1]^3, then the prediction is aligned to the ground truth by
point-to-point ICP (no scale) tried from several rotation starts, keeping the best.
"""
from __future__ import annotations

import itertools

import numpy as np
import trimesh
from scipy.spatial import cKDTree

Normalization = tuple[np.ndarray, float]


def normalize_unit(geometry: np.ndarray | trimesh.Trimesh) -> tuple[np.ndarray | trimesh.Trimesh, Normalization]:
    """Copy of points (N,3) or a mesh with its bounding box centred and fitted into [-1, 1].

    Returns (normalised copy, (center, scale)) with ``normalised = (x - center) / scale``;
    ``scale`` is the largest bounding-box half-extent (1 for a degenerate, single-point box,
    so an empty prediction stays a finite point at the origin).
    """
    points = geometry.vertices if isinstance(geometry, trimesh.Trimesh) else np.asarray(geometry, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    center = (lo + hi) / 2
    half = float((hi - lo).max()) / 2
    scale = half if half > 0 else 1.0
    if isinstance(geometry, trimesh.Trimesh):
        out = geometry.copy()
        out.apply_transform(normalization_matrix((center, scale)))
        return out, (center, scale)
    return (points - center) / scale, (center, scale)


def normalization_matrix(normalization: Normalization) -> np.ndarray:
    """4x4 similarity ``x -> (x - center) / scale`` of a :func:`normalize_unit` result."""
    center, scale = normalization
    T = np.eye(4)
    T[:3, :3] /= scale
    T[:3, 3] = -np.asarray(center) / scale
    return T


def sample_surface(mesh: trimesh.Trimesh, n: int = 30000, seed: int = 0) -> np.ndarray:
    """``n`` area-uniform surface points (float64, (n,3)), deterministic for a given seed."""
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, dtype=np.float64)


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations of the cube group, (24,3,3), identity first.

    They are the signed permutation matrices with determinant +1; as ICP starts they
    catch the axis flips and quarter turns a nearly symmetric shape can fall into.
    """
    rotations = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                rotations.append(R)
    return np.stack(rotations)


def _cloud(points: np.ndarray):
    """An open3d point cloud; open3d is imported here, at first use, because importing it costs
    0.6-1.2 s that a run whose scores are all cached should not pay."""
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine transform to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def _start_transform(R: np.ndarray, source_center: np.ndarray, target_center: np.ndarray) -> np.ndarray:
    """Rotation about the source bounding-box centre, moved onto the target's centre."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = target_center - R @ source_center
    return T


def _bbox_center(points: np.ndarray) -> np.ndarray:
    return (points.min(axis=0) + points.max(axis=0)) / 2


def _icp(source, target, init: np.ndarray, max_correspondence: float, iterations: int):
    import open3d as o3d

    return o3d.pipelines.registration.registration_icp(
        source, target, max_correspondence, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=False),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))


def _subsample(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= count:
        return points
    return points[rng.choice(len(points), count, replace=False)]


def icp_align(source_pts: np.ndarray, target_pts: np.ndarray, *, rotation_starts: int = 24,
              max_correspondence: float = 0.1, iterations: int = 50, coarse_points: int = 4000,
              coarse_iterations: int = 10, coarse_correspondence: float = 0.5,
              refine_points: int = 8000, seed: int = 0) -> tuple[np.ndarray, dict]:
    """Rigid 4x4 transform aligning ``source_pts`` to ``target_pts`` (open3d point-to-point ICP, no scale).

    Each of the first ``rotation_starts`` cube rotations (identity first; 1 = identity only),
    applied about the source's bounding-box centre and moved onto the target's, seeds a
    coarse ICP between ``coarse_points`` random points of each cloud, with
    ``coarse_iterations`` iterations and a wide correspondence radius
    ``coarse_correspondence`` (a quarter of the [-1, 1] box, so that a start some 20-30
    degrees off still converges; distances are in the units of the points).
    Starts are ranked by the mean nearest-neighbour distance of all coarse source points to
    the coarse target after the transform (lower is better; unlike open3d's fitness and
    inlier RMSE it counts every point, so matching a few inliers well cannot win). The best
    start is refined with ``refine_points`` random points of each cloud (all when fewer),
    ``iterations`` iterations, radius ``max_correspondence``. Refining on 8,000 of the
    protocol's 30,000 samples changed the mean CD of 10 validation objects by 1.4% (prior
    samples, 21.7 against 22.0) and by under 0.5% (guided samples), at about a quarter of
    the refinement's cost; the metrics themselves always use every sample.

    Returns (T, info); info: start (index of the chosen rotation), fitness and rmse
    (open3d's fitness and inlier RMSE of the refinement), score (the chosen start's ranking
    score) and start_scores (every start's).
    """
    if rotation_starts < 1:
        raise ValueError(f"rotation_starts must be >= 1, got {rotation_starts}")
    rng = np.random.default_rng(seed)
    coarse_src = _subsample(source_pts, coarse_points, rng)
    coarse_tgt = _subsample(target_pts, coarse_points, rng)
    src_cloud, tgt_cloud, tree = _cloud(coarse_src), _cloud(coarse_tgt), cKDTree(coarse_tgt)
    src_c, tgt_c = _bbox_center(source_pts), _bbox_center(target_pts)
    candidates, scores = [], []
    for R in cube_rotations()[:rotation_starts]:
        result = _icp(src_cloud, tgt_cloud, _start_transform(R, src_c, tgt_c), coarse_correspondence,
                      coarse_iterations)
        candidates.append(np.asarray(result.transformation).copy())
        scores.append(_mean_nn(tree, coarse_src, candidates[-1]))
    best = int(np.argmin(scores))
    refined = _icp(_cloud(_subsample(source_pts, refine_points, rng)), _cloud(_subsample(target_pts, refine_points, rng)),
                   candidates[best], max_correspondence, iterations)
    info = {"start": best, "fitness": float(refined.fitness), "rmse": float(refined.inlier_rmse),
            "score": scores[best], "start_scores": scores}
    return np.asarray(refined.transformation).copy(), info


def _mean_nn(tree: cKDTree, points: np.ndarray, T: np.ndarray) -> float:
    distances, _ = tree.query(transform_points(points, T), workers=-1)
    return float(distances.mean())
