"""SpaceControl (fedele2026spacecontrol): latent initialisation from the voxelised observation,
no gradient guidance."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from omegaconf import DictConfig

from stages.backbones.base import Backbone, time_grid
from stages.inputs import ObjectInputs
from stages.methods.base import Method, conditions, initial_noise, integrate
from stages.methods.multiview import single_view
from stages.methods.sampler import VelocityFn
from stages.observations import voxelize_points


@dataclass
class SpaceControl(Method):
    """Voxelise the observed points, encode them (posterior mean) to z_ctrl, start at tau0 =
    grid[start_index] from (1 - tau0) noise + tau0 z_ctrl and run the remaining steps.

    Fields:
        name: the method's name in tables and run names.
        steps: steps of its own time grid (SpaceControl: 12).
        start_index: grid index sampling starts from (SpaceControl: 6).
    """

    name: str = "spacecontrol"
    steps: int = 12
    start_index: int = 6
    uses_rays: ClassVar[bool] = True

    def __post_init__(self) -> None:
        """Refuse a start outside the grid."""
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"method.steps={self.steps!r}: must be an integer >= 1")
        if not 0 <= self.start_index < self.steps:
            raise ValueError(f"method.start_index={self.start_index!r}: must be in [0, {self.steps})")

    def uses_steps(self) -> bool:
        """Its own ``steps``, not sampler.steps."""
        return False

    def velocity(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig) -> VelocityFn:
        """The prior's velocity of view 0."""
        cond = conditions(backbone, objects, 1, False)[0]
        return single_view(backbone, cond, cfg.sampler.cfg_strength, tuple(cfg.sampler.cfg_interval))

    def sample(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig,
               progress: bool = True) -> tuple[torch.Tensor, list[dict]]:
        """Blend noise and the encoded observation at tau0, then integrate the rest."""
        s = cfg.sampler
        velocity = self.velocity(backbone, objects, cfg)
        grids = np.stack([voxelize_points(o.rays.points, backbone.grid_resolution) for o in objects])
        z_ctrl = backbone.encode_occupancy(torch.from_numpy(grids))
        tau0 = time_grid(self.steps, s.rescale_t)[self.start_index]
        x = (1 - tau0) * initial_noise(backbone, objects) + tau0 * z_ctrl
        return integrate(velocity, x, self.steps, s.rescale_t, progress, self.name, self.start_index), \
            [{} for _ in objects]
