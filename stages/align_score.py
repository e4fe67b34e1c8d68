"""Stage "ICP-align and score": the paper's geometry metrics, novel-view metrics, pictures.

Geometry: both meshes normalised to [-1, 1] independently, ICP (several rotation starts),
30,000 surface samples each, CD / SD / F-score (definitions in conf/score and docs/scoring.md).
Novel views: the level's seeded views >= 30 degrees from every source view, identical for
every method. Also the voxel IoU against the ground truth in the canonical frame.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from omegaconf import OmegaConf
from PIL import Image

from pipeline.stage import Stage
from stages.datasets.meshing import load_mesh, occupancy_grid

if TYPE_CHECKING:
    from pipeline.context import Context
    from stages.metrics.perceptual import PerceptualMetric

STAGE = Stage(
    name="align_score", version=2,
    reads=("score", "decode.threshold", "seed"),
    needs=("decode", "render_observations", "novel_views"),
    writes=("metrics.json",),
    figures=("novel_views.png", "error_figure.png"),
    doc="Per-object metrics (CD, SD, F-score, IoU, perceptual, PSNR, SSIM) and figures.")


@dataclass
class Scores:
    """One object's metrics (flat floats)."""

    metrics: dict[str, float]


def voxel_iou(logits: np.ndarray, gt_mesh: trimesh.Trimesh, threshold: float) -> float:
    """IoU of predicted occupancy (logit > threshold) and the GT's solid occupancy at the same R."""
    gt = occupancy_grid(gt_mesh, logits.shape[0])
    pred = logits > threshold
    union = np.logical_or(gt, pred).sum()
    return float(np.logical_and(gt, pred).sum() / union) if union else 1.0


def volume_terms(logits: np.ndarray, gt: np.ndarray, threshold: float) -> dict[str, float]:
    """A shape's occupied voxels (logit > ``threshold``) against the ground truth's boolean
    occupancy ``gt`` at the same resolution: ratio (its voxels over the truth's), missed and
    extra (the truth's voxels left empty, its voxels outside the truth; fractions of the
    truth's voxels). What CD, which normalises scale away, does not see."""
    pred, truth = logits > threshold, gt.astype(bool)
    count = max(int(truth.sum()), 1)
    return {"ratio": float(pred.sum() / count), "missed": float((truth & ~pred).sum() / count),
            "extra": float((pred & ~truth).sum() / count)}


UNCERTAIN_BAND = (0.1, 0.9)
"""Occupancy probabilities inside this band are uncertain: for one sample the decoder's soft band
at its surface, for an ensemble (``sampler.ensemble``) also the voxels its members disagree on."""


def uncertain_voxels(logits: np.ndarray, band: tuple[float, float] = UNCERTAIN_BAND) -> np.ndarray:
    """The voxels (boolean, the grid's shape) whose occupancy probability lies strictly inside ``band``."""
    probability = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    return (probability > band[0]) & (probability < band[1])


def uncertainty_terms(logits: np.ndarray, gt: np.ndarray, threshold: float,
                      band: tuple[float, float] = UNCERTAIN_BAND) -> dict[str, float]:
    """Whether a shape's uncertain voxels (occupancy probability strictly inside ``band``) are
    where it is wrong (occupied at logit > ``threshold`` where the truth ``gt`` is empty, or the
    reverse): ``share``, the uncertain voxels as a fraction of the truth's; ``errors_flagged``,
    the fraction of its wrong voxels that are uncertain; ``uncertain_wrong``, the fraction of
    the uncertain voxels that are wrong. Says whether an ensemble's disagreement is a usable
    map of where to look again."""
    uncertain = uncertain_voxels(logits, band)
    wrong = (logits > threshold) != gt.astype(bool)
    flagged = int((wrong & uncertain).sum())
    return {"share": float(uncertain.sum() / max(int(gt.astype(bool).sum()), 1)),
            "errors_flagged": float(flagged / max(int(wrong.sum()), 1)),
            "uncertain_wrong": float(flagged / max(int(uncertain.sum()), 1))}


def perceptual_metric(ctx: Context) -> PerceptualMetric:
    """The configured perceptual metric, built once per context; it keeps the ground truth's
    features for views scored again in the process within ``perceptual_reference_mb`` (memory,
    not results: the key is not among the stage's reads)."""
    from stages.metrics.perceptual import PerceptualMetric

    p, budget = ctx.cfg.score.perceptual, ctx.cfg.perceptual_reference_mb
    return ctx.resource(f"perceptual:{p.net}/{p.fallback_net}/{budget}",
                        lambda: PerceptualMetric(net=p.net, fallback_net=p.fallback_net, reference_mb=budget))


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Score each object's decoded mesh against its ground truth."""
    from stages.metrics.scoring import score_object

    cfg, s = ctx.cfg, ctx.cfg.score
    perceptual = perceptual_metric(ctx)
    for decoded, views, novel, out in zip(upstream["decode"], upstream["render_observations"], upstream["novel_views"],
                                          out_dirs):
        gt_mesh = load_mesh(views.gt_path)
        result = score_object(decoded.mesh, gt_mesh, novel.cameras, num_points=s.num_points, seed=cfg.seed,
                              icp=OmegaConf.to_container(s.icp), chamfer=OmegaConf.to_container(s.chamfer),
                              perceptual=perceptual, figure_views=2 if s.figures else 0,
                              gt_views=novel.gt_views)
        metrics = dict(result.metrics)
        metrics["iou"] = voxel_iou(decoded.logits, gt_mesh, cfg.decode.threshold)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
        for name, image in result.images.items():
            Image.fromarray(image).save(out / f"{name}.png")


def load(entry: Path) -> Scores:
    """Read an entry back."""
    return Scores(json.loads((entry / "metrics.json").read_text()))
