"""The capture benchmark's settings are refused, naming the key, before any capture is simulated."""
from __future__ import annotations

import pytest

from pipeline.capture_bench import check_bench
from stages.capture.simulate import CaptureSettings
from tests.conftest import compose_config


@pytest.mark.parametrize("override, message", [
    ("bench.capture.views=0", "bench.capture: views must be >= 1"),
    ("bench.capture.views=abc", "bench.capture: views must be an integer, got 'abc'"),
    ("+bench.capture.sensor.noise=1", "bench.capture: unknown setting(s) ['sensor.noise']"),
    ("bench.seed=-1", "bench.seed=-1: must be >= 0"),
    ("bench.num_points=0", "bench.num_points=0: must be >= 1"),
    ("bench.meshes=[]", "bench.meshes=[]: give a non-empty list"),
    ("bench.meshes=torus", "bench.meshes='torus': give a non-empty list"),
    ("bench.meshes=[torus,nope]", "bench.meshes: unknown meshes ['nope']"),
    ("bench.meshes=[torus,blob,torus]", "bench.meshes: ['torus'] listed more than once"),
    ("bench.targets.silhouette_iou=2", "bench.targets.silhouette_iou=2: must be in [0.0, 1.0]"),
    ("bench.targets.silhouette_iou=0", "bench.targets.silhouette_iou=0: must be > 0"),
    ("bench.targets.chamfer_ratio=0", "bench.targets.chamfer_ratio=0: must be > 0"),
    ("bench.targets.residual_fraction=-0.1", "bench.targets.residual_fraction=-0.1: must be >= 0"),
    ("summary.prior_baseline=false", "summary.prior_baseline=false: the capture benchmark compares"),
    ("guidance.lambda_g=-1", "guidance.lambda_g=-1: must be >= 0"),
    ("captures.view.size=100", "captures.view.size=100: must be a positive multiple of 64"),
])
def test_bad_benchmark_settings_are_refused_naming_the_key(override, message):
    """Before, an empty mesh list scored every capture left in the folder, a repeated mesh was
    scored once, a string view count raised Python's TypeError, and the run's own config was
    checked only after the captures had been simulated."""
    cfg = compose_config([override], name="capture_bench")
    with pytest.raises(ValueError) as refused:
        check_bench(cfg)
    assert str(refused.value).startswith(message)


def test_the_default_settings_are_the_simulator_defaults():
    names, settings = check_bench(compose_config([], name="capture_bench"))
    assert settings == CaptureSettings()
    assert names == ["torus", "trefoil_knot", "spring", "star", "blob", "dumbbell", "rocket", "stairs", "mushroom",
                     "goblet"]
