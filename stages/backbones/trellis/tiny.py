"""The configs of TRELLIS' tiny test instance: the ckpts/*.json format (``{"name", "args"}``)
with the released classes at tiny sizes (latent 8^3 x 8, grid 32^3, 2 blocks of width 64) and
the tiny random DINOv2 stand-in loaded through torch.hub. Tests only."""
from __future__ import annotations

from typing import TYPE_CHECKING

from stages.backbones.upstream import TINY_HUB

if TYPE_CHECKING:
    from torch import nn

COND_WIDTH = 32


def configs() -> dict[str, dict]:
    """The flow, decoder and encoder configs, keyed by role."""
    flow = {"resolution": 8, "in_channels": 8, "model_channels": 64, "cond_channels": COND_WIDTH, "out_channels": 8,
            "num_blocks": 2, "num_heads": 2, "mlp_ratio": 2, "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": True,
            "use_fp16": False}
    vae = {"latent_channels": 8, "num_res_blocks": 1, "num_res_blocks_middle": 1, "use_fp16": False}
    return {"flow": {"name": "SparseStructureFlowModel", "args": flow},
            "decoder": {"name": "SparseStructureDecoder", "args": {**vae, "out_channels": 1, "channels": [16, 8, 8]}},
            "encoder": {"name": "SparseStructureEncoder", "args": {**vae, "in_channels": 1, "channels": [8, 8, 16]}}}


def image_encoder() -> nn.Module:
    """The tiny DINOv2 stand-in (random weights)."""
    import torch

    return torch.hub.load(str(TINY_HUB), "dinov2_tiny", source="local", pretrained=False)
