"""Baselines and guidance on the embedded backbone."""
from __future__ import annotations

import numpy as np
import torch
from omegaconf import OmegaConf

from stages.methods.multiview import entropy_weights


def test_entropy_weights_prefer_the_confident_view_and_respect_the_floor():
    P = 16
    peaked = torch.full((P,), 1e-3)
    peaked[0] = 1.0
    flat = torch.ones(P)
    attn = torch.stack([flat, peaked]).view(1, 2, 1, P).expand(1, 2, 4, P)
    w = entropy_weights(attn, alpha=30.0, min_weight=0.001)
    assert torch.allclose(w.sum(dim=1), torch.ones(1, 4))
    assert torch.all(w[:, 1] > w[:, 0])
    assert torch.all(w >= 0.001 / (1 + 0.001))


def test_equal_attention_gives_equal_weights():
    attn = torch.rand(2, 1, 8, 10).expand(2, 3, 8, 10)
    assert torch.allclose(entropy_weights(attn, 30.0, 0.001), torch.full((2, 3, 8), 1 / 3))
