"""Ours: ray-consistent guidance of the single-view prior, and of MV-SAM3D's fused velocity."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, ClassVar

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tqdm import tqdm

from stages.backbones.base import Backbone, time_grid
from stages.guidance.lattice_kernel import use_kernel
from stages.guidance.likelihoods import Rays
from stages.guidance.ray_likelihood import BatchedRayObservations
from stages.inputs import ObjectInputs
from stages.methods.base import initial_noise, integrate
from stages.methods.guided import EnergyFn, GuidanceSettings, GuidanceTrace, guided_velocity, project, ray_energy
from stages.methods.mv_sam3d import MVSAM3D
from stages.methods.prior import Prior
from stages.methods.resume import TrajectoryCheckpoints, TrajectoryStore, milestones
from stages.observations import RaySet

if TYPE_CHECKING:
    from stages.guidance.likelihoods import Likelihood


DECODE_GUIDANCE_KEYS = ("fill_hidden", "fill_enclosure", "fill_min_views", "fill_closed")
"""Guidance settings only the decode stage reads (a sweep over them reuses the samples)."""


def guidance_reads(cfg: DictConfig) -> tuple[str, ...]:
    """The guidance settings a guided sample depends on: the whole group but the decode's keys."""
    return tuple(f"guidance.{key}" for key in cfg.guidance if key not in DECODE_GUIDANCE_KEYS)


def likelihood_of(g: DictConfig) -> Likelihood:
    """The configured likelihood component (``guidance.likelihoods[guidance.likelihood]``)."""
    return instantiate(g.likelihoods[g.likelihood])


def schedule_of(g: DictConfig) -> Callable[[float], float]:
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


def observe(likelihood: Likelihood, objects: list[ObjectInputs],
            backbone: Backbone) -> BatchedRayObservations:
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
                      g.terms, likelihood.grid_logits, cfg.backbone.energy_chunk, kernel_factor(likelihood, cfg))


def kernel_factor(likelihood: Likelihood, cfg: DictConfig) -> int | None:
    """The likelihood's lattice factor where ``backbone.energy_kernel`` runs the compiled energy
    kernel on this machine, else None (the PyTorch path)."""
    return likelihood.lattice_factor if use_kernel(cfg.backbone.energy_kernel, cfg.backbone.device) else None


class Guided:
    """Mixin: the method's velocity corrected by ray-likelihood guidance (put it first in the bases)."""

    uses_rays: ClassVar[bool] = True
    uses_likelihood: ClassVar[bool] = True
    resumable: ClassVar[bool] = True

    def reads(self, cfg: DictConfig) -> tuple[str, ...]:
        """The unguided method's reads and every guidance setting of the sample."""
        return (*super().reads(cfg), *guidance_reads(cfg))

    def sample(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig,
               progress: bool = True, trajectory: TrajectoryStore | None = None) -> tuple[torch.Tensor, list[dict]]:
        """Integrate the guided velocity from the objects' noise, then the final projection
        steps (guidance.final_steps); one guidance trace per object. With ``trajectory``, the
        states at ``sampler.checkpoints`` milestones are saved there, and the integration
        resumes from the latest one a run with the same first steps saved (stages.methods.resume)."""
        s, g, trace = cfg.sampler, cfg.guidance, GuidanceTrace()
        energy = energy_of(backbone, objects, cfg)
        settings = guidance_settings(g)
        velocity = guided_velocity(self.velocity(backbone, objects, cfg), energy, settings, trace)
        start, x, after_step = 0, initial_noise(backbone, objects), None
        if trajectory is not None:
            weights = [settings.weight(float(t)) for t in time_grid(s.steps, s.rescale_t)[:-1]]
            checkpoints = TrajectoryCheckpoints(trajectory, weights, milestones(s.steps, s.checkpoints))
            resumed, after_step = checkpoints.resume(trace, x), checkpoints.saver(trace)
            if resumed is not None:
                start, x = resumed[0], resumed[1].to(backbone.device)
                _report_resume(self.name, len(objects), start, s.steps)
        latents = x.cpu() if start == s.steps else integrate(velocity, x, s.steps, s.rescale_t, progress, self.name,
                                                              start, after_step)
        if g.final_steps:
            latents = project(latents.to(backbone.device), energy, g.final_steps, g.final_lr).cpu()
        return latents, [trace.per_sample(b) for b in range(len(objects))]


def _report_resume(method: str, count: int, start: int, steps: int) -> None:
    """Say on the console that a batch skipped the steps another run had taken."""
    tqdm.write(f"{method}: {count} objects resume at step {start} of {steps} from a run that took the same "
               f"first {start} steps (stages/methods/resume.py)")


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
    resumable: ClassVar[bool] = False  # the fusion's view weights are set by the first step's attention
