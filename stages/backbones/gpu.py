"""SAM 3D and TRELLIS adapters (GPU only, optional extra).

Not yet implemented or verified on a GPU: selecting them fails at once with a message
saying what is missing, so no run silently falls back to another model.
"""
from __future__ import annotations

import importlib.util


def missing_requirements(name: str) -> list[str]:
    """What this machine lacks to run backbone ``name``."""
    missing = []
    package = {"sam3d": "sam3d_objects", "trellis": "trellis"}[name]
    if importlib.util.find_spec(package) is None:
        missing.append(f"the upstream package `{package}` (see README: optional GPU backbones)")
    import torch

    if not torch.cuda.is_available():
        missing.append("a CUDA GPU (SAM 3D needs >= 32 GB)")
    return missing


def load_gpu_backbone(cfg):
    """Fail clearly: the adapter is not available in this build."""
    missing = missing_requirements(cfg.name)
    detail = "; ".join(missing) if missing else "the adapter itself (not implemented in this version)"
    raise RuntimeError(f"backbone={cfg.name} cannot run here: missing {detail}")
