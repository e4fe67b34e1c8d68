"""``backbone.dtype=bfloat16`` runs the tiny instances under autocast on the CPU: outputs stay
float32, close to the float32 run but not equal to it (so the precision really changed)."""
from __future__ import annotations

import pytest
import torch

from stages.backbones.gpu import Sam3dSpec, TrellisSpec
from tests.backbones.conftest import make_views, requires_sam3d, requires_trellis


def _outputs(cls, dtype: str) -> list[torch.Tensor]:
    backbone = cls(device="cpu", dtype=dtype, tiny_test_model=True, grid_resolution=32, attention_layer=1).load()
    cond = backbone.condition(make_views())
    x = backbone.noise(2, torch.Generator().manual_seed(1))["shape"].requires_grad_(True)
    v = backbone.velocity({"shape": x}, torch.tensor([0.3]), cond, 2.0, (0.0, 0.5))["shape"]
    logits = backbone.decode_logits(x + v)
    logits.sum().backward()
    return [v.detach(), logits.detach(), x.grad]


@pytest.mark.parametrize("cls", [pytest.param(Sam3dSpec, marks=requires_sam3d),
                                 pytest.param(TrellisSpec, marks=requires_trellis)])
def test_bfloat16_autocast_is_close_to_float32(cls):
    for full, half in zip(_outputs(cls, "float32"), _outputs(cls, "bfloat16")):
        error = float((full - half).abs().max() / full.abs().max())
        assert half.dtype == torch.float32 and 0 < error < 0.1
