"""Euler integration of a flow in SAM 3D's convention, with an optional velocity correction.

Schedulers live apart from models (as in diffusers): the loop only sees a velocity function
``velocity_fn(x, t, step) -> Latent``; guidance and multi-view fusion wrap that function.
"""
from __future__ import annotations

from typing import Callable

import torch
from tqdm import tqdm

from stages.backbones.base import Latent

VelocityFn = Callable[[Latent, torch.Tensor, int], Latent]


StepHook = Callable[[int, Latent], None]


def euler_sample(velocity_fn: VelocityFn, x: Latent, grid: torch.Tensor, start_index: int = 0,
                 progress: bool = True, desc: str = "sampling", after_step: StepHook | None = None) -> Latent:
    """Integrate dx/dt = v from grid[start_index] to grid[-1] (t = 1, data); ``after_step(i, x)``
    sees the state at grid index i after each step (a trajectory's checkpoints)."""
    if not 0 <= start_index < len(grid) - 1:
        raise ValueError(f"start_index {start_index} outside the {len(grid) - 1}-step grid")
    steps = range(start_index, len(grid) - 1)
    for i in tqdm(steps, desc=desc, disable=not progress, leave=False):
        t, t_next = grid[i], grid[i + 1]
        v = velocity_fn(x, t.reshape(1), i)
        x = {k: x[k] + (t_next - t) * v[k] for k in x}
        if after_step is not None:
            after_step(i + 1, x)
    return x


def clean_estimate(x: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Point estimate of the data endpoint: x1_hat = x_t + (1 - t) v."""
    return x + (1 - t) * v
