"""What a method receives for one object: the level's conditioning views, its observed rays
(simulated from the rendered depth, or the user's own files) and its seeded initial noise."""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from omegaconf import DictConfig

from stages.observations import RaySet, from_views, load_user_observation, observation_file
from stages.rendering.cameras import Camera
from stages.seeding import noise_seed

if TYPE_CHECKING:
    from stages.backbones.base import Backbone
    from stages.render_observations import RenderedViews


@dataclass
class ObjectInputs:
    """One object's inputs to a method: conditioning views (V, H, W, ...), their cameras, the
    observed rays of the whole level (None for methods that never read them) and the noise."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    cameras: list[Camera]
    rays: RaySet | None
    noise: torch.Tensor
    observations: Any = None
    """The rays counted on the likelihood's grid (a RayObservations from the observations
    stage), when the method scores them; counted from ``rays`` when missing."""


def level_rays(cfg: DictConfig, object_id: str, views: RenderedViews, seed: int) -> RaySet:
    """The observed rays of the level's views: the user's file with observations=files, else
    the rendered depth back-projected (with render.depth_noise and render.pixel_stride), plus
    the rays of pixels that saw nothing (background)."""
    if cfg.observations.source == "files":
        return load_user_observation(observation_file(cfg.observations.root, object_id), file_frame(cfg, object_id))
    r = cfg.render
    return from_views(views.depth, views.cameras, views_used(views, cfg.observability.num_views), r.depth_noise,
                      r.pixel_stride, seed, background=True)


def file_frame(cfg: DictConfig, object_id: str) -> np.ndarray | None:
    """The similarity that moves an object's observation file into the canonical frame
    (``observations.frame=mesh``: its mesh file's, filled in by the experiment before any work),
    or None when the files are in the canonical frame."""
    if cfg.observations.get("frame", "canonical") != "mesh":
        return None
    frames = cfg.observations.get("to_canonical")
    if frames is None or object_id not in frames:
        raise ValueError(f"observations.frame=mesh: no mesh-file frame for {object_id!r} (observations.to_canonical "
                         "is filled in when the experiment is built)")
    return np.asarray(frames[object_id], np.float64)


def views_used(views: RenderedViews, num_views: int) -> list[int]:
    """The indices of an object's first ``num_views`` views, or of all its views when it has
    fewer (a capture's count is its own; a rendered level always has enough: pipeline.validate)."""
    return list(range(min(num_views, len(views.cameras))))


def object_inputs(cfg: DictConfig, object_id: str, views: RenderedViews, backbone: Backbone, num_views: int,
                  with_rays: bool, observations: Any = None) -> ObjectInputs:
    """Inputs of one object: its first ``num_views`` views (all it has when fewer: a capture),
    rays if asked, its counted observations if given, noise from its own seed."""
    seed = noise_seed(cfg.seed, object_id)
    keep = views_used(views, num_views)
    return ObjectInputs(rgb=views.rgb[keep], mask=views.mask[keep], depth=views.depth[keep],
                        cameras=[views.cameras[i] for i in keep],
                        rays=level_rays(cfg, object_id, views, seed) if with_rays else None,
                        noise=object_noise(backbone, seed), observations=observations)


def member_inputs(inputs: ObjectInputs, backbone: Backbone, seed: int, object_id: str, member: int) -> ObjectInputs:
    """The object's inputs with the noise of ensemble member ``member`` (``sampler.ensemble``): the
    views, rays and observations stay the object's; member 0 is the inputs themselves."""
    if member == 0:
        return inputs
    return replace(inputs, noise=object_noise(backbone, noise_seed(seed, object_id, member)))


def object_noise(backbone: Backbone, seed: int) -> torch.Tensor:
    """The initial noise of one object from its own seed (independent of batching)."""
    return backbone.noise(1, torch.Generator().manual_seed(seed))["shape"][0]
