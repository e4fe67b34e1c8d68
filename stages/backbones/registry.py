"""Backbone selection by name; heavy GPU backbones are imported only when selected."""
from __future__ import annotations

import hashlib
from pathlib import Path

from stages.backbones.base import Backbone


def weights_fingerprint(cfg) -> str:
    """What identifies the backbone's weights in cache keys: the sha256 of the tiny weights
    file (so retrained weights never hit samples of the old ones, and moving the file
    changes nothing); for the GPU backbones, whose checkpoints are folders outside the
    project, the configured checkpoint location."""
    if cfg.name == "tiny":
        from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS

        path = Path(cfg.weights or DEFAULT_WEIGHTS)
        if not path.is_file():
            raise FileNotFoundError(f"tiny backbone weights not found at {path}; train them with `python -m pipeline.train`")
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return f"{cfg.name}:{cfg.weights}"


def load_backbone(cfg) -> Backbone:
    """The backbone named by ``cfg.name`` (``backbone`` config group)."""
    if cfg.name == "tiny":
        from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS, TinyBackbone

        backbone = TinyBackbone.load(cfg.weights or DEFAULT_WEIGHTS, device=cfg.device)
        if backbone.grid_resolution != cfg.grid_resolution:
            raise ValueError(f"backbone.grid_resolution={cfg.grid_resolution} but the tiny weights use {backbone.grid_resolution}")
        return backbone
    if cfg.name in ("sam3d", "trellis"):
        from stages.backbones.gpu import load_gpu_backbone

        return load_gpu_backbone(cfg)
    raise ValueError(f"unknown backbone {cfg.name!r} (tiny, sam3d, trellis)")
