"""Stage "observations": each object's observed rays counted once on the configured
likelihood's grid (the expensive ray traversal), so that every guided run of a sweep, and
every method that scores the observations, reuses the counts.

Its key reads only what fixes the counts: the level, the observation source, the depth
simulation, the grid, the likelihood and its fields, and the seed; never a guidance weight.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import DictConfig

from pipeline.stage import Stage
from stages.guidance.ray_likelihood import RayObservations
from stages.inputs import level_rays
from stages.methods.ours import likelihood_of, likelihood_rays
from stages.seeding import noise_seed

if TYPE_CHECKING:
    from pipeline.context import Context


def stage(cfg: DictConfig) -> Stage:
    """The declaration under the configured likelihood (and observation source)."""
    reads = ["observability.num_views", "observations.source", "render.depth_noise", "render.pixel_stride",
             "backbone.grid_resolution", "guidance.likelihood", f"guidance.likelihoods.{cfg.guidance.likelihood}", "seed"]
    if cfg.observations.source == "files":
        reads.append("observations.content_sha256")
    return Stage(name="observations", version=1, reads=tuple(reads), needs=("render_observations",),
                 writes=("counts.npz", "counts.json"),
                 doc="The observed rays of the level counted on the likelihood's grid (hits, free crossings).")


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Count each object's rays; an object none of whose rays reaches the grid is refused."""
    cfg = ctx.cfg
    likelihood = likelihood_of(cfg.guidance)
    for spec, views, out in zip(objects, upstream["render_observations"], out_dirs):
        rays = level_rays(cfg, spec.object_id, views, noise_seed(cfg.seed, spec.object_id))
        obs = likelihood.observe(likelihood_rays(rays), cfg.backbone.grid_resolution)
        if obs.is_empty:
            raise ValueError(f"object {spec.object_id}: no observed ray reaches the grid")
        np.savez_compressed(out / "counts.npz", hits=obs.hit_counts.numpy(), free=obs.free_counts.numpy())
        (out / "counts.json").write_text(json.dumps({"num_rays": obs.num_rays, "num_dropped": obs.num_dropped,
                                                     "num_background": obs.num_background}))


def load(entry: Path) -> RayObservations:
    """Read an entry back."""
    with np.load(entry / "counts.npz") as data:
        hits, free = torch.from_numpy(data["hits"]), torch.from_numpy(data["free"])
    return RayObservations.from_counts(hits, free, **json.loads((entry / "counts.json").read_text()))
