"""Stage "decode": latent -> occupancy logits -> coloured mesh (.glb, .ply).

For a method that guides with the observations (`Method.uses_likelihood`) and
`guidance.fill_hidden` > 0, the hidden cavities of the logits are filled before meshing
(stages/guidance/hidden.py): free space no ray saw, enclosed and at least that many voxels
from the seen free space and bounded by the sample's own occupancy in at least
`guidance.fill_enclosure` of the six axis directions, when the rays come from at least
`guidance.fill_min_views` camera centres; `guidance.fill_closed` also fills the free space the
sample seals off completely and no ray saw, at any number of views. The rays are those the sample
was guided by (its key, upstream of this one, holds what fixes them). An ensemble's members
(`sampler.ensemble`) are decoded one by one and their occupancy probabilities averaged first.

Appearance for the embedded backbone: each vertex takes the colour of the first
conditioning view that sees it (projection with a depth test against the predicted
surface); unseen vertices take the nearest seen colour.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from scipy.spatial import cKDTree
from skimage import measure

from hydra.utils import instantiate
from omegaconf import DictConfig

from pipeline.stage import Stage
from stages.datasets.meshing import outward
from stages.guidance.hidden import fill_hidden
from stages.inputs import level_rays
from stages.methods.ours import likelihood_rays
from stages.rendering.cameras import Camera, project
from stages.rendering.render import render_depths
from stages.seeding import noise_seed

if TYPE_CHECKING:
    from pipeline.context import Context
    from stages.backbones.base import Backbone

BASE_READS = ("decode", "backbone._target_", "backbone.name", "backbone.fingerprint")
FILL_FILE = "hidden_fill.json"
MEAN_PROBABILITY_EPS = 1e-6
FILL_READS = ("guidance.fill_hidden", "guidance.fill_enclosure", "guidance.fill_min_views")


def fills_hidden(cfg: DictConfig) -> bool:
    """Whether this decode fills hidden cavities or closed voids: a method guided by the
    observations and guidance.fill_hidden > 0 or guidance.fill_closed (baselines never see the
    rays here either)."""
    g = cfg.guidance
    return (g.fill_hidden > 0 or g.fill_closed) and instantiate(cfg.method).uses_likelihood


def stage(cfg: DictConfig) -> Stage:
    """The declaration: with filling the key also holds the fill settings (fill_closed only when
    on, so the entries decoded before it existed keep their keys)."""
    fill = fills_hidden(cfg)
    closed = ("guidance.fill_closed",) if fill and cfg.guidance.fill_closed else ()
    reads = BASE_READS + (FILL_READS if fill else ()) + closed
    writes = ("logits.npy", "pred.glb", "pred.ply") + ((FILL_FILE,) if fill else ())
    return Stage(name="decode", version=3, reads=reads, needs=("sample", "render_observations"), writes=writes,
                 batch="backbone.batch_size", shapes=("pred.ply",),
                 doc="Occupancy logits (hidden cavities filled for guided methods) and a coloured marching-cubes mesh.")


@dataclass
class Decoded:
    """One object's occupancy logits (R, R, R) float32 and its entry (the meshes are read on demand)."""

    logits: np.ndarray
    entry: Path

    @property
    def mesh(self) -> trimesh.Trimesh | None:
        """The predicted mesh, or None for an empty prediction."""
        return load_mesh(self.entry)


def logits_to_mesh(logits: np.ndarray, threshold: float = 0.0, upsample: int = 1) -> trimesh.Trimesh | None:
    """Marching cubes of logits (R,R,R) at ``threshold`` in the canonical frame; None if empty."""
    vol = torch.from_numpy(logits.astype(np.float32))[None, None]
    if upsample > 1:
        vol = F.interpolate(vol, scale_factor=upsample, mode="trilinear", align_corners=False)
    vol = vol[0, 0].numpy()
    if not (vol > threshold).any():
        return None
    R = vol.shape[0]
    padded = np.pad(vol, 1, constant_values=min(float(vol.min()), threshold) - 10.0)
    verts, faces, _, _ = measure.marching_cubes(padded, level=threshold)
    verts = (verts - 1 + 0.5) / R - 0.5
    return outward(trimesh.Trimesh(verts, faces, process=True))


def colour_from_views(mesh: trimesh.Trimesh, rgbs: list[np.ndarray], cameras: list[Camera],
                      tolerance: float = 0.03) -> np.ndarray:
    """Per-vertex RGBA from the views that see each vertex; the rest from the nearest seen vertex."""
    colors = np.zeros((len(mesh.vertices), 3), np.uint8)
    seen = np.zeros(len(mesh.vertices), bool)
    for rgb, cam, depth in zip(rgbs, cameras, render_depths(mesh, cameras)):
        u, v, z = project(mesh.vertices, cam)
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        ok = np.zeros_like(inside)
        d = depth[v[inside], u[inside]]
        ok[inside] = (d > 0) & (np.abs(d - z[inside]) < tolerance)
        new = ok & ~seen
        colors[new] = rgb[v[new], u[new]]
        seen |= ok
    if seen.any() and (~seen).any():
        _, nearest = cKDTree(mesh.vertices[seen]).query(mesh.vertices[~seen])
        colors[~seen] = colors[seen][nearest]
    elif not seen.any():
        colors[:] = 160
    return np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], axis=1)


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Decode the batch's latents, mesh each one and colour it from the views that conditioned it."""
    cfg, backbone = ctx.cfg, ctx.backbone
    logits = decoded_logits(backbone, upstream["sample"])
    views_list = upstream["render_observations"]
    if fills_hidden(cfg):
        logits = np.stack([_filled(cfg, spec, views, lg, out) for spec, views, lg, out
                           in zip(objects, views_list, logits, out_dirs)])
    for lg, sample, views, out in zip(logits, upstream["sample"], views_list, out_dirs):
        used = range(sample.views_used)
        write_entry(out, lg, cfg.decode.threshold, cfg.decode.upsample, [views.rgb[i] for i in used],
                    [views.cameras[i] for i in used])


def decoded_logits(backbone: Backbone, samples: list) -> np.ndarray:
    """The batch's occupancy logits (B, R, R, R): each sample's decoded logits, or for an ensemble
    (``sampler.ensemble``) the logits of its members' mean occupancy probability."""
    stacked = np.stack([sample.latents for sample in samples])
    with torch.no_grad():
        members = [backbone.decode_logits(torch.from_numpy(np.ascontiguousarray(stacked[:, k])).to(backbone.device)).cpu()
                   for k in range(stacked.shape[1])]
    return mean_occupancy_logits(torch.stack(members)).numpy()


def mean_occupancy_logits(member_logits: torch.Tensor) -> torch.Tensor:
    """Logits of the mean occupancy probability over the first axis (K, ...): the ensemble's
    per-voxel posterior occupancy, whose 0.5 level is the surface most members agree on; one
    member is returned as it is. Probabilities are clamped to [1e-6, 1 - 1e-6] (logits +-13.8)."""
    if len(member_logits) == 1:
        return member_logits[0]
    mean = torch.sigmoid(member_logits.double()).mean(0)
    return torch.logit(mean.clamp(MEAN_PROBABILITY_EPS, 1 - MEAN_PROBABILITY_EPS)).to(member_logits.dtype)


def _filled(cfg: DictConfig, spec, views, logits: np.ndarray, out: Path) -> np.ndarray:
    """One object's logits with its hidden cavities filled, the count written beside them; its rays
    are built here, one object at a time (a batch of them at five views is about 400 MB)."""
    rays = likelihood_rays(level_rays(cfg, spec.object_id, views, noise_seed(cfg.seed, spec.object_id)))
    g = cfg.guidance
    filled, count = fill_hidden(logits, rays, cfg.decode.threshold, g.fill_hidden, g.fill_enclosure, g.fill_min_views,
                                g.fill_closed)
    (out / FILL_FILE).write_text(json.dumps({"filled_voxels": count}))
    return filled


def write_entry(out: Path, logits: np.ndarray, threshold: float, upsample: int, rgbs: list[np.ndarray],
                cameras: list[Camera]) -> None:
    """Write logits and the coloured mesh (an empty prediction writes empty mesh files)."""
    np.save(out / "logits.npy", logits.astype(np.float16))
    mesh = logits_to_mesh(logits, threshold, upsample)
    if mesh is None:
        for name in ("pred.glb", "pred.ply"):
            (out / name).write_bytes(b"")
        return
    mesh.visual.vertex_colors = colour_from_views(mesh, rgbs, cameras)
    mesh.export(out / "pred.glb")
    mesh.export(out / "pred.ply")


def load(entry: Path) -> Decoded:
    """Read an entry back."""
    return Decoded(np.load(entry / "logits.npy").astype(np.float32), entry)


def load_mesh(entry: Path) -> trimesh.Trimesh | None:
    """The predicted mesh of an entry, or None for an empty prediction."""
    path = entry / "pred.ply"
    if path.stat().st_size == 0:
        return None
    return trimesh.load(path, process=False)
