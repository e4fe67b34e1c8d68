"""Stage "ICP-align and score": the paper's geometry metrics, novel-view metrics, pictures.

Geometry: both meshes normalised to [-1, 1] independently, ICP (several rotation starts),
30,000 surface samples each, CD / SD / F-score (definitions in conf/score and the README).
Novel views: the level's 8 seeded views >= 30 degrees from every source view, identical for
every method. Also the voxel IoU against the ground truth in the canonical frame.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from omegaconf import DictConfig, OmegaConf
from PIL import Image

from pipeline.stage import Stage
from stages.datasets.meshing import occupancy_grid
from stages.rendering.cameras import Camera

STAGE = Stage(
    name="align_score", version=1,
    reads=("score", "observability.name"),
    needs=("decode", "render_observations"),
    writes=("metrics.json",),
    doc="Per-object metrics (CD, SD, F-score, IoU, perceptual, PSNR, SSIM) and figures.")


def voxel_iou(logits: np.ndarray, gt_mesh: trimesh.Trimesh, threshold: float) -> float:
    """IoU of predicted occupancy (logit > threshold) and the GT's solid occupancy at the same R."""
    gt = occupancy_grid(gt_mesh, logits.shape[0])
    pred = logits > threshold
    union = np.logical_or(gt, pred).sum()
    return float(np.logical_and(gt, pred).sum() / union) if union else 1.0


def run(cfg: DictConfig, pred_mesh: trimesh.Trimesh | None, logits: np.ndarray, gt_mesh: trimesh.Trimesh,
        novel: list[Camera], perceptual, out: Path, gt_views: np.ndarray | None = None) -> dict:
    """Score one object into ``out``; returns its metrics. ``gt_views``: the GT already
    rendered from ``novel`` (the render stage stores them), so only the prediction is rendered."""
    from stages.metrics.scoring import score_object

    s = cfg.score
    result = score_object(pred_mesh, gt_mesh, novel, num_points=s.num_points, seed=cfg.seed,
                          icp=OmegaConf.to_container(s.icp), chamfer=OmegaConf.to_container(s.chamfer),
                          perceptual=perceptual, figure_cameras=novel[:2] if s.figures else None, gt_views=gt_views)
    metrics = dict(result.metrics)
    metrics["iou"] = voxel_iou(logits.astype(np.float32), gt_mesh, cfg.decode.threshold)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    for name, image in result.images.items():
        Image.fromarray(image).save(out / f"{name}.png")
    return metrics
