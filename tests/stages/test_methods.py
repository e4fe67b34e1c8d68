"""Baselines and guidance on the embedded backbone."""
from __future__ import annotations

import numpy as np
import torch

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


def test_guidance_lowers_energy_and_chamfer_relative_to_the_prior(tmp_path):
    from hydra.utils import instantiate

    from pipeline.graph import RENDER, method_config
    from stages.datasets.meshing import load_mesh
    from stages.decode import logits_to_mesh
    from stages.guidance.ray_likelihood import ray_nll
    from stages.methods.ours import likelihood_of, observe
    from stages.metrics.chamfer import evaluate_geometry
    from tests.conftest import compose_config, observed_inputs

    cfg = compose_config(["debug=default", f"paths.outputs={tmp_path}", "sampler.steps=25"])
    experiment, inputs = observed_inputs(cfg)
    bb = experiment.context.backbone
    entries = experiment.executor.runs[RENDER].entries
    likelihood = likelihood_of(cfg.guidance)
    obs = observe(likelihood, inputs, bb)
    results = {}
    for name, method in (("prior", instantiate(method_config("prior"))), ("ours", instantiate(cfg.method))):
        latents, _ = method.sample(bb, inputs, cfg, progress=False)
        with torch.no_grad():
            logits = bb.decode_logits(latents)
        energy = ray_nll(likelihood.grid_logits(logits), obs, cfg.guidance.lambda_f, "per_ray")
        cds = [evaluate_geometry(logits_to_mesh(lg.numpy()), load_mesh(e / "gt.glb"), num_points=3000, icp={"rotation_starts": 1}).metrics["cd"]
               for lg, e in zip(logits, entries)]
        results[name] = (energy, np.mean(cds))
    assert torch.all(results["ours"][0] < results["prior"][0])
    assert results["ours"][1] < results["prior"][1]


def test_likelihood_methods_read_counts_instead_of_building_rays():
    """With the observations stage's counts, ours and tto build no rays; SpaceControl, which
    voxelises the points themselves, still does; without counts every ray method does."""
    from hydra.utils import instantiate

    from pipeline.graph import method_config
    from stages.sample import _needs_rays

    counts = object()
    needs = {name: _needs_rays(instantiate(method_config(name)), counts) for name in ("ours", "tto", "spacecontrol", "prior")}
    assert needs == {"ours": False, "tto": False, "spacecontrol": True, "prior": False}
    assert _needs_rays(instantiate(method_config("ours")), None)
