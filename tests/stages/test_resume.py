"""Guided trajectories resume from the steps another run shared: the same latents and traces."""
from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

from pipeline.cache import Cache, stage_key
from pipeline.checkpoints import Checkpoints
from stages import sample as sample_stage
from stages.backbones.base import time_grid
from stages.methods.resume import TrajectoryCheckpoints, TrajectoryStore, milestones
from tests.conftest import compose_config, observed_inputs

STEPS = 10
FAKE_UPSTREAM = {"render_observations": "a" * 64, "observations": "b" * 64}


def _cfg(tmp, overrides: list[str]):
    return compose_config(["debug=default", f"paths.outputs={tmp}", "dataset.num_objects=1", f"sampler.steps={STEPS}",
                           *overrides])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """One debug object observed once; the backbone and its method inputs."""
    tmp = tmp_path_factory.mktemp("resume")
    cfg = _cfg(tmp, [])
    experiment, inputs = observed_inputs(cfg)
    return tmp, experiment.context.backbone, inputs, [o.entry for o in experiment.objects]


def _sample(scene, overrides: list[str], store: Cache | None):
    tmp, backbone, inputs, entries = scene
    cfg = _cfg(tmp, overrides)
    trajectory = None
    if store is not None:
        key = stage_key(sample_stage.stage(cfg), cfg, FAKE_UPSTREAM)
        trajectory = TrajectoryStore(Checkpoints(store, key), entries)
    return instantiate(cfg.method).sample(backbone, inputs, cfg, progress=False, trajectory=trajectory)


def _first_cooled_step(start: float) -> int:
    return int((time_grid(STEPS, 3.0) > start).nonzero()[0])


def _assert_equals_a_run_from_the_noise(scene, overrides: list[str], latents, traces) -> None:
    fresh, fresh_traces = _sample(scene, overrides, None)
    assert torch.equal(latents, fresh)
    assert traces == fresh_traces


def test_milestones_every_tenth_and_the_end():
    assert milestones(200, 10) == list(range(20, 201, 20))
    assert milestones(4, 10) == [1, 2, 3, 4]
    assert milestones(50, 0) == []
    with pytest.raises(ValueError):
        milestones(50, -1)


def test_cooldown_resumes_from_the_constant_run_and_equals_its_own_run(scene, tmp_path, capsys):
    store = Cache(tmp_path / "cache")
    cooled = ["guidance.schedule=cooldown", "guidance.cooldown_start=0.7"]
    first_cooled = _first_cooled_step(0.7)
    assert 1 < first_cooled < STEPS
    _sample(scene, ["guidance.schedule=constant"], store)
    assert "resume" not in capsys.readouterr().out
    resumed, resumed_traces = _sample(scene, cooled, store)
    assert f"resume at step {first_cooled} of {STEPS}" in capsys.readouterr().out
    _assert_equals_a_run_from_the_noise(scene, cooled, resumed, resumed_traces)


def test_final_projection_sweep_reuses_the_whole_loop(scene, tmp_path, capsys):
    store = Cache(tmp_path / "cache")
    _sample(scene, ["guidance.final_steps=0"], store)
    resumed, traces = _sample(scene, ["guidance.final_steps=3"], store)
    assert f"resume at step {STEPS} of {STEPS}" in capsys.readouterr().out
    _assert_equals_a_run_from_the_noise(scene, ["guidance.final_steps=3"], resumed, traces)


def test_a_different_weight_from_the_start_shares_nothing(scene, tmp_path, capsys):
    store = Cache(tmp_path / "cache")
    _sample(scene, ["guidance.schedule=constant"], store)
    _sample(scene, ["guidance.schedule=constant", "guidance.lambda_g=1000"], store)
    _sample(scene, ["guidance.schedule=constant", "guidance.lambda_f=2"], store)
    assert "resume" not in capsys.readouterr().out


class _Interrupted(Exception):
    """Stands for a user's Ctrl-C or a killed job in the middle of a trajectory."""


def test_an_interrupted_run_resumes_from_its_last_milestone(scene, tmp_path, capsys, monkeypatch):
    store = Cache(tmp_path / "cache")
    saver = TrajectoryCheckpoints.saver

    def stopping_saver(self, trace):
        save = saver(self, trace)

        def save_then_stop(step, x):
            save(step, x)
            if step == 6:
                raise _Interrupted

        return save_then_stop

    monkeypatch.setattr(TrajectoryCheckpoints, "saver", stopping_saver)
    with pytest.raises(_Interrupted):
        _sample(scene, ["guidance.schedule=constant"], store)
    monkeypatch.undo()
    resumed, traces = _sample(scene, ["guidance.schedule=constant"], store)
    assert f"resume at step 6 of {STEPS}" in capsys.readouterr().out
    _assert_equals_a_run_from_the_noise(scene, ["guidance.schedule=constant"], resumed, traces)


def test_an_unreadable_checkpoint_is_passed_over(scene, tmp_path):
    store = Cache(tmp_path / "cache")
    _sample(scene, ["guidance.schedule=constant"], store)
    for latent in (tmp_path / "cache" / "_checkpoints").glob("*/latent.npy"):
        latent.write_bytes(b"not a numpy file")
    with pytest.warns(UserWarning, match="unreadable"):
        resumed, _ = _sample(scene, ["guidance.schedule=cooldown", "guidance.cooldown_start=0.7"], store)
    fresh, _ = _sample(scene, ["guidance.schedule=cooldown", "guidance.cooldown_start=0.7"], None)
    assert torch.equal(resumed, fresh)


def test_checkpoints_never_enter_the_sample_key(tmp_path):
    keys = {stage_key(sample_stage.stage(cfg), cfg, FAKE_UPSTREAM)
            for cfg in (_cfg(tmp_path, [f"sampler.checkpoints={n}"]) for n in (0, 10))}
    assert len(keys) == 1


def test_only_methods_without_state_across_steps_resume():
    """MV-SAM3D's fusion fixes its view weights from the first step's attention, so a guided
    MV trajectory cannot start at a later step."""
    from pipeline.graph import method_config

    resumable = {name: instantiate(method_config(name)).resumable for name in ("ours", "ours_mv", "prior", "tto")}
    assert resumable == {"ours": True, "ours_mv": False, "prior": False, "tto": False}
