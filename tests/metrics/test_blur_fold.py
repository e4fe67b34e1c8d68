"""ST-LPIPS' first layer folded into one stride-2 convolution: the same values as the pair."""
from __future__ import annotations

import pytest
import torch
from stlpips_pytorch import stlpips

from stages.metrics.blur_fold import BlurFoldedConv, fold_blur_subsampling, foldable


@pytest.fixture(scope="module")
def alex() -> torch.nn.Module:
    """The package's own ST-LPIPS AlexNet, unmodified."""
    return stlpips.LPIPS(net="alex", variant="shift_tolerant", verbose=False).eval()


@pytest.mark.parametrize("height,width", [(256, 256), (255, 257), (64, 31), (33, 34), (40, 41), (17, 17)])
def test_folded_pair_equals_the_pair_at_every_parity(alex, height, width):
    """Even and odd stride-1 lengths in each axis exercise every border rule (copied first
    output, mirrored or half-weighted last output, the corners)."""
    conv, down = alex.net.slice1[0], alex.net.slice1[1]
    x = torch.rand(2, 3, height, width, generator=torch.Generator().manual_seed(height * width)) * 2 - 1
    with torch.no_grad():
        expected, folded = down(conv(x)), BlurFoldedConv(conv, down)(x)
    assert folded.shape == expected.shape
    assert torch.allclose(folded, expected, atol=2e-6, rtol=1e-5)


def test_only_the_alexnet_pair_is_folded_and_the_network_keeps_its_value(alex):
    vgg = stlpips.LPIPS(net="vgg", variant="shift_tolerant", verbose=False).eval()
    assert fold_blur_subsampling(vgg.net) == 0
    folded = stlpips.LPIPS(net="alex", variant="shift_tolerant", verbose=False).eval()
    assert fold_blur_subsampling(folded.net) == 1
    assert isinstance(folded.net.slice1[0], BlurFoldedConv) and isinstance(folded.net.slice1[1], torch.nn.Identity)
    generator = torch.Generator().manual_seed(0)
    a, b = (torch.rand(3, 3, 96, 96, generator=generator) * 2 - 1 for _ in range(2))
    with torch.no_grad():
        assert torch.allclose(folded(a, b), alex(a, b), rtol=1e-5, atol=1e-7)


def test_other_patterns_are_not_foldable(alex):
    conv, down = alex.net.slice1[0], alex.net.slice1[1]
    assert foldable(conv, down)
    assert not foldable(conv, torch.nn.ReLU())
    strided = torch.nn.Conv2d(3, 8, 3, stride=2)
    assert not foldable(strided, down)
    with pytest.raises(ValueError, match="stride-1"):
        BlurFoldedConv(strided, down)
