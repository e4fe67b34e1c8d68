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
