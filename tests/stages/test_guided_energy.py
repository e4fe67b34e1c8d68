"""The guided energy computed in chunks of objects equals the one-pass energy."""
from __future__ import annotations

import pytest
import torch

from stages.guidance.likelihoods import SubvoxelLikelihood
from stages.guidance.ray_likelihood import BatchedRayObservations, RayObservations
from stages.methods.guided import project, ray_energy
from tests.guidance.test_ray_likelihood import random_rays

RESOLUTION = 8


def _decoder() -> torch.nn.Module:
    """A small random decoder: (B, 4, 2) latents -> (B, 8, 8, 8) logits, nonlinear."""
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(8, 64), torch.nn.Tanh(),
                               torch.nn.Linear(64, RESOLUTION ** 3), torch.nn.Unflatten(1, (RESOLUTION,) * 3))


@pytest.mark.parametrize("layout", ["dense", "sparse"])
def test_chunks_give_the_one_pass_energy_terms_and_gradients(layout: str) -> None:
    """Five objects in chunks of two (a short last chunk): the same energies, terms and
    gradients, also when the gradient continues through a map before the energy (as through
    the velocity network)."""
    decoder = _decoder().double()
    likelihood = SubvoxelLikelihood(upsample=2)
    observations = [RayObservations.from_points(*random_rays(40, 60 + b), RESOLUTION * 2) for b in range(5)]
    obs = BatchedRayObservations.from_list(observations, layout=layout)
    x = torch.randn(5, 4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    results = []
    for chunk in (0, 2):
        energy = ray_energy(decoder, obs, 0.7, "per_ray", "both", likelihood.grid_logits, chunk)
        xs = x.clone().requires_grad_(True)
        total, terms = energy(torch.sin(xs) * 2)
        (grad,) = torch.autograd.grad((total * torch.arange(1.0, 6.0, dtype=torch.float64)).sum(), xs)
        results.append((total.detach(), terms["occupancy"], terms["free"], grad))
    for one_pass, chunked in zip(*results):
        torch.testing.assert_close(chunked, one_pass, rtol=1e-12, atol=1e-12)


def test_projection_with_chunks_moves_latents_as_one_pass() -> None:
    decoder = _decoder().double()
    likelihood = SubvoxelLikelihood(upsample=2)
    obs = BatchedRayObservations.from_list([RayObservations.from_points(*random_rays(40, 80 + b), RESOLUTION * 2)
                                            for b in range(3)])
    x = torch.randn(3, 4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    moved = [project(x, ray_energy(decoder, obs, 1.0, "per_ray", "both", likelihood.grid_logits, chunk), 3, 0.5)
             for chunk in (0, 1)]
    torch.testing.assert_close(moved[1], moved[0], rtol=1e-12, atol=1e-12)
    assert not torch.equal(moved[0], x)
