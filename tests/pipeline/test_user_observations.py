"""`observations=files`: the user's own rays drive guidance, are validated before work, and
enter the cache key through their content."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.cache import stage_key
from pipeline.runner import Runner
from stages import guided_sample, sample_prior
from stages.methods.run import sample
from tests.conftest import compose_config


def _cfg(tmp_path, files: bool, *extra: str):
    overrides = ["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false", "sampler.steps=3"]
    if files:
        overrides += ["observations=files", f"observations.root={tmp_path / 'obs'}"]
    return compose_config(overrides + list(extra))


def _write_rendered_rays_as_files(tmp_path) -> Runner:
    """Save every debug object's rendered rays as a user file; return the rendered-source runner."""
    runner = Runner(_cfg(tmp_path, files=False), progress=False)
    _, entries = runner.render()
    emap = {o.entry: e for o, e in zip(runner.objects, entries)}
    (tmp_path / "obs").mkdir()
    for spec, inp in zip(runner.objects, runner._inputs(emap, runner.objects, multiview=False)):
        points = np.concatenate([inp.rays.points, np.full((5, 3), np.nan)])
        origins = np.concatenate([inp.rays.origins, inp.rays.origins[:5]])
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=points, origins=origins)
    return runner


def _guided(runner: Runner) -> torch.Tensor:
    _, entries = runner.render()
    emap = {o.entry: e for o, e in zip(runner.objects, entries)}
    inputs = runner._inputs(emap, runner.objects, multiview=False)
    latents, _ = sample(runner.backbone, runner.cfg.method, runner.cfg.sampler, runner.cfg.guidance, inputs,
                        runner.cfg.backbone.attention_layer, progress=False)
    return latents


def test_files_with_the_rendered_rays_give_the_rendered_sample(tmp_path):
    rendered = _write_rendered_rays_as_files(tmp_path)
    from_files = Runner(_cfg(tmp_path, files=True), progress=False)
    inputs = from_files._inputs({o.entry: e for o, e in zip(from_files.objects, from_files.render()[1])},
                                from_files.objects, multiview=False)
    assert all(i.rays.dropped_nonfinite == 5 for i in inputs)
    assert torch.equal(_guided(rendered), _guided(from_files))


def test_the_files_content_enters_the_guided_key_only(tmp_path):
    _write_rendered_rays_as_files(tmp_path)
    render_key = "a" * 64

    def keys() -> tuple[str, str]:
        cfg = Runner(_cfg(tmp_path, files=True), progress=False).cfg
        prior = stage_key(sample_prior.STAGE, cfg, {"render_observations": render_key})
        return str(stage_key(guided_sample.stage_for(cfg), cfg, {"render_observations": render_key})), str(prior)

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
        Runner(_cfg(tmp_path, files=True), progress=False)
    (tmp_path / "obs").mkdir()
    with pytest.raises(FileNotFoundError, match="no observation file for object"):
        Runner(_cfg(tmp_path, files=True), progress=False)
    runner = Runner(_cfg(tmp_path, files=False), progress=False)
    for spec in runner.objects:
        np.savez(tmp_path / "obs" / f"{spec.object_id}.npz", points=np.full((10, 3), 3.0), origin=np.zeros(3))
    files_runner = Runner(_cfg(tmp_path, files=True), progress=False)
    with pytest.raises(ValueError, match="none of its 10 points lies inside"):
        files_runner._inputs({o.entry: e for o, e in zip(files_runner.objects, files_runner.render()[1])},
                             files_runner.objects, multiview=False)
