"""The guided sampler against a case with a known posterior.

Prior x1 ~ N(mu, s^2 I) has the closed-form velocity of the linear path; the evidence
exp(-beta |x1 - y|^2 / 2) gives a Gaussian posterior. With the exact guidance weight of
Proposition 1, lambda_g(t) = (1 - t) / t * beta_eff(t), beta_eff = 1 / (1 / beta + c_t),
the guided ODE transports noise to the posterior, so samples approach its mean and
variance as steps grow (Euler error only).
"""
from __future__ import annotations

import torch

from stages.backbones.base import time_grid
from stages.methods.guided import GuidanceSettings, GuidanceTrace, guided_velocity
from stages.methods.sampler import euler_sample

MU, S, BETA, Y = 1.0, 0.5, 8.0, -0.5


def exact_velocity(x, t, step):
    t = t.to(torch.float64)
    var_t = (1 - t) ** 2 + t ** 2 * S ** 2
    shape = x["shape"]
    return {"shape": MU + (t * S ** 2 - (1 - t)) / var_t * (shape - t * MU)}


def beta_eff(t: float) -> float:
    var_t = (1 - t) ** 2 + t ** 2 * S ** 2
    c_t = S ** 2 * (1 - t) ** 2 / var_t
    return 1.0 / (1.0 / BETA + c_t)


def energy(x1):
    e = 0.5 * ((x1 - Y) ** 2).flatten(1).sum(dim=1)
    return e, {"occupancy": e.detach(), "free": torch.zeros_like(e)}


def sample(steps: int, guided: bool, n: int = 4000) -> torch.Tensor:
    x = {"shape": torch.randn(n, 1, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)}
    velocity = exact_velocity
    if guided:
        settings = GuidanceSettings(lambda_g=1.0, lambda_v=1.0, through_network=True, normalize_grad=False,
                                    schedule=lambda t: (1 - t) / max(t, 1e-6) * beta_eff(t))
        velocity = guided_velocity(exact_velocity, energy, settings, GuidanceTrace())
    grid = time_grid(steps, 1.0).to(torch.float64)
    with torch.no_grad():
        return euler_sample(velocity, x, grid, progress=False)["shape"]


def test_unguided_exact_velocity_reproduces_the_prior():
    out = sample(100, guided=False)
    assert abs(out.mean().item() - MU) < 0.03
    assert abs(out.var().item() - S ** 2) < 0.03


def test_guided_samples_approach_the_analytic_posterior():
    precision = 1 / S ** 2 + BETA
    post_mean, post_var = (MU / S ** 2 + BETA * Y) / precision, 1 / precision
    errors = []
    for steps in (5, 20, 200):
        out = sample(steps, guided=True)
        errors.append(abs(out.mean().item() - post_mean))
    assert errors[-1] < 0.02
    assert errors[-1] < errors[0]
    out = sample(200, guided=True)
    assert abs(out.var().item() - post_var) < 0.01


def test_guidance_works_under_outer_no_grad_and_records_a_trace():
    trace = GuidanceTrace()
    settings = GuidanceSettings(lambda_g=1.0, lambda_v=1.0, through_network=False, normalize_grad=False,
                                schedule=lambda t: 1.0)
    v = guided_velocity(exact_velocity, energy, settings, trace)
    x = {"shape": torch.zeros(3, 1, 2, dtype=torch.float64)}
    with torch.no_grad():
        out = v(x, torch.tensor([0.5], dtype=torch.float64), 0)
    assert torch.isfinite(out["shape"]).all()
    assert len(trace.steps) == 1 and len(trace.per_sample(0)["energy"]) == 1


def test_nonfinite_energy_falls_back_to_unguided_velocity():
    trace = GuidanceTrace()
    settings = GuidanceSettings(lambda_g=1.0, lambda_v=1.0, through_network=True, normalize_grad=False,
                                schedule=lambda t: 1.0)

    def bad_energy(x1):
        e = (x1 * float("nan")).flatten(1).sum(dim=1)
        return e, {"occupancy": e.detach(), "free": e.detach()}

    v = guided_velocity(exact_velocity, bad_energy, settings, trace)
    x = {"shape": torch.ones(2, 1, 2, dtype=torch.float64)}
    t = torch.tensor([0.5], dtype=torch.float64)
    out = v(x, t, 0)
    assert torch.allclose(out["shape"], exact_velocity(x, t, 0)["shape"])
    assert trace.nonfinite_fallbacks == 2
