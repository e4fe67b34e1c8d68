"""Stage "novel views": the seeded novel cameras of one observability level and the ground
truth rendered from them (rendered once, shared by every method scored at that level).

The paper scores appearance on 8 random views at least 30 degrees from every source view of
the level, the same views for every method.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.stage import Stage
from stages.datasets.meshing import load_mesh
from stages.metrics.heatmaps import render_views
from stages.metrics.novel_views import select_novel_views
from stages.rendering.cameras import Camera
from stages.seeding import object_rng

if TYPE_CHECKING:
    from pipeline.context import Context

STAGE = Stage(
    name="novel_views", version=2,
    reads=("observability.name", "observability.num_views", "render.novel_views", "render.novel_min_angle",
           "render.distance", "render.size", "render.focal", "render.elevation_min", "render.elevation_max", "seed"),
    needs=("render_observations",),
    writes=("cameras.json", "gt_views.npz"),
    doc="Novel cameras away from the level's source views, and the ground truth rendered from them.")


@dataclass
class NovelViews:
    """Novel cameras (canonical frame) and the GT's (N, H, W, 3) renders from them on white."""

    cameras: list[Camera]
    gt_views: np.ndarray


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Select the level's novel views of each object and render its ground truth from them."""
    cfg, r = ctx.cfg, ctx.cfg.render
    for spec, views, out in zip(objects, upstream["render_observations"], out_dirs):
        sources = views.cameras[: cfg.observability.num_views]
        seed = int(object_rng(cfg.seed, spec.object_id, f"novel-{cfg.observability.name}").integers(2**31))
        cameras = select_novel_views(sources, n=r.novel_views, min_angle_deg=r.novel_min_angle, seed=seed,
                                     distance=r.distance, size=r.size, focal=r.focal,
                                     elevation_range=(r.elevation_min, r.elevation_max))
        (out / "cameras.json").write_text(json.dumps([c.to_dict() for c in cameras]))
        np.savez_compressed(out / "gt_views.npz", views=render_views(load_mesh(views.gt_path), cameras))


def load(entry: Path) -> NovelViews:
    """Read an entry back."""
    with np.load(entry / "gt_views.npz") as data:
        gt_views = data["views"]
    return NovelViews([Camera.from_dict(c) for c in json.loads((entry / "cameras.json").read_text())], gt_views)
