"""A 3-step guided sample (and its prior) runs end to end through ``python -m pipeline`` on the
tiny instances of the upstream classes (subprocess, debug config, one object)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.backbones.conftest import requires_sam3d, requires_trellis, upstream_paths

REPO = Path(__file__).resolve().parents[2]
TINY = ["backbone.tiny_test_model=true", "backbone.device=cpu", "backbone.dtype=float32", "backbone.grid_resolution=32",
        "backbone.attention_layer=1"]


def run_tiny(backbone: str, tmp: Path) -> subprocess.CompletedProcess:
    """``python -m pipeline`` with the tiny backbone, 3 steps, 2 final projection steps, one object."""
    paths = os.pathsep.join(upstream_paths() + [os.environ.get("PYTHONPATH", "")])
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl",
                                                                                 "PYTHONPATH": paths}
    args = ["debug=default", f"backbone={backbone}", *TINY, "sampler.steps=3", "dataset.num_objects=1",
            "guidance.final_steps=2", f"paths.outputs={tmp}", "tracking.enabled=false"]
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=900)


def _assert_scored(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "CD x1e3" in proc.stdout and "prior (same objects" in proc.stdout


@requires_sam3d
def test_sam3d_guided_sample_runs_through_the_pipeline(tmp_path):
    _assert_scored(run_tiny("sam3d", tmp_path))


@requires_trellis
@pytest.mark.slow
def test_trellis_guided_sample_runs_through_the_pipeline(tmp_path):
    _assert_scored(run_tiny("trellis", tmp_path))
