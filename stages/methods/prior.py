"""The backbone alone ("SAM 3D" row) and with the observed points as its pointmap conditioning
("+ matching 3D cond."), both from the first view of the level."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from omegaconf import DictConfig

from stages.backbones.base import Backbone
from stages.inputs import ObjectInputs
from stages.methods.base import Method, conditions
from stages.methods.multiview import single_view
from stages.methods.sampler import VelocityFn


@dataclass
class Prior(Method):
    """Unguided samples conditioned on view 0 (image and mask).

    Fields:
        name: the method's name in tables and run names.
    """

    name: str = "prior"
    pointmap: ClassVar[bool] = False

    def velocity(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig) -> VelocityFn:
        """The conditional velocity of view 0 (CFG inside its interval)."""
        cond = conditions(backbone, objects, 1, self.pointmap)[0]
        return single_view(backbone, cond, cfg.sampler.cfg_strength, tuple(cfg.sampler.cfg_interval))


@dataclass
class MatchingCond(Prior):
    """The prior with view 0's observed depth as its pointmap conditioning (the paper's
    "+ matching 3D cond.": the same evidence through the learned conditioning path).

    Fields:
        name: the method's name in tables and run names.
    """

    name: str = "matching_cond"
    pointmap: ClassVar[bool] = True
