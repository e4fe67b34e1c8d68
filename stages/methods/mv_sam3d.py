"""MV-SAM3D (li2026mv): per-view velocities fused by per-token attention-entropy weights,
with or without each view's observed depth as its pointmap conditioning."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from omegaconf import DictConfig

from stages.backbones.base import Backbone
from stages.inputs import ObjectInputs
from stages.methods.base import Method, conditions
from stages.methods.multiview import MultiViewFusion


@dataclass
class MVSAM3D(Method):
    """Multi-view velocity fusion over every view of the level.

    Fields:
        name: the method's name in tables and run names.
        alpha: sharpness of the softmax over views of -normalised attention entropy (MV-SAM3D: 30).
        min_weight: floor of each view's weight before renormalising (MV-SAM3D: 0.001).
    """

    name: str = "mv"
    alpha: float = 30.0
    min_weight: float = 0.001
    multiview: ClassVar[bool] = True
    pointmap: ClassVar[bool] = False

    def reads(self, cfg: DictConfig) -> tuple[str, ...]:
        """The level and the cross-attention layer the weights are read from."""
        return (*super().reads(cfg), "backbone.attention_layer")

    def velocity(self, backbone: Backbone, objects: list[ObjectInputs], cfg: DictConfig) -> MultiViewFusion:
        """The fused velocity of every view of these objects."""
        conds = conditions(backbone, objects, max(len(o.cameras) for o in objects), self.pointmap)
        return MultiViewFusion(backbone, conds, cfg.sampler.cfg_strength, tuple(cfg.sampler.cfg_interval), self.alpha,
                               self.min_weight, cfg.backbone.attention_layer)


@dataclass
class MVMatchingCond(MVSAM3D):
    """MV-SAM3D with every view's observed depth as its pointmap conditioning.

    Fields:
        name: the method's name in tables and run names.
        alpha: sharpness of the softmax over views of -normalised attention entropy.
        min_weight: floor of each view's weight before renormalising.
    """

    name: str = "mv_matching_cond"
    pointmap: ClassVar[bool] = True
