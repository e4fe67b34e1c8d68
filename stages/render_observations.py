"""Stage "render observations": ground-truth mesh, the selected RGB-D views, nested view
selection per observability level, and the novel views used for scoring.

Observability is not read here: one entry serves low, medium and high (the levels are
nested prefixes of the same seeded selection), so an observability sweep renders once.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from PIL import Image

from pipeline.stage import Stage
from stages.datasets.loaders import ObjectSpec
from stages.rendering.cameras import Camera, orbit_camera, project
from stages.rendering.render import render_mesh

LEVELS = {"low": 1, "medium": 2, "high": 5}

STAGE = Stage(
    name="render_observations", version=4,
    reads=("dataset.name", "dataset.base_seed", "dataset.mesh_resolution", "dataset.extent", "render", "seed"),
    writes=("gt.glb", "views.npz", "selection.json", "novel_gt.npz", "contact_sheet.png"),
    doc="Normalised GT mesh, RGB/mask/depth of the selected views, nested selections and novel views "
        "(cameras and the GT rendered from them, so scoring renders only the prediction).")


def object_rng(seed: int, object_id: str, salt: str) -> np.random.Generator:
    """A generator seeded by (seed, object, purpose): independent of batch order."""
    digest = hashlib.sha256(f"{seed}:{object_id}:{salt}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def candidate_cameras(cfg: DictConfig, rng: np.random.Generator) -> list[Camera]:
    """The 360-degree pool: a fixed ring plus seeded random views."""
    r = cfg.render
    ring = [orbit_camera(360.0 * k / r.ring_views, r.ring_elevation, r.distance, r.size, r.size, r.focal)
            for k in range(r.ring_views)]
    rand = [orbit_camera(rng.uniform(0, 360), rng.uniform(r.elevation_min, r.elevation_max), r.distance,
                         r.size, r.size, r.focal) for _ in range(r.random_views)]
    return ring + rand


def select_views(pool: list[Camera], count: int, rng: np.random.Generator) -> list[Camera]:
    """``count`` distinct views in random order; prefixes give the nested levels."""
    if count > len(pool):
        raise ValueError(f"render.max_views={count} exceeds the {len(pool)} candidate views")
    return [pool[i] for i in rng.permutation(len(pool))[:count]]


def run(cfg: DictConfig, spec: ObjectSpec, out: Path) -> None:
    """Render one object into ``out`` (a temporary entry folder)."""
    from stages.datasets.meshing import load_mesh
    from stages.metrics.heatmaps import render_views
    from stages.metrics.novel_views import select_novel_views

    mesh = spec.load()
    rng = object_rng(cfg.seed, spec.object_id, "views")
    views = select_views(candidate_cameras(cfg, rng), cfg.render.max_views, rng)
    renders = [render_mesh(mesh, cam) for cam in views]
    np.savez_compressed(out / "views.npz", rgb=np.stack([r.rgb for r in renders]),
                        mask=np.stack([r.mask for r in renders]), depth=np.stack([r.depth for r in renders]))
    selection = {"cameras": [c.to_dict() for c in views], "levels": {}, "novel": {}}
    for level, n in LEVELS.items():
        n = min(n, len(views))
        selection["levels"][level] = list(range(n))
        novel = select_novel_views(views[:n], n=cfg.render.novel_views, min_angle_deg=cfg.render.novel_min_angle,
                                   seed=int(object_rng(cfg.seed, spec.object_id, f"novel-{level}").integers(2**31)),
                                   distance=cfg.render.distance, size=cfg.render.size, focal=cfg.render.focal,
                                   elevation_range=(cfg.render.elevation_min, cfg.render.elevation_max))
        selection["novel"][level] = [c.to_dict() for c in novel]
    (out / "selection.json").write_text(json.dumps(selection))
    mesh.export(out / "gt.glb")
    gt = load_mesh(out / "gt.glb")
    np.savez_compressed(out / "novel_gt.npz", **{level: render_views(gt, [Camera.from_dict(c) for c in cams])
                                                 for level, cams in selection["novel"].items()})
    novel = Camera.from_dict(selection["novel"]["high"][0])
    sheet = contact_sheet(renders)
    cloud = point_cloud_view(np.stack([r.depth for r in renders]), views, novel)
    Image.fromarray(np.concatenate([sheet, _pad_width(cloud, sheet.shape[1])], axis=0)).save(out / "contact_sheet.png")


def contact_sheet(renders) -> np.ndarray:
    """Rows: RGB, mask, depth (normalised) of every selected view."""
    rows = [np.concatenate([r.rgb for r in renders], axis=1),
            np.concatenate([np.repeat(r.mask[..., None] * 255, 3, -1).astype(np.uint8) for r in renders], axis=1)]
    depth = np.concatenate([r.depth for r in renders], axis=1)
    valid = depth > 0
    norm = np.zeros_like(depth)
    if valid.any():
        lo, hi = depth[valid].min(), depth[valid].max()
        norm[valid] = 1 - (depth[valid] - lo) / max(hi - lo, 1e-6)
    rows.append(np.repeat((norm[..., None] * 255).astype(np.uint8), 3, -1))
    return np.concatenate(rows, axis=0)


def point_cloud_view(depths: np.ndarray, views: list[Camera], camera: Camera) -> np.ndarray:
    """The partial point cloud of all rendered views splatted into a novel view (coloured by view)."""
    from stages.observations import from_views

    image = np.full((camera.height, camera.width, 3), 255, np.uint8)
    palette = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189]], np.uint8)
    for k in range(len(views)):
        pts = from_views(depths, views, [k]).points if (depths[k] > 0).any() else np.zeros((0, 3))
        u, v, _ = project(pts, camera)
        ok = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        image[v[ok], u[ok]] = palette[k % len(palette)]
    return image


def _pad_width(image: np.ndarray, width: int) -> np.ndarray:
    out = np.full((image.shape[0], width, 3), 255, np.uint8)
    out[:, : image.shape[1]] = image[:, :width]
    return out


def load(entry: Path) -> dict:
    """Read an entry back: arrays, cameras, selections."""
    with np.load(entry / "views.npz") as data:
        arrays = {k: data[k] for k in data.files}
    sel = json.loads((entry / "selection.json").read_text())
    arrays["cameras"] = [Camera.from_dict(c) for c in sel["cameras"]]
    arrays["levels"] = sel["levels"]
    arrays["novel"] = {k: [Camera.from_dict(c) for c in v] for k, v in sel["novel"].items()}
    with np.load(entry / "novel_gt.npz") as novel_gt:
        arrays["novel_gt"] = {k: novel_gt[k] for k in novel_gt.files}
    arrays["gt_path"] = entry / "gt.glb"
    return arrays
