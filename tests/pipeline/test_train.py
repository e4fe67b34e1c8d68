"""`python -m pipeline.train`: bad settings are refused before any data is rendered, and the
training set is kept under a name derived from everything it holds."""
from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.train import check_training_config
from stages.backbones.tiny.model import TinyConfig
from stages.backbones.tiny.train import TrainSettings, ViewSettings, training_set_path
from tests.conftest import compose_config


@pytest.mark.parametrize("override, message", [
    ("train.n_objects=0", r"train\.n_objects=0: must be >= 1"),
    ("tracking.enabled=off", r"tracking\.enabled='off': must be true or false"),
    ("train.vae_steps=-1", r"train\.vae_steps=-1: must be >= 1"),
    ("train.flow_batch=0", r"train\.flow_batch=0: must be >= 1"),
    ("train.workers=0", r"train\.workers=0: must be >= 1"),
    ("train.mesh_resolution=2", r"train\.mesh_resolution=2: must be >= 8"),
    ("train.flow_lr=0", r"train\.flow_lr=0: must be > 0"),
    ("train.cond_dropout=2", r"train\.cond_dropout=2: must be in \[0\.0, 1\.0\]"),
    ("train.ema_decay=1.0", r"train\.ema_decay=1\.0: must be in \[0\.0, 1\.0\)"),
    ("train.vae_from=/nonexistent.safetensors", r"train\.vae_from=/nonexistent\.safetensors: no such weights file"),
    ("views.distance=0.5", r"views\.distance=0\.5: must exceed 0\.866"),
    ("views.elevation_min=70", r"views\.elevation_min=70"),
    ("views.size=100", r"views\.size=100: must be a multiple of model\.image=64"),
    ("model.grid=30", r"model\.grid=30: must be 4 x model\.latent=8"),
    ("model.heads=5", r"model\.width=128: must be a multiple of model\.heads=5"),
    ("model.feat=20", r"model\.feat=20: must be a multiple of 8"),
    ("model.depth=0", r"model\.depth=0: must be a positive integer"),
])
def test_bad_training_settings_are_refused_naming_the_key(override, message):
    with pytest.raises(ValueError, match=message):
        check_training_config(compose_config([override], name="train"))


def test_reusing_two_weights_files_at_once_is_refused(tmp_path):
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"x")
    cfg = compose_config([f"train.vae_from={weights}", f"train.decoder_refit_from={weights}"], name="train")
    with pytest.raises(ValueError, match="give one"):
        check_training_config(cfg)


def test_retraining_writes_the_runs_outputs_never_the_shipped_weights_unless_named(tmp_path):
    """Before, `python -m pipeline.train` without output= replaced the shipped weights file."""
    from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS

    cfg = compose_config([f"paths.outputs={tmp_path}"], name="train")
    assert Path(cfg.output) == tmp_path / "train" / "tiny.safetensors" and Path(cfg.output) != DEFAULT_WEIGHTS
    for override, message in (("output=null", r"output=None: give the weights file to write"),
                              (f"output={tmp_path}", r"is a folder; give the weights file to write")):
        with pytest.raises(ValueError, match=message):
            check_training_config(compose_config([override], name="train"))
    check_training_config(compose_config([f"output={DEFAULT_WEIGHTS}"], name="train"))


def test_the_defaults_are_the_dataclass_defaults():
    assert check_training_config(compose_config([], name="train")) == (TrainSettings(), ViewSettings(), TinyConfig())


def test_the_training_set_name_changes_with_everything_it_holds():
    base = training_set_path(Path("d"), TrainSettings(), TinyConfig(), ViewSettings())
    others = [training_set_path(Path("d"), TrainSettings(n_objects=10), TinyConfig(), ViewSettings()),
              training_set_path(Path("d"), TrainSettings(), TinyConfig(grid=64, latent=16), ViewSettings()),
              training_set_path(Path("d"), TrainSettings(), TinyConfig(image=128), ViewSettings()),
              training_set_path(Path("d"), TrainSettings(), TinyConfig(), ViewSettings(focal=300.0)),
              training_set_path(Path("d"), TrainSettings(), TinyConfig(), ViewSettings(elevation_max=45.0))]
    assert len({base, *others}) == 6
    same = training_set_path(Path("d"), TrainSettings(vae_steps=5, flow_lr=0.5), TinyConfig(width=64), ViewSettings())
    assert same == base  # training knobs and the network's width do not change the rendered data
