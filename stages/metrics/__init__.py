"""Evaluation metrics: geometry (normalise, ICP, Chamfer / sided distance / F-score), novel-view
perceptual metrics, error heatmaps and per-object scoring.

Reads meshes and images only (no pipeline, tracking or backbone imports), so it can be
used from a notebook.
"""
from stages.metrics.alignment import (cube_rotations, icp_align, normalization_matrix, normalize_unit, sample_surface,
                                      transform_points)
from stages.metrics.chamfer import ChamferResult, GeometryResult, chamfer_metrics, evaluate_geometry, is_empty
from stages.metrics.heatmaps import color_bar, error_colors, error_figure, heatmap_mesh, render_views
from stages.metrics.novel_views import select_novel_views
from stages.metrics.perceptual import PSNR_CAP_DB, PerceptualMetric, backbone_weight_path, psnr, to_tensor
from stages.metrics.scoring import ObjectScore, camera_in_frame, score_object

__all__ = [
    "ChamferResult", "GeometryResult", "ObjectScore", "PSNR_CAP_DB", "PerceptualMetric", "backbone_weight_path",
    "camera_in_frame", "chamfer_metrics", "color_bar", "cube_rotations", "error_colors", "error_figure",
    "evaluate_geometry", "heatmap_mesh", "icp_align", "is_empty", "normalization_matrix", "normalize_unit",
    "psnr", "render_views", "sample_surface", "score_object", "select_novel_views",
    "to_tensor", "transform_points",
]
