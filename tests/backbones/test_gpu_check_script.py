"""scripts/check_gpu_backbone.py fails with a clear message on what is missing (run here, on a
machine without CUDA)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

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
