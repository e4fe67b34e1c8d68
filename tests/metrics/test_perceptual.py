"""Perceptual metrics: ST-LPIPS / PSNR / SSIM sanity, LPIPS only from cached weights, never a download."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision

from stages.metrics import perceptual
from stages.metrics.perceptual import PSNR_CAP_DB, PerceptualMetric, backbone_weight_path, to_tensor


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """One intra-op thread: on 2 shared cores, thread barriers dominate small forwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture()
def empty_hub(tmp_path, monkeypatch):
    """A torch hub cache without any backbone weights."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    return tmp_path


@pytest.fixture()
def metric(empty_hub) -> PerceptualMetric:
    return PerceptualMetric(net="vgg")


def images(seed: int, count: int = 2, size: int = 64) -> np.ndarray:
    """Smooth random colour images on a white border (like renders)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (count, 8, 8, 3), dtype=np.uint8)
    out = coarse.repeat(size // 8, axis=1).repeat(size // 8, axis=2)
    out[:, :4], out[:, -4:], out[:, :, :4], out[:, :, -4:] = 255, 255, 255, 255
    return out


def test_identical_images_score_perfectly(metric):
    views = images(0)
    result = metric.compare(views, views.copy())
    assert result["stlpips_vgg"] == pytest.approx(0.0, abs=1e-6)
    assert result["psnr"] == PSNR_CAP_DB and result["ssim"] == pytest.approx(1.0)


def test_different_images_score_worse(metric):
    result = metric.compare(images(0), images(1))
    assert result["stlpips_vgg"] > 0.01
    assert np.isfinite(result["psnr"]) and result["psnr"] < 30 and result["ssim"] < 0.9


def test_channels_last_networks_give_the_plain_layout_value(empty_hub):
    """The metric runs its network channels-last and its first layer folded
    (stages.metrics.blur_fold) for speed; the value is the one the package's own contiguous,
    unfolded network gives, view by view."""
    from stlpips_pytorch import stlpips

    pred, gt = images(2, count=3), images(3, count=3)
    plain = stlpips.LPIPS(net="alex", variant="shift_tolerant", verbose=False).eval()
    with torch.no_grad():
        expected = float(plain(to_tensor(pred), to_tensor(gt)).mean())
    result = PerceptualMetric(net="alex").compare(pred, gt)
    assert result["stlpips_alex"] == pytest.approx(expected, rel=1e-5)


def test_lpips_absent_without_cached_weights(metric, empty_hub):
    assert not metric.lpips_available
    assert str(empty_hub) in metric.lpips_reason and "vgg16-397923af.pth" in metric.lpips_reason
    assert "lpips" not in metric.compare(images(0), images(1))
    assert "LPIPS unavailable" in metric.describe() and "ST-LPIPS" in metric.describe()
    with pytest.raises(RuntimeError, match="LPIPS unavailable"):
        PerceptualMetric(net="vgg", allow_fallback=False)


def test_lpips_built_offline_from_cached_weights(empty_hub, monkeypatch):
    """A (random) squeezenet checkpoint in the hub cache is enough: nothing is downloaded."""
    monkeypatch.setattr(perceptual, "_NETWORKS", {})
    path = backbone_weight_path("squeeze")
    path.parent.mkdir(parents=True)
    torch.save(torchvision.models.squeezenet1_1().state_dict(), path)
    metric = PerceptualMetric(net="squeeze", allow_fallback=False)
    result = metric.compare(images(0), images(1))
    assert metric.lpips_available and result["lpips"] > 0 and "stlpips_squeeze" not in result
    assert metric.describe().startswith("LPIPS (squeeze")


def test_written_out_weight_files_match_the_pinned_torchvision():
    for net, enum in (("vgg", torchvision.models.VGG16_Weights), ("alex", torchvision.models.AlexNet_Weights),
                      ("squeeze", torchvision.models.SqueezeNet1_1_Weights)):
        assert perceptual.BACKBONE_WEIGHT_FILES[net] == Path(enum.IMAGENET1K_V1.url).name


def test_note_without_networks_matches_the_metric(metric, empty_hub):
    assert perceptual.describe_perceptual("vgg") == metric.describe()


def test_weight_file_name_follows_torchvision():
    assert backbone_weight_path("vgg").name == "vgg16-397923af.pth"
    assert backbone_weight_path("alex").name == "alexnet-owt-7be5be79.pth"
    with pytest.raises(ValueError):
        backbone_weight_path("resnet")
    with pytest.raises(ValueError, match="ST-LPIPS"):
        PerceptualMetric(net="squeeze")


def test_inputs_are_validated_and_scaled(metric):
    tensor = to_tensor(np.array([[[[0, 255, 0]]]], dtype=np.uint8))
    assert tensor.shape == (1, 3, 1, 1) and tensor.flatten().tolist() == [-1.0, 1.0, -1.0]
    with pytest.raises(ValueError, match="differ in shape"):
        metric.compare(images(0, count=2), images(0, count=3))
    with pytest.raises(ValueError, match="uint8"):
        metric.compare(images(0).astype(np.float32), images(0))
