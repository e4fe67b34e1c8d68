"""Score one predicted object against its ground truth: geometry, novel views, figures.

Geometry follows the paper's protocol (:func:`evaluate_geometry`); novel views render the
prediction as given and the ground truth, both in the canonical frame, on white.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import trimesh

from stages.metrics.chamfer import GeometryResult, evaluate_geometry, is_empty
from stages.metrics.heatmaps import error_figure, render_views
from stages.metrics.perceptual import PerceptualMetric
from stages.rendering.cameras import Camera


@dataclass
class ObjectScore:
    """Flat float metrics, named uint8 images (novel_views, error_figure) and the geometry details."""

    metrics: dict[str, float]
    images: dict[str, np.ndarray] = field(default_factory=dict)
    geometry: GeometryResult | None = None


def camera_in_frame(camera: Camera, to_frame: np.ndarray) -> Camera:
    """The camera seeing a mesh mapped by the similarity ``to_frame`` exactly as before.

    The centre is mapped, the orientation and intrinsics are kept: scaling the scene and the
    camera distance together leaves the image unchanged.
    """
    pose = camera.cam_to_world.copy()
    pose[:3, 3] = to_frame[:3, :3] @ pose[:3, 3] + to_frame[:3, 3]
    return Camera(camera.K.copy(), pose, camera.width, camera.height)


def _figure(pred_mesh: trimesh.Trimesh | None, gt_mesh: trimesh.Trimesh, result: GeometryResult,
            cameras: list[Camera], vmax: float, gt_views: np.ndarray) -> np.ndarray:
    """The error figure in the evaluation frame; its GT row is the GT's novel views (the cameras
    move with the GT, so the frame change leaves those images as they are, to float rounding)."""
    pred_aligned = None if is_empty(pred_mesh) else pred_mesh.copy().apply_transform(result.pred_to_frame)
    gt_normalised = gt_mesh.copy().apply_transform(result.gt_to_frame)
    frame_cameras = [camera_in_frame(c, result.gt_to_frame) for c in cameras]
    return error_figure(pred_aligned, gt_normalised, result, frame_cameras, vmax, gt_views)


def _timed_render(mesh: trimesh.Trimesh | None, cameras: list[Camera]) -> tuple[np.ndarray, float]:
    """:func:`render_views` and its wall seconds (it runs beside the geometry, in a thread)."""
    tick = time.perf_counter()
    return render_views(mesh, cameras), time.perf_counter() - tick


def score_object(pred_mesh: trimesh.Trimesh | None, gt_mesh: trimesh.Trimesh, novel_cameras: list[Camera], *,
                 num_points: int = 30000, seed: int = 0, icp: dict | None = None, chamfer: dict | None = None,
                 perceptual: PerceptualMetric | None = None, figure_views: int = 0,
                 heatmap_vmax: float = 0.05, gt_views: np.ndarray | None = None,
                 rotation_invariant: bool = True) -> ObjectScore:
    """All metrics and images for one object (an empty or missing prediction scores, badly).

    Geometry: :func:`evaluate_geometry` with ``icp`` / ``chamfer`` keyword arguments and
    ``rotation_invariant``.
    Novel views: prediction and GT rendered from ``novel_cameras`` (canonical frame) and
    compared by ``perceptual`` (skipped when None); an empty prediction renders white.
    ``figure_views``: the error figure from the first that many novel cameras (0: no figure),
    whose heatmaps saturate at ``heatmap_vmax`` ([-1, 1] frame units). ``gt_views``: the GT
    already rendered by :func:`render_views` for ``novel_cameras``, to render it once when
    scoring several methods on one object. The novel views render in the rendering worker
    while the geometry is computed here (a thread waits on the worker), so most of their time
    is hidden. Metrics add time_render_s (the renders' own wall time), time_render_wait_s (what
    was left to wait for after the geometry), time_perceptual_s, time_figure_s and
    time_total_s to the geometry timings.
    """
    start = time.perf_counter()
    with ThreadPoolExecutor(1) as renderer:
        # The render thread pickles its own copies: a trimesh fills its caches as it is read,
        # and the geometry below reads the same meshes meanwhile.
        pred_render = renderer.submit(_timed_render, None if is_empty(pred_mesh) else pred_mesh.copy(), novel_cameras)
        gt_render = renderer.submit(_timed_render, gt_mesh.copy(), novel_cameras) if gt_views is None else None
        geometry = evaluate_geometry(pred_mesh, gt_mesh, num_points=num_points, seed=seed, icp=icp, chamfer=chamfer,
                                     rotation_invariant=rotation_invariant)
        metrics = dict(geometry.metrics)
        tick = time.perf_counter()
        pred_views, render_s = pred_render.result()
        if gt_render is not None:
            gt_views, gt_render_s = gt_render.result()
            render_s += gt_render_s
    metrics["time_render_s"] = render_s
    metrics["time_render_wait_s"] = time.perf_counter() - tick
    images = {"novel_views": np.concatenate([np.concatenate(list(v), axis=1) for v in (pred_views, gt_views)])}
    tick = time.perf_counter()
    if perceptual is not None:
        metrics.update(perceptual.compare(pred_views, gt_views))
    metrics["time_perceptual_s"] = time.perf_counter() - tick
    tick = time.perf_counter()
    if figure_views:
        images["error_figure"] = _figure(pred_mesh, gt_mesh, geometry, novel_cameras[:figure_views], heatmap_vmax,
                                         gt_views[:figure_views])
    metrics["time_figure_s"] = time.perf_counter() - tick
    metrics["time_total_s"] = time.perf_counter() - start
    return ObjectScore(metrics, images, geometry)
