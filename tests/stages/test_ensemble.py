"""Ensembles (`sampler.ensemble`): K samples per object from independent noises, decoded as their
mean occupancy probability; member 0 is the single sample."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.executor import Graph
from pipeline.experiment import Experiment
from pipeline.graph import branch, observation_nodes
from stages.decode import decoded_logits, mean_occupancy_logits
from stages.sample import MEMBERS_FILE
from stages.seeding import noise_seed
from tests.conftest import compose_config


def test_member_zero_is_the_single_sample_noise_and_members_have_their_own():
    seeds = [noise_seed(3, "07_cups", member) for member in range(4)]
    assert seeds[0] == noise_seed(3, "07_cups")
    assert len(set(seeds)) == 4
    assert noise_seed(3, "07_cups", 2) == seeds[2]
    with pytest.raises(ValueError, match="member"):
        noise_seed(3, "07_cups", -1)


def test_mean_occupancy_is_the_mean_probability_as_logits():
    one = torch.tensor([[0.3, -2.0]])
    assert torch.equal(mean_occupancy_logits(one), one[0])
    members = torch.logit(torch.tensor([[0.9, 0.2, 0.5], [0.5, 0.4, 0.5]], dtype=torch.float64))
    assert torch.allclose(mean_occupancy_logits(members), torch.logit(torch.tensor([0.7, 0.3, 0.5], dtype=torch.float64)))
    disagree = torch.tensor([[12.0, -60.0], [-12.0, -60.0]])
    mean = mean_occupancy_logits(disagree)
    assert mean.dtype == torch.float32
    assert abs(float(mean[0])) < 1e-5
    assert float(mean[1]) == pytest.approx(float(torch.logit(torch.tensor(1e-6, dtype=torch.float64))), rel=1e-6)


def _decoded_branch(tmp, overrides: list[str]) -> tuple[Experiment, list, list]:
    cfg = compose_config(["debug=default", f"paths.outputs={tmp}", "tracking.enabled=false", *overrides])
    experiment = Experiment(cfg, progress=False, graph=Graph(tuple(observation_nodes() + branch("", "")[:2])))
    experiment.executor.run()
    return experiment, experiment.executor.artifacts("sample"), experiment.executor.artifacts("decode")


@pytest.fixture(scope="module")
def guided(tmp_path_factory):
    """The debug objects guided once and as an ensemble of three, in one store."""
    tmp = tmp_path_factory.mktemp("ensemble")
    _, single, _ = _decoded_branch(tmp, ["method=ours"])
    experiment, members, _ = _decoded_branch(tmp, ["method=ours", "sampler.ensemble=3"])
    return experiment, single, members


def test_an_ensemble_extends_the_single_sample(guided):
    experiment, single, ensemble = guided
    for one, many in zip(single, ensemble, strict=True):
        assert many.latents.shape == (3, *one.latent.shape)
        assert np.array_equal(many.latent, one.latent)
        assert many.trace == one.trace
        assert not np.array_equal(many.members[0], many.members[1])
        assert not np.array_equal(many.members[0], many.latent)
        assert one.members is None and one.latents.shape == (1, *one.latent.shape)
    entries = experiment.executor.runs["sample"].entries
    assert all((entry / MEMBERS_FILE).is_file() for entry in entries)


def test_an_ensemble_decodes_to_its_members_mean_occupancy(guided):
    experiment, _, ensemble = guided
    backbone = experiment.context.backbone
    with torch.no_grad():
        each = torch.stack([backbone.decode_logits(torch.from_numpy(s.latents)).cpu() for s in ensemble], dim=1)
    assert np.allclose(decoded_logits(backbone, ensemble), mean_occupancy_logits(each).numpy(), atol=1e-5)


def test_the_decode_stage_writes_the_ensemble_mean(tmp_path):
    experiment, samples, decoded = _decoded_branch(tmp_path, ["method=prior", "sampler.ensemble=2"])
    expected = decoded_logits(experiment.context.backbone, samples).astype(np.float16).astype(np.float32)
    assert np.array_equal(np.stack([d.logits for d in decoded]), expected)
    assert all(s.members.shape[0] == 1 for s in samples)
