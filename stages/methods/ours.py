"""Ours: ray-consistent guidance of the single-view prior, and of MV-SAM3D's fused velocity."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from stages.backbones.base import Backbone
from stages.guidance.likelihoods import Rays
from stages.guidance.ray_likelihood import BatchedRayObservations
from stages.inputs import ObjectInputs
from stages.methods.base import initial_noise, integrate
from stages.methods.guided import EnergyFn, GuidanceSettings, GuidanceTrace, guided_velocity, project, ray_energy
from stages.methods.mv_sam3d import MVSAM3D
from stages.methods.prior import Prior
from stages.observations import RaySet


DECODE_GUIDANCE_KEYS = ("fill_hidden", "fill_enclosure", "fill_min_views", "fill_closed")
"""Guidance settings only the decode stage reads (a sweep over them reuses the samples)."""


def guidance_reads(cfg: DictConfig) -> tuple[str, ...]:
    """The guidance settings a guided sample depends on: the whole group but the decode's keys."""
    return tuple(f"guidance.{key}" for key in cfg.guidance if key not in DECODE_GUIDANCE_KEYS)


def likelihood_of(g: DictConfig):
    """The configured likelihood component (``guidance.likelihoods[guidance.likelihood]``)."""
    return instantiate(g.likelihoods[g.likelihood])


def schedule_of(g: DictConfig):
    """The configured weight schedule (``guidance.schedules[guidance.schedule]``)."""
    return instantiate(g.schedules[g.schedule])


def guidance_settings(g: DictConfig) -> GuidanceSettings:
    """The guidance velocity's settings from the guidance config group."""
    return GuidanceSettings(lambda_g=g.lambda_g, lambda_v=g.lambda_v, schedule=schedule_of(g),
                            through_network=g.through_network, normalize_grad=g.normalize_grad,
                            inner_steps=g.inner_steps)


def likelihood_rays(r: RaySet) -> Rays:
    """Observed rays as the likelihoods take them."""
    return Rays.make(r.origins, r.points, r.background_origins, r.background_dirs)


def observe(likelihood, objects: list[ObjectInputs], backbone: Backbone) -> BatchedRayObservations:
    """Each object's rays on the likelihood's grid (the observations stage's counts, or counted
    here), batched for the energy of a step; an object none of whose rays reach the grid is refused."""
    obs = [o.observations if o.observations is not None
           else likelihood.observe(likelihood_rays(o.rays), backbone.grid_resolution) for o in objects]
    empty = [i for i, o in enumerate(obs) if o.is_empty]
    if empty:
        raise ValueError(f"objects {empty} of the batch have no observed ray inside the grid")
    return BatchedRayObservations.from_list(obs).to(backbone.device)


def energy_of(backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig) -> EnergyFn:
    """The configured energy (``cfg.guidance``) of these objects' observations, as a function of
    shape latents, decoded ``cfg.backbone.energy_chunk`` objects per pass (0 = all)."""
    g = cfg.guidance
    likelihood = likelihood_of(g)
    return ray_energy(backbone.decode_logits, observe(likelihood, objects, backbone), g.lambda_f, g.reduction,
                      g.terms, likelihood.grid_logits, cfg.backbone.energy_chunk)


class Guided:
    """Mixin: the method's velocity corrected by ray-likelihood guidance (put it first in the bases)."""

    uses_rays: ClassVar[bool] = True
    uses_likelihood: ClassVar[bool] = True

    def reads(self, cfg: DictConfig) -> tuple[str, ...]:
        """The unguided method's reads and every guidance setting of the sample."""
        return (*super().reads(cfg), *guidance_reads(cfg))

    def sample(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig,
               progress: bool = True) -> tuple[torch.Tensor, list[dict]]:
        """Integrate the guided velocity from the objects' noise, then the final projection
        steps (guidance.final_steps); one guidance trace per object."""
        s, g, trace = cfg.sampler, cfg.guidance, GuidanceTrace()
        energy = energy_of(backbone, objects, cfg)
        velocity = guided_velocity(self.velocity(backbone, objects, cfg), energy, guidance_settings(g), trace)
        latents = integrate(velocity, initial_noise(backbone, objects), s.steps, s.rescale_t, progress, self.name)
        if g.final_steps:
            latents = project(latents.to(backbone.device), energy, g.final_steps, g.final_lr).cpu()
        return latents, [trace.per_sample(b) for b in range(len(objects))]


@dataclass
class Ours(Guided, Prior):
    """The single-view prior guided by the ray-consistent likelihood (the paper's method).

    Fields:
        name: the method's name in tables and run names.
    """

    name: str = "ours"


@dataclass
class OursMV(Guided, MVSAM3D):
    """MV-SAM3D's fused velocity guided by the ray-consistent likelihood.

    Fields:
        name: the method's name in tables and run names.
        alpha: sharpness of the softmax over views of -normalised attention entropy.
        min_weight: floor of each view's weight before renormalising.
    """

    name: str = "ours_mv"
