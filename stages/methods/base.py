"""The method interface (one row of Table 1) and the pieces every method is built from.

A method is a dataclass instantiated by Hydra from ``conf/method/<name>.yaml`` (``_target_``).
It says which config keys its samples depend on beyond the sampling stage's own (``reads``),
how many conditioning views it uses, whether it reads the observed rays, and samples shape
latents for a batch of objects. Every method starts from the same per-object noise, so
comparisons between methods are paired.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import torch
from omegaconf import DictConfig

from stages.backbones.base import Backbone, ViewBatch, time_grid
from stages.inputs import ObjectInputs
from stages.methods.sampler import StepHook, VelocityFn, euler_sample
from stages.rendering.views import pointmap_from_depth

RAY_FILE_READS = ("observations.source", "observations.content_sha256")


class Method(ABC):
    """What the sampling stage asks of a method.

    Class attributes: ``multiview`` (conditions on every view of the level, else view 0 only),
    ``uses_rays`` (reads the observed rays, so it depends on the level and on user files),
    ``uses_likelihood`` (scores them with the guidance likelihood: the sampling stage then
    needs the observations stage's counts), ``resumable`` (its ``sample`` takes a
    ``trajectory`` store and resumes shared first steps from it, stages.methods.resume).
    """

    name: str
    multiview: ClassVar[bool] = False
    uses_rays: ClassVar[bool] = False
    uses_likelihood: ClassVar[bool] = False
    resumable: ClassVar[bool] = False

    def reads(self, cfg: DictConfig) -> tuple[str, ...]:
        """Config keys, beyond the sampling stage's own, that change this method's samples."""
        keys: list[str] = []
        if self.multiview or self.uses_rays:
            keys.append("observability.num_views")
        if self.uses_rays and cfg.observations.source == "files":
            keys += RAY_FILE_READS
        return tuple(keys)

    def num_views(self, cfg: DictConfig) -> int:
        """Conditioning views used per object."""
        return cfg.observability.num_views if self.multiview else 1

    def uses_steps(self) -> bool:
        """Whether ``sampler.steps`` sets this method's number of sampling steps."""
        return True

    @abstractmethod
    def velocity(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig) -> VelocityFn:
        """The velocity function this method integrates for these objects."""

    def sample(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig,
               progress: bool = True) -> tuple[torch.Tensor, list[dict]]:
        """Final shape tokens (B, L^3, C) on the CPU and one JSON-ready trace per object: the
        velocity integrated from the objects' noise over sampler.steps."""
        s = cfg.sampler
        latents = integrate(self.velocity(backbone, objects, cfg), initial_noise(backbone, objects), s.steps,
                            s.rescale_t, progress, self.name)
        return latents, [{} for _ in objects]


def view_batch(objects: list[ObjectInputs], j: int, with_pointmap: bool) -> ViewBatch:
    """View j of every object as one conditioning batch (the pointmap from its depth, or all NaN)."""
    rgb = torch.from_numpy(np.stack([o.rgb[j] for o in objects])).permute(0, 3, 1, 2).float() / 255
    mask = torch.from_numpy(np.stack([o.mask[j] for o in objects])).float()[:, None]
    if with_pointmap:
        pm = np.stack([pointmap_from_depth(o.depth[j], o.cameras[j]) for o in objects])
    else:
        pm = np.full((len(objects), *objects[0].depth[j].shape, 3), np.nan, np.float32)
    K = torch.tensor(np.stack([o.cameras[j].K for o in objects]), dtype=torch.float32)
    w2c = torch.tensor(np.stack([o.cameras[j].world_to_cam for o in objects]), dtype=torch.float32)
    return ViewBatch(rgb, mask, torch.from_numpy(pm).permute(0, 3, 1, 2).float(), K, w2c)


def conditions(backbone: Backbone, objects: list[ObjectInputs], num_views: int, pointmap: bool) -> list:
    """The backbone's conditioning of views 0 .. num_views - 1 of every object (all of them
    must have that many; ValueError naming the objects' view counts otherwise)."""
    counts = sorted({len(o.cameras) for o in objects})
    if counts[0] < num_views:
        raise ValueError(f"conditioning on {num_views} views per object, but these objects have {counts} views; "
                         "a batch fusing views needs the same count in every object (captures: give each the same "
                         "number of views, or lower captures.max_views)")
    return [backbone.condition(view_batch(objects, j, pointmap)) for j in range(num_views)]


def initial_noise(backbone: Backbone, objects: list[ObjectInputs]) -> torch.Tensor:
    """The objects' own noise stacked on the backbone's device."""
    return torch.stack([o.noise for o in objects]).to(backbone.device)


def integrate(velocity: VelocityFn, x: torch.Tensor, steps: int, rescale_t: float, progress: bool, desc: str,
              start_index: int = 0, after_step: StepHook | None = None) -> torch.Tensor:
    """Euler from grid[start_index] to t = 1 on SAM 3D's rescaled grid of ``steps`` steps
    (``after_step(i, x)``: see :func:`euler_sample`)."""
    with torch.no_grad():
        out = euler_sample(velocity, {"shape": x}, time_grid(steps, rescale_t), start_index, progress, desc=desc,
                           after_step=after_step)
    return out["shape"].detach().cpu()
