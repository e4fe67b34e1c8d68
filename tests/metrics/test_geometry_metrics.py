"""Geometry metrics: analytic Chamfer values, F-score limits, ICP, invariance, empty predictions."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from stages.metrics import (chamfer_metrics, cube_rotations, evaluate_geometry, icp_align, normalization_matrix,
                            normalize_unit, sample_surface)

FAST_ICP = {"coarse_points": 1500}
N_POINTS = 4000


def fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    """Nearly uniform points on a sphere (deterministic, denser than random sampling)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z ** 2)
    return radius * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def l_shape() -> trimesh.Trimesh:
    """An asymmetric shape: no non-trivial rotation maps it onto itself."""
    base = trimesh.creation.box([1.0, 0.4, 0.3])
    tower = trimesh.creation.box([0.3, 0.3, 0.8])
    tower.apply_translation([0.35, 0.05, 0.3])
    return trimesh.util.concatenate([base, tower])


def similarity(rotation: np.ndarray, translation, scale: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = scale * rotation
    T[:3, 3] = translation
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (0 for the identity)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def reference_metrics() -> dict:
    gt = l_shape()
    return evaluate_geometry(gt.copy(), gt, num_points=N_POINTS, icp=FAST_ICP).metrics


def test_concentric_spheres_match_analytic_values():
    r1, r2 = 0.5, 0.6
    inner, outer = fibonacci_sphere(20000, r1), fibonacci_sphere(20000, r2)
    gap = r2 - r1
    squared_sum = chamfer_metrics(inner, outer).metrics
    assert squared_sum["cd"] == pytest.approx(2 * gap ** 2 * 1e3, rel=1e-2)
    assert squared_sum["sd"] == pytest.approx(gap * 1e3, rel=1e-2)
    assert squared_sum["sd_pred"] == pytest.approx(gap * 1e3, rel=1e-2)
    assert chamfer_metrics(inner, outer, reduction="mean").metrics["cd"] == pytest.approx(gap ** 2 * 1e3, rel=1e-2)
    assert chamfer_metrics(inner, outer, squared=False).metrics["cd"] == pytest.approx(2 * gap * 1e3, rel=1e-2)
    assert chamfer_metrics(inner, outer, sd_squared=True, scale=1.0).metrics["sd"] == pytest.approx(gap ** 2, rel=1e-2)


def test_chamfer_returns_per_point_distances():
    pred, gt = fibonacci_sphere(500, 0.5), fibonacci_sphere(800, 0.6)
    result = chamfer_metrics(pred, gt)
    assert result.d_pred_to_gt.shape == (500,) and result.d_gt_to_pred.shape == (800,)
    assert result.metrics["cd"] == pytest.approx(1e3 * (np.mean(result.d_pred_to_gt ** 2)
                                                       + np.mean(result.d_gt_to_pred ** 2)))
    with pytest.raises(ValueError, match="reduction"):
        chamfer_metrics(pred, gt, reduction="max")


def test_fscore_is_one_for_identical_and_zero_for_far_sets():
    points = fibonacci_sphere(2000, 0.5)
    same = chamfer_metrics(points, points).metrics
    far = chamfer_metrics(points + 10.0, points).metrics
    assert same["fscore_0.01"] == 1.0 and same["fscore_0.05"] == 1.0 and same["cd"] == 0.0
    assert far["fscore_0.01"] == 0.0 and far["fscore_0.05"] == 0.0


def test_normalize_unit_fits_box_into_unit_cube():
    mesh = l_shape().apply_transform(similarity(np.eye(3), [3.0, -2.0, 1.0], 7.0))
    normalised, normalization = normalize_unit(mesh)
    lo, hi = normalised.bounds
    assert np.allclose((lo + hi) / 2, 0) and np.isclose(np.max(hi - lo), 2.0)
    points, _ = normalize_unit(mesh.vertices)
    assert np.allclose(points, normalised.vertices)
    assert np.allclose(trimesh.transform_points(mesh.vertices, normalization_matrix(normalization)), points)
    single, _ = normalize_unit(np.ones((1, 3)))
    assert np.allclose(single, 0)


def test_cube_rotations_are_the_24_proper_rotations_identity_first():
    rotations = cube_rotations()
    assert rotations.shape == (24, 3, 3) and np.allclose(rotations[0], np.eye(3))
    assert np.allclose(np.linalg.det(rotations), 1)
    assert len({r.round().astype(int).tobytes() for r in rotations}) == 24


def test_icp_recovers_small_rotation():
    target = sample_surface(l_shape(), N_POINTS, seed=0)
    R = Rotation.from_euler("z", 15, degrees=True).as_matrix()
    source = sample_surface(l_shape(), N_POINTS, seed=1) @ R.T + [0.03, -0.02, 0.0]
    T, info = icp_align(source, target, rotation_starts=1, **FAST_ICP)
    assert rotation_angle_deg(T[:3, :3] @ R) < 1.0
    assert info["start"] == 0 and info["fitness"] > 0.99


def test_rotation_starts_undo_a_flip_identity_cannot():
    target = sample_surface(l_shape(), N_POINTS, seed=0)
    R = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    source = sample_surface(l_shape(), N_POINTS, seed=1) @ R.T
    T_identity, _ = icp_align(source, target, rotation_starts=1, **FAST_ICP)
    T_starts, info = icp_align(source, target, **FAST_ICP)
    assert rotation_angle_deg(T_identity[:3, :3] @ R) > 30
    assert rotation_angle_deg(T_starts[:3, :3] @ R) < 1.0
    assert info["start"] != 0 and len(info["start_scores"]) == 24
    with pytest.raises(ValueError):
        icp_align(source, target, rotation_starts=0)


def test_transformed_copy_of_cube_scores_like_itself():
    cube = trimesh.creation.box([1.0, 1.0, 1.0])
    rotation = Rotation.from_euler("zx", [90, 20], degrees=True).as_matrix()
    moved = cube.copy().apply_transform(similarity(rotation, [0.4, -1.0, 2.0], 2.5))
    itself = evaluate_geometry(cube.copy(), cube, num_points=N_POINTS, icp=FAST_ICP).metrics
    metrics = evaluate_geometry(moved, cube, num_points=N_POINTS, icp=FAST_ICP).metrics
    assert metrics["cd"] == pytest.approx(itself["cd"], rel=0.1)
    assert metrics["fscore_0.05"] == pytest.approx(itself["fscore_0.05"], abs=0.03)
    assert metrics["cd"] < 5.0 and metrics["empty"] == 0.0  # 4000 samples: the sampling floor is ~4


@pytest.mark.parametrize("axes,angles", [("z", [90]), ("xz", [180, 10]), ("y", [25]), ("xyz", [70, -40, 130])])
def test_metrics_invariant_to_rigid_transform_and_scale(reference_metrics, axes, angles):
    gt = l_shape()
    rotation = Rotation.from_euler(axes, angles, degrees=True).as_matrix()
    moved = gt.copy().apply_transform(similarity(rotation, [1.0, 2.0, -3.0], 0.3))
    metrics = evaluate_geometry(moved, gt, num_points=N_POINTS, icp=FAST_ICP).metrics
    for key in ("cd", "sd", "sd_pred", "fscore_0.05"):
        assert metrics[key] == pytest.approx(reference_metrics[key], rel=0.05), key


def test_literal_protocol_penalises_rotation_by_its_box(reference_metrics):
    gt = l_shape()
    rotation = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    moved = gt.copy().apply_transform(similarity(rotation, [0, 0, 0], 1.0))
    literal = evaluate_geometry(moved, gt, num_points=N_POINTS, icp=FAST_ICP, rotation_invariant=False).metrics
    assert literal["cd"] > 1.5 * reference_metrics["cd"]


def test_result_maps_prediction_into_the_frame():
    gt = l_shape()
    moved = gt.copy().apply_transform(similarity(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1, 0, 0], 2))
    result = evaluate_geometry(moved, gt, num_points=N_POINTS, icp=FAST_ICP)
    aligned = trimesh.transform_points(moved.vertices, result.pred_to_frame)
    expected = trimesh.transform_points(gt.vertices, result.gt_to_frame)
    assert np.abs(aligned - expected).max() < 0.05
    assert result.pred_points.shape == (N_POINTS, 3) and result.d_gt_to_pred.shape == (N_POINTS,)


@pytest.mark.parametrize("prediction", [None, trimesh.Trimesh()])
def test_empty_prediction_is_finite_and_flagged(prediction):
    metrics = evaluate_geometry(prediction, l_shape(), num_points=N_POINTS).metrics
    assert metrics["empty"] == 1.0
    assert all(np.isfinite(v) for v in metrics.values())
    assert metrics["cd"] > 100 and metrics["fscore_0.05"] == 0.0
