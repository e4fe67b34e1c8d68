"""MV-SAM3D's multi-view velocity fusion (li2026mv), as facts.md records it.

Per view v the CFG-combined velocity is computed with that view's own conditioning. Each
latent token i gets a weight per view from the normalised entropy of its cross-attention
over that view's image tokens: H_v(i) = -sum p log p / log P, w_v(i) = softmax_v(-alpha H_v(i)),
clamped at ``min_weight`` and renormalised. The weights come from a one-step warm-up pass
(which itself uses the plain average) and are then held fixed.
"""
from __future__ import annotations

from typing import Any

import torch

from stages.backbones.base import Backbone, Latent
from stages.methods.sampler import VelocityFn


def entropy_weights(attention: torch.Tensor, alpha: float, min_weight: float) -> torch.Tensor:
    """Per-token view weights from attention (B, V, N, P) -> (B, V, N), summing to 1 over V."""
    p = attention / attention.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    entropy = -(p * p.clamp_min(1e-12).log()).sum(dim=-1) / torch.log(torch.tensor(float(p.shape[-1])))
    w = torch.softmax(-alpha * entropy, dim=1).clamp_min(min_weight)
    return w / w.sum(dim=1, keepdim=True)


class MultiViewFusion:
    """A velocity function fusing V conditioning views per object (batched as B * V)."""

    def __init__(self, backbone: Backbone, conds: list, cfg_strength: float, cfg_interval: tuple[float, float],
                 alpha: float, min_weight: float, layer: int):
        self.backbone, self.conds = backbone, conds
        self.cfg_strength, self.cfg_interval = cfg_strength, cfg_interval
        self.alpha, self.min_weight, self.layer = alpha, min_weight, layer
        self.stacked = backbone.stack_conditions(conds)
        self.weights: torch.Tensor | None = None

    @property
    def num_views(self) -> int:
        """Views fused per object."""
        return len(self.conds)

    def __call__(self, x: Latent, t: torch.Tensor, step: int) -> Latent:
        shape = x["shape"]
        B, V = shape.shape[0], self.num_views
        xs = shape.unsqueeze(1).expand(B, V, *shape.shape[1:]).reshape(B * V, *shape.shape[1:])
        want = self.weights is None
        out = self.backbone.velocity({"shape": xs}, t, self.stacked, self.cfg_strength, self.cfg_interval,
                                     return_attention=want)
        v_all, attn = out if want else (out, None)
        v = v_all["shape"].view(B, V, *shape.shape[1:])
        if want:
            tok = self.backbone.token_attention(attn[self.layer].detach())
            self.weights = entropy_weights(tok.view(B, V, *tok.shape[1:]), self.alpha, self.min_weight)
            return {**x, "shape": v.mean(dim=1)}
        return {**x, "shape": (self.weights[..., None] * v).sum(dim=1)}


def single_view(backbone: Backbone, cond: Any, cfg_strength: float, cfg_interval: tuple[float, float]) -> VelocityFn:
    """The plain conditional velocity (CFG applied inside its interval)."""

    def velocity(x: Latent, t: torch.Tensor, step: int) -> Latent:
        return backbone.velocity(x, t, cond, cfg_strength, cfg_interval)

    return velocity
