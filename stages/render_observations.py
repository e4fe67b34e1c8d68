"""Stage "render observations": the normalised ground-truth mesh and the RGB-D views a user
would have captured, one seeded selection per object.

Observability is not read here: its levels are nested prefixes of this one selection (the
first n views), so an observability sweep renders once.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from omegaconf import DictConfig
from PIL import Image

from pipeline.stage import Stage
from stages.rendering.cameras import Camera, orbit_camera, project
from stages.rendering.render import render_mesh_views
from stages.seeding import object_rng

if TYPE_CHECKING:
    from pipeline.context import Context
    from stages.datasets.loaders import ObjectSpec
    from stages.rendering.render import RenderResult

STAGE = Stage(
    name="render_observations", version=6,
    reads=("dataset._target_", "dataset.name", "dataset.base_seed", "dataset.mesh_resolution", "dataset.extent",
           "dataset.up", "render.size", "render.focal", "render.distance", "render.ring_views", "render.ring_elevation",
           "render.random_views", "render.elevation_min", "render.elevation_max", "render.max_views", "seed"),
    writes=("gt.glb", "views.npz", "cameras.json", "contact_sheet.png"),
    figures=("contact_sheet.png",),
    doc="Normalised GT mesh and RGB / mask / depth of the seeded view selection (levels are its prefixes).")


@dataclass
class RenderedViews:
    """One object's views: (V, H, W, 3) uint8 RGB, (V, H, W) mask and metric z-depth (0 = no hit),
    their cameras (canonical frame), and the ground-truth mesh file."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    cameras: list[Camera]
    gt_path: Path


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


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Render each object into its entry folder."""
    for spec, out in zip(objects, out_dirs):
        render_object(ctx.cfg, spec, out)


def render_object(cfg: DictConfig, spec: ObjectSpec, out: Path) -> None:
    """The views of one object, its exported mesh and a contact sheet of what was observed."""
    mesh = spec.load()
    rng = object_rng(cfg.seed, spec.object_id, "views")
    views = select_views(candidate_cameras(cfg, rng), cfg.render.max_views, rng)
    renders = render_mesh_views(mesh, views)
    np.savez_compressed(out / "views.npz", rgb=np.stack([r.rgb for r in renders]),
                        mask=np.stack([r.mask for r in renders]), depth=np.stack([r.depth for r in renders]))
    (out / "cameras.json").write_text(json.dumps([c.to_dict() for c in views]))
    mesh.export(out / "gt.glb")
    sheet = contact_sheet(renders)
    cloud = point_cloud_view(np.stack([r.depth for r in renders]), views, overview_camera(views[0]))
    Image.fromarray(np.concatenate([sheet, _pad_width(cloud, sheet.shape[1])], axis=0)).save(out / "contact_sheet.png")


def overview_camera(like: Camera) -> Camera:
    """A fixed oblique camera (azimuth 45, elevation 35) for the point-cloud picture."""
    return orbit_camera(45.0, 35.0, float(np.linalg.norm(like.center)), like.width, like.height, float(like.K[0, 0]))


def contact_sheet(renders: list[RenderResult]) -> np.ndarray:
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
    """The partial point cloud of all rendered views splatted into another view (coloured by view)."""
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


def load(entry: Path) -> RenderedViews:
    """Read an entry back."""
    with np.load(entry / "views.npz") as data:
        rgb, mask, depth = data["rgb"], data["mask"], data["depth"]
    cameras = [Camera.from_dict(c) for c in json.loads((entry / "cameras.json").read_text())]
    return RenderedViews(rgb, mask, depth, cameras, entry / "gt.glb")
