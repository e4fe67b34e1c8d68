"""Every method of Table 1 as one batched sampling routine over objects.

prior / matching_cond (pointmap conditioning) / mv / mv_matching_cond (MV-SAM3D fusion) /
spacecontrol (latent initialisation) / ours / ours_mv (ray-consistent guidance). The same
per-object noise is used by every method, so comparisons are paired.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import DictConfig

from stages.backbones.base import Backbone, ViewBatch, time_grid
from stages.guidance.ray_likelihood import BatchedRayObservations, RayObservations
from stages.guidance.schedules import make_schedule
from stages.methods.guided import GuidanceSettings, GuidanceTrace, guided_velocity, ray_energy
from stages.methods.multiview import MultiViewFusion, single_view
from stages.methods.sampler import euler_sample
from stages.observations import RaySet, voxelize_points
from stages.rendering.cameras import Camera
from stages.rendering.views import pointmap_from_depth


@dataclass
class ObjectInputs:
    """What one object gives a method: its level's views, their observation, its noise."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    cameras: list[Camera]
    rays: RaySet
    noise: torch.Tensor


def object_noise(backbone: Backbone, seed: int) -> torch.Tensor:
    """The initial noise of one object from its own seed (independent of batching)."""
    return backbone.noise(1, torch.Generator().manual_seed(seed))["shape"][0]


def _view_batch(objects: list[ObjectInputs], j: int, with_pointmap: bool) -> ViewBatch:
    rgb = torch.from_numpy(np.stack([o.rgb[j] for o in objects])).permute(0, 3, 1, 2).float() / 255
    mask = torch.from_numpy(np.stack([o.mask[j] for o in objects])).float()[:, None]
    if with_pointmap:
        pm = np.stack([pointmap_from_depth(o.depth[j], o.cameras[j]) for o in objects])
    else:
        pm = np.full((len(objects), *objects[0].depth[j].shape, 3), np.nan, np.float32)
    K = torch.tensor(np.stack([o.cameras[j].K for o in objects]), dtype=torch.float32)
    w2c = torch.tensor(np.stack([o.cameras[j].world_to_cam for o in objects]), dtype=torch.float32)
    return ViewBatch(rgb, mask, torch.from_numpy(pm).permute(0, 3, 1, 2).float(), K, w2c)


def guidance_settings(g: DictConfig) -> GuidanceSettings:
    """Settings object from the guidance config group."""
    params = {"constant": {}, "linear_decay": {}, "cosine_decay": {},
              "posterior": {"max_value": g.posterior_max},
              "cooldown": {"start": g.cooldown_start, "shape": g.cooldown_shape, "end_value": g.cooldown_end}}
    if g.schedule not in params:
        raise ValueError(f"guidance.schedule={g.schedule!r} is not one of {sorted(params)}")
    return GuidanceSettings(lambda_g=g.lambda_g, lambda_v=g.lambda_v,
                            schedule=make_schedule(g.schedule, **params[g.schedule]),
                            through_network=g.through_network, normalize_grad=g.normalize_grad)


def observations(backbone: Backbone, objects: list[ObjectInputs], background: bool = False,
                 free_margin: float = 0.0) -> BatchedRayObservations:
    """Per-object ray observations on the backbone's grid (traversed once), batched for one
    gather per step; ``background`` adds the rays that saw no surface as free space."""
    R = backbone.grid_resolution
    obs = [RayObservations.from_points(o.rays.origins, o.rays.points, R,
                                       background_origins=o.rays.background_origins if background else None,
                                       background_dirs=o.rays.background_dirs if background else None,
                                       free_margin=free_margin)
           for o in objects]
    empty = [i for i, o in enumerate(obs) if o.is_empty]
    if empty:
        raise ValueError(f"objects {empty} of the batch have no observed ray inside the grid")
    return BatchedRayObservations.from_list(obs).to(backbone.device)


def sample(backbone: Backbone, method: DictConfig, sampler: DictConfig, guidance: DictConfig,
           objects: list[ObjectInputs], attention_layer: int, progress: bool = True) -> tuple[torch.Tensor, list[dict]]:
    """Run ``method`` for a batch of objects; returns final shape tokens and per-object traces."""
    n_views = len(objects[0].cameras) if method.multiview else 1
    conds = [backbone.condition(_view_batch(objects, j, method.pointmap)) for j in range(n_views)]
    interval = tuple(sampler.cfg_interval)
    if method.multiview:
        velocity = MultiViewFusion(backbone, conds, sampler.cfg_strength, interval, method.alpha,
                                   method.min_weight, attention_layer)
    else:
        velocity = single_view(backbone, conds[0], sampler.cfg_strength, interval)
    trace = GuidanceTrace()
    if method.guided:
        energy = ray_energy(backbone.decode_logits, observations(backbone, objects, guidance.background_rays, guidance.free_margin),
                            guidance.lambda_f, guidance.reduction, guidance.terms)
        velocity = guided_velocity(velocity, energy, guidance_settings(guidance), trace)
    x = torch.stack([o.noise for o in objects]).to(backbone.device)
    grid, start = time_grid(sampler.steps, sampler.rescale_t), 0
    if method.init == "latent":
        grid, start = time_grid(method.steps, sampler.rescale_t), method.start_index
        grids = np.stack([voxelize_points(o.rays.points, backbone.grid_resolution) for o in objects])
        z_ctrl = backbone.encode_occupancy(torch.from_numpy(grids))
        tau0 = grid[start]
        x = (1 - tau0) * x + tau0 * z_ctrl
    with torch.no_grad():
        out = euler_sample(velocity, {"shape": x}, grid, start, progress, desc=method.name)
    traces = [trace.per_sample(b) for b in range(len(objects))] if method.guided else [{} for _ in objects]
    return out["shape"].detach().cpu(), traces
