"""Chamfer distance, ground-truth-sided distance and F-score, and the full geometry protocol.

Protocol (paper "Metrics", SAM 3D): prediction and ground truth are normalised
independently into [-1, 1], ``num_points`` surface samples are drawn from each, the
prediction is ICP-aligned to the ground truth, then distances are computed. Conventions
the paper leaves open are explicit arguments: ``squared`` and ``reduction`` (sum or mean
of the two directions) for CD, ``sd_squared`` for the sided distance; distances are
multiplied by ``scale`` (1e3 in the paper), F-score thresholds are in unscaled units of
the [-1, 1] frame.

Bounding-box normalisation is invariant to translation and uniform scale of the
prediction, but an arbitrary rotation changes the axis-aligned box and so the normalised
size; by default (``rotation_invariant``) the rotation is found on moment-matched clouds
and the prediction's box re-fitted once rotated onto the ground truth. A rotation is
recovered when it lies in the ICP basin of one of the 24 cube-group starts: in the tests
any rotation of an asymmetric shape, but a cube only within about 30 degrees of one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from stages.metrics.alignment import (Normalization, icp_align, normalization_matrix, normalize_unit, sample_surface,
                                      transform_points)


CHAMFER_REDUCTIONS = ("sum", "mean")
"""How CD combines its two directions: their sum (the paper's) or their mean."""


@dataclass
class ChamferResult:
    """Scalar metrics plus the per-point distances they were computed from (for heatmaps)."""

    metrics: dict[str, float]
    d_pred_to_gt: np.ndarray
    d_gt_to_pred: np.ndarray


def _nn_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    distances, _ = cKDTree(reference).query(query, workers=-1)
    return distances


def _fscore(d_pg: np.ndarray, d_gp: np.ndarray, threshold: float) -> float:
    precision = float((d_pg < threshold).mean())
    recall = float((d_gp < threshold).mean())
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def chamfer_metrics(pred_pts: np.ndarray, gt_pts: np.ndarray, *, squared: bool = True, reduction: str = "sum",
                    sd_squared: bool = False, fscore_thresholds: tuple[float, ...] = (0.01, 0.05),
                    scale: float = 1e3) -> ChamferResult:
    """CD, sided distances and F-scores between two point sets (nearest neighbours by cKDTree).

    cd: mean(d_pg^2) + mean(d_gp^2) (``squared``; unsquared distances otherwise), halved
    when ``reduction == "mean"``, times ``scale``. sd: the ground-truth-sided distance
    mean(d_gp) (squared if ``sd_squared``) times ``scale``, each GT point to its nearest
    prediction point: it exposes holes and missing parts. sd_pred: the same from the
    prediction's side (exposes spurious geometry). fscore_t: harmonic mean of precision
    frac(d_pg < t) and recall frac(d_gp < t), 0 when both are 0.
    """
    if reduction not in CHAMFER_REDUCTIONS:
        raise ValueError(f"reduction must be one of {CHAMFER_REDUCTIONS}, got {reduction!r}")
    d_pg, d_gp = _nn_distances(pred_pts, gt_pts), _nn_distances(gt_pts, pred_pts)
    power = 2 if squared else 1
    cd = float(np.mean(d_pg ** power) + np.mean(d_gp ** power))
    if reduction == "mean":
        cd /= 2
    sd_power = 2 if sd_squared else 1
    metrics = {"cd": cd * scale, "sd": float(np.mean(d_gp ** sd_power)) * scale,
               "sd_pred": float(np.mean(d_pg ** sd_power)) * scale}
    metrics.update({f"fscore_{t:g}": _fscore(d_pg, d_gp, t) for t in fscore_thresholds})
    return ChamferResult(metrics, d_pg, d_gp)


@dataclass
class GeometryResult:
    """Everything the geometry protocol produced for one prediction.

    Points live in the evaluation frame (ground truth normalised to [-1, 1]);
    ``transform`` maps the normalised prediction samples onto the GT (ICP, and the
    re-normalisation if used); ``pred_to_frame`` / ``gt_to_frame`` map the input meshes'
    coordinates into the frame, e.g. to draw heatmaps.
    """

    metrics: dict[str, float]
    pred_points: np.ndarray
    gt_points: np.ndarray
    d_pred_to_gt: np.ndarray
    d_gt_to_pred: np.ndarray
    transform: np.ndarray
    pred_to_frame: np.ndarray
    gt_to_frame: np.ndarray
    icp_info: dict = field(default_factory=dict)


def is_empty(mesh: trimesh.Trimesh | None) -> bool:
    """True for a missing prediction or one without any surface to sample."""
    return mesh is None or len(mesh.faces) == 0 or not mesh.area > 0


def _normalized_samples(mesh: trimesh.Trimesh, num_points: int, seed: int) -> tuple[np.ndarray, Normalization]:
    normalised, normalization = normalize_unit(mesh)
    return sample_surface(normalised, num_points, seed), normalization


def _rotation_only(T: np.ndarray) -> np.ndarray:
    R = np.eye(4)
    R[:3, :3] = T[:3, :3]
    return R


def _moment_matching(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Similarity mapping the centroid and RMS radius of ``points`` onto those of ``reference``.

    Unlike a bounding box these moments do not change when the points rotate.
    """
    center, ref_center = points.mean(axis=0), reference.mean(axis=0)
    scale = np.sqrt(((reference - ref_center) ** 2).sum(axis=1).mean() / ((points - center) ** 2).sum(axis=1).mean())
    T = np.eye(4)
    T[:3, :3] *= scale
    T[:3, 3] = ref_center - scale * center
    return T


def _align(pred_pts: np.ndarray, gt_pts: np.ndarray, icp: dict, rotation_invariant: bool) -> tuple[np.ndarray, dict]:
    """Similarity taking normalised prediction points onto the GT, and the ICP info.

    Literal protocol (``rotation_invariant=False``): ICP between the two [-1, 1] clouds.
    Rotation-invariant: the rotation is searched (all starts) after matching the clouds'
    centroid and RMS radius, the rotated prediction's box is normalised again in that
    GT-aligned orientation, then ICP refines from identity. An axis-aligned box grows when
    its shape rotates, so the literal order shrinks a rotated prediction before ICP.
    """
    if not rotation_invariant:
        return icp_align(pred_pts, gt_pts, **icp)
    search, info = icp_align(transform_points(pred_pts, _moment_matching(pred_pts, gt_pts)), gt_pts, **icp)
    R = _rotation_only(search)
    rotated, normalization = normalize_unit(transform_points(pred_pts, R))
    refine, refine_info = icp_align(rotated, gt_pts, **{**icp, "rotation_starts": 1})
    return refine @ normalization_matrix(normalization) @ R, {**refine_info, "start": info["start"]}


def _aligned_prediction(pred_mesh: trimesh.Trimesh | None, gt_pts: np.ndarray, num_points: int, seed: int,
                        icp: dict, rotation_invariant: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(aligned points, alignment of the normalised prediction, pred_to_frame, ICP info).

    An empty prediction becomes a single point at the origin, not aligned.
    """
    if is_empty(pred_mesh):
        return np.zeros((1, 3)), np.eye(4), np.eye(4), {"start": -1, "fitness": 0.0, "rmse": 0.0}
    pred_pts, normalization = _normalized_samples(pred_mesh, num_points, seed + 1)
    T, info = _align(pred_pts, gt_pts, {"seed": seed, **icp}, rotation_invariant)
    return transform_points(pred_pts, T), T, T @ normalization_matrix(normalization), info


def evaluate_geometry(pred_mesh: trimesh.Trimesh | None, gt_mesh: trimesh.Trimesh, *, num_points: int = 30000,
                      seed: int = 0, icp: dict | None = None, chamfer: dict | None = None,
                      rotation_invariant: bool = True) -> GeometryResult:
    """Run the geometry protocol: normalise both to [-1, 1], sample, ICP-align, measure.

    ``icp`` and ``chamfer`` are keyword arguments for :func:`icp_align` and
    :func:`chamfer_metrics` (e.g. a config section). GT samples use ``seed``, prediction
    samples ``seed + 1`` (identical meshes show the sampling floor, as every method does).
    ``rotation_invariant`` searches the rotation on moment-matched clouds and re-fits the
    prediction's box once rotated onto the GT; False is the literal normalise-then-ICP
    order, which penalises a rotated but otherwise perfect prediction through its larger
    axis-aligned box (CD x2 at 10 degrees). Predictions already in the GT's frame get
    nearly the same numbers either way.
    A missing or faceless prediction does not fail: it is replaced by one point at the
    origin, giving finite, clearly bad values and ``empty = 1``. Metrics also carry
    icp_rmse, icp_fitness, icp_start and the times time_icp_s and time_chamfer_s.
    """
    gt_pts, gt_normalization = _normalized_samples(gt_mesh, num_points, seed)
    start = time.perf_counter()
    pred_pts, T, pred_to_frame, info = _aligned_prediction(pred_mesh, gt_pts, num_points, seed, icp or {},
                                                           rotation_invariant)
    time_icp = time.perf_counter() - start
    start = time.perf_counter()
    result = chamfer_metrics(pred_pts, gt_pts, **(chamfer or {}))
    time_chamfer = time.perf_counter() - start
    metrics = {**result.metrics, "empty": float(is_empty(pred_mesh)), "icp_rmse": info["rmse"],
               "icp_fitness": info["fitness"], "icp_start": float(info["start"]),
               "time_icp_s": time_icp, "time_chamfer_s": time_chamfer}
    return GeometryResult(metrics, pred_pts, gt_pts, result.d_pred_to_gt, result.d_gt_to_pred, T,
                          pred_to_frame, normalization_matrix(gt_normalization), info)
