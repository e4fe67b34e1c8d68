"""Guidance-weight schedules lambda_g(t) for flow sampling (t = 0 noise, t = 1 data).

Each schedule is a small frozen dataclass: calling it with t in [0, 1] returns a
non-negative multiplier; the guidance code multiplies it by the base weight lambda_g.
They cover the variants used around training-free flow guidance:

- ``constant``: the same strength at every step (Feng et al. 2025).
- ``posterior``: (1 - t) / t, the factor relating the score to the velocity of the
  linear path (paper eq. "native velocity score"; Feng et al. 2025), clipped to a
  maximum because it diverges at t = 0.
- ``cooldown``: full strength until a fraction ``start`` of sampling time, then a decay
  to ``end_value`` at t = 1. The paper's Table 2 ("guidance weight cooldown") finds that
  releasing the guidance near the data end improves appearance; FlowChef stops guiding
  after a cut-off step, i.e. shape "step" with end_value 0.
- ``linear_decay`` (1 - t) and ``cosine_decay`` (0.5 (1 + cos(pi t))): the smooth decays
  of Feng et al. 2025.

The guidance config group names them (``guidance.schedules``) and Hydra builds the chosen one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


COOLDOWN_SHAPES = ("linear", "cosine", "step")


def _check_time(t: float) -> float:
    """t as a float, raising ValueError outside [0, 1] (catches t given in x1000 units)."""
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"schedule time must lie in [0, 1] (0 = noise, 1 = data), got {t}")
    return t


def _check_non_negative(**values: float) -> None:
    """Raise ValueError naming the first negative or non-finite parameter."""
    for name, value in values.items():
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {value}")


def _check_unit(**values: float) -> None:
    """Raise ValueError naming the first parameter outside [0, 1]."""
    for name, value in values.items():
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {value}")


@dataclass(frozen=True)
class Constant:
    """lambda(t) = value: guidance of equal strength at every step."""

    value: float = 1.0

    def __post_init__(self) -> None:
        _check_non_negative(value=self.value)

    def __call__(self, t: float) -> float:
        _check_time(t)
        return self.value


@dataclass(frozen=True)
class Posterior:
    """lambda(t) = min((1 - t) / max(t, t_min), max_value).

    The posterior-guidance factor of the linear path: strong early (noisy) and zero at
    the data end. t_min keeps it finite at t = 0; max_value caps it (default 10).
    """

    max_value: float = 10.0
    t_min: float = 1e-3

    def __post_init__(self) -> None:
        _check_non_negative(max_value=self.max_value)
        if not 0.0 < self.t_min <= 1.0:
            raise ValueError(f"t_min must lie in (0, 1], got {self.t_min}")

    def __call__(self, t: float) -> float:
        t = max(_check_time(t), self.t_min)
        return min((1.0 - t) / t, self.max_value)


@dataclass(frozen=True)
class Cooldown:
    """Weight 1 for t <= start, then a decay to end_value at t = 1.

    shape "linear" or "cosine" decays smoothly over (start, 1]; "step" drops to
    end_value right after start (FlowChef's hard cut-off). The paper's Table 2 reports
    that this guidance-weight cooldown improves appearance: the observations fix the
    coarse geometry early and the model's prior finishes the details unguided.
    """

    start: float = 0.7
    end_value: float = 0.0
    shape: str = "linear"

    def __post_init__(self) -> None:
        _check_unit(start=self.start, end_value=self.end_value)
        if self.shape not in COOLDOWN_SHAPES:
            raise ValueError(f"unknown cooldown shape {self.shape!r}; valid: {', '.join(COOLDOWN_SHAPES)}")

    def __call__(self, t: float) -> float:
        t = _check_time(t)
        if t <= self.start:
            return 1.0
        s = (t - self.start) / (1.0 - self.start)
        if self.shape == "step":
            decay = 1.0
        elif self.shape == "linear":
            decay = s
        else:
            decay = 0.5 * (1.0 - math.cos(math.pi * s))
        return 1.0 + (self.end_value - 1.0) * decay


@dataclass(frozen=True)
class LinearDecay:
    """lambda(t) = 1 - t: strongest at the noise end, zero at the data end."""

    def __call__(self, t: float) -> float:
        return 1.0 - _check_time(t)


@dataclass(frozen=True)
class CosineDecay:
    """lambda(t) = 0.5 (1 + cos(pi t)): like linear decay but flat at both ends."""

    def __call__(self, t: float) -> float:
        return 0.5 * (1.0 + math.cos(math.pi * _check_time(t)))


