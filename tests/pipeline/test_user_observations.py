"""`observations=files`: the user's own rays drive guidance, are validated before work, and
enter the cache key through their content."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from pipeline.experiment import Experiment
from tests.conftest import compose_config, observed_inputs


def _cfg(tmp_path, files: bool, *extra: str):
    """Debug config; no background rays (a user's file holds only the rays that hit something)."""
    overrides = ["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false", "sampler.steps=3",
                 "guidance.background_rays=false"]
    if files:
        overrides += ["observations=files", f"observations.root={tmp_path / 'obs'}"]
    return compose_config(overrides + list(extra))


def _write_rendered_rays_as_files(tmp_path) -> list:
    """Save every debug object's rendered rays as a user file (plus 5 NaN rays); return the inputs."""
    experiment, inputs = observed_inputs(_cfg(tmp_path, files=False))
    (tmp_path / "obs").mkdir()
    for spec, inp in zip(experiment.objects, inputs):
        points = np.concatenate([inp.rays.points, np.full((5, 3), np.nan)])
        origins = np.concatenate([inp.rays.origins, inp.rays.origins[:5]])
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=points, origins=origins)
    return inputs


def _guided(cfg, inputs) -> torch.Tensor:
    experiment = Experiment(cfg, progress=False)
    latents, _ = instantiate(cfg.method).sample(experiment.context.backbone, inputs, cfg, progress=False)
    return latents


def test_files_with_the_rendered_rays_give_the_rendered_sample(tmp_path):
    rendered = _write_rendered_rays_as_files(tmp_path)
    cfg = _cfg(tmp_path, files=True)
    _, from_files = observed_inputs(cfg)
    assert all(i.rays.dropped_nonfinite == 5 for i in from_files)
    assert torch.equal(_guided(_cfg(tmp_path, files=False), rendered), _guided(cfg, from_files))


def test_the_files_content_enters_the_sampling_key_only(tmp_path):
    _write_rendered_rays_as_files(tmp_path)

    def keys() -> tuple[str, str]:
        runs = Experiment(_cfg(tmp_path, files=True), progress=False).executor.resolve()
        return str(runs["sample"].key), str(runs["sample_prior"].key)

    before, prior_before = keys()
    first = sorted((tmp_path / "obs").glob("*.npz"))[0]
    with np.load(first) as data:
        points, origins = data["points"].copy(), data["origins"]
    points[0] += 0.01
    np.savez(first, points=points, origins=origins)
    after, prior_after = keys()
    assert before != after and prior_before == prior_after


def test_missing_or_unusable_files_fail_before_work_naming_the_culprit(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        Experiment(_cfg(tmp_path, files=True), progress=False)
    (tmp_path / "obs").mkdir()
    with pytest.raises(FileNotFoundError, match="no observation file for object"):
        Experiment(_cfg(tmp_path, files=True), progress=False)
    experiment = Experiment(_cfg(tmp_path, files=False), progress=False)
    for spec in experiment.objects:
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=np.full((10, 3), 3.0), origin=np.zeros(3))
    with pytest.raises(ValueError, match="none of its 10 points lies inside"):
        observed_inputs(_cfg(tmp_path, files=True))
