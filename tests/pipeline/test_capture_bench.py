"""The capture benchmark's own settings are refused before any capture is simulated."""
from __future__ import annotations

import pytest

from pipeline.capture_bench import _settings
from stages.capture.simulate import CaptureSettings
from tests.conftest import compose_config


@pytest.mark.parametrize("override, message", [
    ("bench.capture.views=0", "error: bench.capture: views must be >= 1"),
    ("+bench.capture.sensor.noise=1", "error: bench.capture: unknown setting(s) ['sensor.noise']"),
    ("bench.seed=-1", "error: bench.seed=-1: must be >= 0"),
    ("bench.num_points=0", "error: bench.num_points=0: must be >= 1"),
])
def test_bad_benchmark_settings_exit_naming_the_key(override, message, capsys):
    cfg = compose_config([override], name="capture_bench")
    with pytest.raises(SystemExit) as stop:
        _settings(cfg.bench)
    assert stop.value.code == 2 and capsys.readouterr().err.startswith(message)


def test_the_default_settings_are_the_simulator_defaults():
    assert _settings(compose_config([], name="capture_bench").bench) == CaptureSettings()
