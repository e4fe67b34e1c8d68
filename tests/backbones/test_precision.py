"""``backbone.dtype=bfloat16`` runs the upstream tiny instances and the embedded backbone under
autocast on the CPU: outputs stay float32, close to the float32 run but not equal to it (so the
precision really changed); a dtype the device lacks is refused, naming the key."""
from __future__ import annotations

import pytest
import torch

from stages.backbones.base import bf16_supported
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


def _tiny_outputs(dtype: str) -> list[torch.Tensor]:
    from stages.backbones.tiny.backbone import TinySpec

    spec = TinySpec(dtype=dtype)
    spec.check()
    backbone = spec.load()
    x = backbone.noise(2, torch.Generator().manual_seed(1))["shape"].requires_grad_(True)
    null = backbone.flow.null_condition(2)
    v = backbone.velocity({"shape": x}, torch.tensor([0.3]), null, 2.0, (0.0, 1.0))["shape"]
    logits = backbone.decode_logits(x + v)
    logits.sum().backward()
    return [v.detach(), logits.detach(), x.grad]


@pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU has no native bfloat16")
def test_tiny_bfloat16_is_close_to_float32_and_keys_apart():
    from stages.backbones.tiny.backbone import TinySpec

    for full, half in zip(_tiny_outputs("float32"), _tiny_outputs("bfloat16")):
        error = float((full - half).abs().max() / full.abs().max())
        assert half.dtype == torch.float32 and 0 < error < 0.1
    plain, bf16 = TinySpec().weights_fingerprint(), TinySpec(dtype="bfloat16").weights_fingerprint()
    assert len(plain) == 64 and bf16 == f"{plain}:bfloat16", "float32 keys stay those of earlier versions"


def test_dtype_refused_where_the_device_lacks_it(monkeypatch):
    from stages.backbones import base
    from stages.backbones.tiny.backbone import TinySpec

    with pytest.raises(ValueError, match="backbone.dtype='half'"):
        TinySpec(dtype="half").check()
    with pytest.raises(ValueError, match="float16 needs a CUDA device"):
        TinySpec(dtype="float16").check()
    monkeypatch.setattr(base, "bf16_supported", lambda device: False)
    with pytest.raises(ValueError, match="no native bfloat16"):
        TinySpec(dtype="bfloat16").check()
