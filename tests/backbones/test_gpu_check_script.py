"""scripts/check_gpu_backbone.py fails with a clear message on what is missing (run here, on a
machine without CUDA), and its timed path through the pipeline runs on the tiny instances."""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

from tests.backbones.conftest import requires_sam3d
from tests.backbones.test_pipeline_runs import TINY

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "check_gpu_backbone.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


def test_without_a_checkpoint_folder_it_says_which_to_give():
    proc = _run()
    assert proc.returncode == 2 and "give at least one checkpoint folder: --sam3d DIR and/or --trellis DIR" in proc.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_without_cuda_each_backbone_fails_naming_the_device_key(tmp_path):
    proc = _run("--sam3d", str(tmp_path / "sam"), "--trellis", str(tmp_path / "trellis"), "--outputs", str(tmp_path))
    assert proc.returncode == 1, proc.stderr[-2000:]
    for name in ("sam3d", "trellis"):
        assert f"{name}: cannot run: backbone.device='cuda' but torch sees no CUDA device" in proc.stderr


def _script_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("check_gpu_backbone", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@requires_sam3d
def test_the_check_runs_its_timed_prior_and_guided_sample_on_the_tiny_instances(tmp_path):
    """The script's own path through the pipeline (its config, its timed sampler, its report),
    on the CPU with the tiny instances of SAM 3D's classes. Before, its timed sampler lacked the
    ``after_step`` argument the methods pass, so on a GPU it failed at the first sample."""
    import stages.methods.base as method_base

    script = _script_module()
    original = method_base.euler_sample
    args = argparse.Namespace(dtype="float32", steps=3)
    lines = script.check("sam3d", str(tmp_path / "unused"), args, tmp_path, device="cpu",
                         extra=["debug=default", *TINY, "guidance.final_steps=2"])
    assert lines[0].startswith("sam3d: cpu, dtype float32, 3 steps, object ")
    for name, summary, per_step in (("prior", lines[1], lines[2]), ("ours", lines[3], lines[4])):
        assert summary.split()[:3] == [name, "CD", "x1e3"] and "GPU" not in summary
        assert len(per_step.split(":")[1].split()) == 3
    assert method_base.euler_sample is original
