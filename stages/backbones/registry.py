"""Backbone selection by name; heavy GPU backbones are imported only when selected."""
from __future__ import annotations

from stages.backbones.base import Backbone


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
