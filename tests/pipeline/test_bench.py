"""The benchmark measures what the guided step computes, timed in turns."""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from pipeline.bench import energy_alone, interleaved_medians
from stages.guidance.likelihoods import Rays, SubvoxelLikelihood
from stages.guidance.ray_likelihood import BatchedRayObservations, ray_nll
from tests.guidance.test_ray_likelihood import random_rays


@pytest.mark.parametrize("factor", [None, 2])
@pytest.mark.parametrize("chunk,layout", [(0, "dense"), (2, "dense"), (3, "sparse"), (8, "sparse")])
def test_energy_alone_gives_the_whole_batch_gradient_in_any_chunking(chunk, layout, factor):
    """Chunked or in one pass, through the PyTorch path or the compiled kernel (factor 2), the
    timed call returns the gradient of the batch's energy."""
    resolution, batch = 6, 5
    lik = SubvoxelLikelihood(upsample=2, surface_depth=0.25, free_band=1.0)
    obs = BatchedRayObservations.from_list(
        [lik.observe(Rays.make(*random_rays(30, seed)), resolution) for seed in range(batch)], layout)
    logits = torch.randn(batch, resolution, resolution, resolution, generator=torch.Generator().manual_seed(0))
    cfg = OmegaConf.create({"guidance": {"reduction": "per_ray", "lambda_f": 2.0, "terms": "both"}})
    expected = logits.clone().requires_grad_(True)
    ray_nll(lik.grid_logits(expected), obs, 2.0, "per_ray").sum().backward()
    grad = energy_alone(cfg, lik, obs, logits, chunk, factor)()
    assert grad.shape == logits.shape
    torch.testing.assert_close(grad, expected.grad, rtol=1e-5, atol=1e-7)


def test_interleaved_medians_time_the_calls_in_turns():
    """One untimed round, then one call of each per round, so host drift hits every call alike."""
    order: list[str] = []
    medians = interleaved_medians({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, repeats=3)
    assert order == ["a", "b"] * 4
    assert set(medians) == {"a", "b"} and all(seconds >= 0 for seconds in medians.values())
