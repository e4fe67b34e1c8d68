"""Shared fixtures: composing configs with Hydra's compose API on tiny debug settings."""
from __future__ import annotations

import os

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from pipeline.config import CONF_DIR

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def compose_config(overrides: list[str] | None = None, name: str = "config") -> DictConfig:
    """The composed config as `python -m pipeline <overrides>` would see it (no Hydra runtime)."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=list(overrides or []))


@pytest.fixture
def debug_cfg(tmp_path) -> DictConfig:
    """Debug config writing into a temporary outputs folder, tracking off."""
    return compose_config(["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false"])


def observed_inputs(cfg: DictConfig, num_views: int = 1, with_rays: bool = True):
    """Render the config's objects (observation stages only) and build every object's method
    inputs; returns (experiment, inputs)."""
    from pipeline.experiment import Experiment
    from pipeline.graph import RENDER, observation_graph
    from stages.inputs import object_inputs

    experiment = Experiment(cfg, progress=False, graph=observation_graph())
    experiment.executor.run()
    backbone = experiment.context.backbone
    inputs = [object_inputs(cfg, o.object_id, experiment.executor.artifact(RENDER, i), backbone, num_views, with_rays)
              for i, o in enumerate(experiment.objects)]
    return experiment, inputs
