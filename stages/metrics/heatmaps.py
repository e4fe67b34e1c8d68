"""Error heatmaps like the paper's figures: sided distances painted on the surfaces.

Prediction-to-GT distances on the prediction's surface show spurious geometry;
GT-to-prediction distances on the GT's surface show holes and missing parts.
"""
from __future__ import annotations

import math

import matplotlib
import numpy as np
import trimesh
from PIL import Image, ImageDraw
from scipy.spatial import cKDTree

from stages.metrics.chamfer import GeometryResult
from stages.rendering.cameras import Camera
from stages.rendering.render import render_mesh_views

COLORMAP = "jet"
_TITLE_HEIGHT = 14
_BAR_HEIGHT = 10


def error_colors(distances: np.ndarray, vmax: float) -> np.ndarray:
    """RGBA uint8 (N,4) colours of distances: blue at 0, red at ``vmax`` and beyond."""
    values = np.clip(np.asarray(distances, dtype=np.float64) / vmax, 0.0, 1.0)
    return (matplotlib.colormaps[COLORMAP](values) * 255).round().astype(np.uint8)


def _subdivided(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """Copy with every edge shorter than ``max_edge``, so vertex colours resolve the error."""
    longest = float(mesh.edges_unique_length.max())
    if longest <= max_edge:
        return trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False)
    return mesh.subdivide_to_size(max_edge, max_iter=math.ceil(math.log2(longest / max_edge)) + 1)


def heatmap_mesh(mesh: trimesh.Trimesh, points: np.ndarray, distances: np.ndarray, vmax: float,
                 max_edge: float = 0.05) -> trimesh.Trimesh:
    """Copy of ``mesh`` whose vertices take the colour of the nearest sampled point's distance.

    ``points`` (N,3) and ``distances`` (N,) come from the metric (same frame as ``mesh``);
    long edges are first subdivided to ``max_edge`` so a low-poly mesh still shows detail.
    """
    fine = _subdivided(mesh, max_edge)
    _, nearest = cKDTree(points).query(fine.vertices, workers=-1)
    fine.visual = trimesh.visual.ColorVisuals(fine, vertex_colors=error_colors(distances[nearest], vmax))
    return fine


def _white(camera: Camera) -> np.ndarray:
    return np.full((camera.height, camera.width, 3), 255, dtype=np.uint8)


def render_views(mesh: trimesh.Trimesh | None, cameras: list[Camera]) -> np.ndarray:
    """uint8 (V,H,W,3): the mesh rendered on white from each camera (all white if ``mesh`` is None)."""
    if mesh is None:
        return np.stack([_white(c) for c in cameras])
    return np.stack([r.rgb for r in render_mesh_views(mesh, cameras)])


def _titled(image: np.ndarray, title: str) -> np.ndarray:
    band = Image.new("RGB", (image.shape[1], _TITLE_HEIGHT), "white")
    ImageDraw.Draw(band).text((3, 1), title, fill="black")
    return np.concatenate([np.asarray(band), image], axis=0)


def color_bar(width: int, vmax: float) -> np.ndarray:
    """A horizontal colour bar (uint8, RGB) labelled with its range 0 .. vmax."""
    gradient = error_colors(np.linspace(0.0, vmax, width), vmax)[:, :3]
    bar = np.repeat(gradient[None], _BAR_HEIGHT, axis=0)
    return _titled(bar, f"distance 0 (blue) .. {vmax:g} (red) in the [-1, 1] frame")


def error_figure(pred_mesh_aligned: trimesh.Trimesh | None, gt_mesh_normalised: trimesh.Trimesh,
                 result: GeometryResult, cameras: list[Camera], vmax: float,
                 gt_views: np.ndarray | None = None) -> np.ndarray:
    """PNG-ready uint8 figure: prediction, GT, pred->GT heatmap on the prediction, GT->pred on the GT.

    Meshes and cameras are in the evaluation frame of ``result`` (GT normalised to [-1, 1],
    prediction ICP-aligned to it); an empty prediction gives white prediction rows.
    ``gt_views``: the ground truth's row already rendered from these views (:func:`render_views`
    of the GT in any frame with the cameras moved with it), so it is not rendered again.
    """
    pred_heat = None if pred_mesh_aligned is None else heatmap_mesh(
        pred_mesh_aligned, result.pred_points, result.d_pred_to_gt, vmax)
    gt_heat = heatmap_mesh(gt_mesh_normalised, result.gt_points, result.d_gt_to_pred, vmax)
    gt_row = render_views(gt_mesh_normalised, cameras) if gt_views is None else gt_views
    rows = [("prediction (aligned)", render_views(pred_mesh_aligned, cameras)), ("ground truth", gt_row),
            ("prediction -> GT distance, on the prediction", render_views(pred_heat, cameras)),
            ("GT -> prediction distance, on the GT", render_views(gt_heat, cameras))]
    strips = [_titled(np.concatenate(list(views), axis=1), title) for title, views in rows]
    return np.concatenate([*strips, color_bar(strips[0].shape[1], vmax)], axis=0)
