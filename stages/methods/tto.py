"""Test-time optimisation: the prior's sample optimised directly against the guidance energy,
no flow (the first baseline a sceptical reader asks for: is the flow needed at all?)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from omegaconf import DictConfig

from stages.backbones.base import Backbone
from stages.inputs import ObjectInputs
from stages.methods.ours import energy_of, guidance_reads
from stages.methods.prior import Prior


@dataclass
class TTO(Prior):
    """Adam on the prior's final latent against the configured energy (guidance likelihood,
    lambda_f, reduction); the flow is not used after the prior's sample.

    Fields:
        name: the method's name in tables and run names.
        steps: Adam steps.
        lr: Adam's learning rate (latents are normalised: unit variance per channel).
    """

    name: str = "tto"
    steps: int = 300
    lr: float = 0.02
    uses_rays: ClassVar[bool] = True
    uses_likelihood: ClassVar[bool] = True

    def __post_init__(self) -> None:
        """Refuse a step count or learning rate that cannot optimise."""
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"method.steps={self.steps!r}: must be an integer >= 1")
        if not self.lr > 0:
            raise ValueError(f"method.lr={self.lr!r}: must be > 0")

    def reads(self, cfg: DictConfig) -> tuple[str, ...]:
        """The prior's reads, the level, user files and the guidance (its energy)."""
        return (*super().reads(cfg), *guidance_reads(cfg))

    def sample(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig,
               progress: bool = True) -> tuple[torch.Tensor, list[dict]]:
        """The prior's sample, then ``steps`` Adam steps; the trace records the energy."""
        latents, _ = super().sample(backbone, objects, cfg, progress)
        energy = energy_of(backbone, objects, cfg)
        z = latents.to(backbone.device).clone().requires_grad_(True)
        optimiser = torch.optim.Adam([z], lr=self.lr)
        history = []
        with torch.enable_grad():
            for _ in range(self.steps):
                value, _ = energy(z)
                optimiser.zero_grad()
                value.sum().backward()
                optimiser.step()
                history.append(value.detach().cpu().tolist())
        traces = [{"tto_energy": [h[b] for h in history]} for b in range(len(objects))]
        return z.detach().cpu(), traces
