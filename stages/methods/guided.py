"""Ray-consistent guidance of a velocity field (the paper's method, section "Guided SAM 3D").

Per step: x1_hat = x_t + (1 - t) v; J = ray_nll(decode(x1_hat)); the velocity becomes
lambda_v * v - lambda_g(t) * grad_{x_t} J. The gradient goes through the velocity network
and the decoder (paper) or skips the network Jacobian (FlowChef; then grad_{x_t} J is the
gradient at x1_hat). Without the Jacobian, ``inner_steps`` K > 1 splits that correction into
K gradient steps of lambda_g(t) / K on the clean estimate, each at the point the previous one
reached (the same total step size, following the energy where it curves). After the last
step, ``project`` can take plain gradient steps on the final latent (final projection).
Non-finite energies or corrections fall back to the unguided velocity for that sample and
are counted.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import torch

from stages.guidance.lattice_kernel import applies, lattice_energy
from stages.guidance.ray_likelihood import normalisers, observation_rows, ray_nll_terms
from stages.backbones.base import Latent
from stages.methods.sampler import VelocityFn, clean_estimate

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx

    from stages.guidance.ray_likelihood import Observations


EnergyFn = Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, torch.Tensor]]]


@dataclass
class GuidanceSettings:
    """Knobs of the guidance velocity (mirrors conf/guidance).

    Fields:
        lambda_g: base guidance weight; the step's weight is lambda_g * schedule(t).
        lambda_v: weight of the model's own velocity.
        schedule: t -> multiplier of lambda_g.
        through_network: differentiate through the velocity network (else skip its Jacobian).
        normalize_grad: rescale the gradient to the velocity's norm.
        inner_steps: gradient steps per sampling step (Jacobian-free only; 1 = one step).
    """

    lambda_g: float
    lambda_v: float
    schedule: Callable[[float], float]
    through_network: bool
    normalize_grad: bool
    inner_steps: int = 1

    def __post_init__(self) -> None:
        """Refuse inner steps through the network (the network Jacobian is taken at x_t once)."""
        if self.inner_steps < 1 or (self.inner_steps > 1 and self.through_network):
            raise ValueError(f"inner_steps={self.inner_steps}: must be >= 1, and 1 with through_network")

    def weight(self, t: float) -> float:
        """The guidance weight of the step at time t: lambda_g * schedule(t)."""
        return self.lambda_g * self.schedule(t)


@dataclass
class GuidanceTrace:
    """Per-step records: energy terms, gradient and velocity norms, weight, fallbacks."""

    steps: list[dict] = field(default_factory=list)
    nonfinite_fallbacks: int = 0

    def per_sample(self, b: int) -> dict:
        """The trace of one batch element as lists (JSON-ready)."""
        keys = ("t", "weight", "occupancy", "free", "energy", "grad_norm", "velocity_norm")
        out = {k: [s[k] if k in ("t", "weight") else s[k][b] for s in self.steps] for k in keys}
        out["nonfinite_fallbacks"] = [s["fallback"][b] for s in self.steps].count(True)
        return out


def ray_energy(decode: Callable[[torch.Tensor], torch.Tensor], obs: Observations, lambda_f: float, reduction: str,
               terms: str, grid_logits: Callable[[torch.Tensor], torch.Tensor] = lambda logits: logits,
               chunk: int = 0, kernel_factor: int | None = None) -> EnergyFn:
    """J(x1) = occupancy + lambda_f * free-space term of ray_nll on the decoded logits (per
    sample), read on the likelihood's grid (``grid_logits``: the decoder's own grid by default).

    With ``chunk`` > 0 the decoder and the energy run ``chunk`` objects at a time, each chunk's
    forward and backward together while its grids are still in the CPU's caches, and the
    gradient reaches the caller through one autograd node (:class:`_ChunkedEnergy`): a guided
    step at batch 30 was 10-25 % faster in chunks of 8 than in one pass on a 2-core CPU
    (docs/benchmarks.md), with values and gradients equal to float rounding. 0: one pass.
    ``kernel_factor`` s (``grid_logits`` being the trilinear lattice s times finer, s = 1 the
    grid itself) computes the energy with the compiled kernel of
    :mod:`stages.guidance.lattice_kernel` wherever it applies (equal to float rounding); None:
    always the PyTorch path.
    """
    occ_weight = 1.0 if terms in ("both", "occupancy") else 0.0
    free_weight = lambda_f if terms in ("both", "free") else 0.0

    def compiled(logits: torch.Tensor, part) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        occ_div, free_div = normalisers(part, reduction, logits)
        total, occ, free = lattice_energy(logits, kernel_factor, part, occ_weight / occ_div, free_weight / free_div)
        return total, {"occupancy": occ / occ_div, "free": free / free_div}

    def whole(x1: torch.Tensor, part) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logits = decode(x1)
        if kernel_factor is not None and applies(logits, part):
            return compiled(logits, part)
        parts = ray_nll_terms(grid_logits(logits), part, reduction=reduction)
        occ, free = parts["occupancy"], parts["free"]
        total = {"occupancy": occ, "free": lambda_f * free, "both": occ + lambda_f * free}[terms]
        return total, {"occupancy": occ.detach(), "free": free.detach()}

    if chunk <= 0:
        return lambda x1: whole(x1, obs)
    parts: dict[tuple[int, int], object] = {}

    def chunked(x1: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        bounds = [(start, min(start + chunk, x1.shape[0])) for start in range(0, x1.shape[0], chunk)]
        for bound in bounds:
            if bound not in parts:
                parts[bound] = observation_rows(obs, *bound)
        total, occ, free = _ChunkedEnergy.apply(x1, lambda x, bound: whole(x, parts[bound]), bounds)
        return total, {"occupancy": occ, "free": free}

    return chunked


class _ChunkedEnergy(torch.autograd.Function):
    """An energy computed chunk by chunk together with its gradient, which the backward
    replays (scaled by the incoming gradient): the caller's autograd sees one node."""

    @staticmethod
    def forward(ctx: FunctionCtx, x1: torch.Tensor,
                energy_of_chunk: Callable[[torch.Tensor, tuple[int, int]],
                                          tuple[torch.Tensor, dict[str, torch.Tensor]]],
                bounds: list[tuple[int, int]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, occupancy, free) per sample; each chunk's gradient is kept for the backward."""
        totals, grads, occupancy, free = [], [], [], []
        for bound in bounds:
            with torch.enable_grad():
                x = x1[bound[0]:bound[1]].detach().requires_grad_(True)
                total, parts = energy_of_chunk(x, bound)
                grad, = torch.autograd.grad(total.sum(), x)
            totals.append(total.detach())
            grads.append(grad)
            occupancy.append(parts["occupancy"])
            free.append(parts["free"])
        ctx.save_for_backward(torch.cat(grads))
        occupancy, free = torch.cat(occupancy), torch.cat(free)
        ctx.mark_non_differentiable(occupancy, free)
        return torch.cat(totals), occupancy, free

    @staticmethod
    def backward(ctx: FunctionCtx, grad_total: torch.Tensor, _occupancy: torch.Tensor, _free: torch.Tensor
                 ) -> tuple[torch.Tensor, None, None]:
        """The saved gradient scaled per sample by the total's incoming gradient."""
        grad, = ctx.saved_tensors
        return grad * grad_total.reshape(-1, *([1] * (grad.dim() - 1))), None, None


def guided_velocity(base: VelocityFn, energy_fn: EnergyFn, settings: GuidanceSettings,
                    trace: GuidanceTrace) -> VelocityFn:
    """Wrap ``base`` so every call returns the guided velocity (works under outer no_grad)."""

    def velocity(x: Latent, t: torch.Tensor, step: int) -> Latent:
        weight = settings.weight(float(t))
        with torch.enable_grad():
            xs = x["shape"].detach().requires_grad_(True)
            if settings.through_network:
                v = base({**x, "shape": xs}, t, step)["shape"]
            else:
                with torch.no_grad():
                    v = base(x, t, step)["shape"]
            energy, terms = energy_fn(clean_estimate(xs, v, t))
            grad, = torch.autograd.grad(energy.sum(), xs)
            if settings.inner_steps > 1 and weight > 0:
                grad = _inner_descent(energy_fn, clean_estimate(xs, v, t).detach(), grad, weight, settings.inner_steps)
        v = v.detach()
        if settings.normalize_grad:
            grad = grad * (v.flatten(1).norm(dim=1) / grad.flatten(1).norm(dim=1).clamp_min(1e-12))[:, None, None]
        correction = weight * grad
        bad = ~(torch.isfinite(energy.detach()) & torch.isfinite(correction).flatten(1).all(dim=1))
        grad = torch.where(bad[:, None, None], torch.zeros_like(grad), grad)
        correction = torch.where(bad[:, None, None], torch.zeros_like(correction), correction)
        trace.nonfinite_fallbacks += int(bad.sum())
        trace.steps.append({"t": float(t), "weight": weight, "energy": energy.detach().tolist(),
                            "occupancy": terms["occupancy"].tolist(), "free": terms["free"].tolist(),
                            "grad_norm": grad.flatten(1).norm(dim=1).tolist(),
                            "velocity_norm": v.flatten(1).norm(dim=1).tolist(), "fallback": bad.tolist()})
        return {**x, "shape": settings.lambda_v * v - correction}

    return velocity


def _inner_descent(energy_fn: EnergyFn, x1: torch.Tensor, first_grad: torch.Tensor, weight: float,
                   steps: int) -> torch.Tensor:
    """K gradient steps of weight / K from x1, the first along ``first_grad``; returns the
    equivalent gradient (x1 - z_K) / weight, so the caller applies the same total weight."""
    z = x1 - (weight / steps) * first_grad
    for _ in range(steps - 1):
        zs = z.detach().requires_grad_(True)
        energy, _ = energy_fn(zs)
        grad, = torch.autograd.grad(energy.sum(), zs)
        z = z - (weight / steps) * grad
    return (x1 - z) / weight


def project(x: torch.Tensor, energy_fn: EnergyFn, steps: int, lr: float) -> torch.Tensor:
    """``steps`` plain gradient steps of size ``lr`` on latents against the energy (final
    projection onto the observations); a sample whose step is not finite keeps its latent."""
    for _ in range(steps):
        with torch.enable_grad():
            xs = x.detach().requires_grad_(True)
            energy, _ = energy_fn(xs)
            grad, = torch.autograd.grad(energy.sum(), xs)
        moved = x - lr * grad
        ok = torch.isfinite(moved).flatten(1).all(dim=1)
        x = torch.where(ok[:, None, None], moved, x).detach()
    return x
