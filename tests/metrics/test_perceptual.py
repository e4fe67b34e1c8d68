"""Perceptual metrics: ST-LPIPS / PSNR / SSIM sanity, LPIPS only from cached weights, never a download."""
from __future__ import annotations

import math
import warnings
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


def noisy_pair(seed: int, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Rendered-like views (white borders, flat patches, saturated pixels) and a noisy copy."""
    rng = np.random.default_rng(seed)
    gt = images(seed, shape[0], shape[1])[:, :, : shape[2]].copy()
    gt[:, ::5] = 0
    noise = rng.integers(-60, 61, gt.shape)
    return np.clip(gt.astype(int) + noise, 0, 255).astype(np.uint8), gt


@pytest.mark.parametrize("shape, window", [((3, 64, 64), 7), ((2, 40, 56), 7), ((1, 8, 16), 7), ((2, 24, 32), 3),
                                           ((1, 16, 16), 5)])
def test_ssim_and_psnr_equal_scikit_image(shape, window):
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    pred, gt = noisy_pair(sum(shape), shape)
    expected = [structural_similarity(g, p, channel_axis=-1, data_range=255, win_size=window) for p, g in zip(pred, gt)]
    np.testing.assert_allclose(perceptual.ssim(pred, gt, window), expected, rtol=0, atol=1e-12)
    for p, g in zip(pred, gt):
        assert perceptual.psnr(p, g) == pytest.approx(peak_signal_noise_ratio(g, p, data_range=255), abs=1e-12)


def test_ssim_window_sums_are_exact_at_the_largest_values():
    white = np.full((1, 7, 7, 3), 255, np.uint8)
    sums = perceptual._window_sums(torch.from_numpy(white).permute(0, 3, 1, 2).float() ** 2, perceptual.SSIM_WINDOW)
    assert sums.shape == (1, 3, 1, 1) and bool((sums == 49 * 255 ** 2).all())
    assert perceptual.ssim(white, white)[0] == 1.0


@pytest.mark.parametrize("bad", [dict(window=9), dict(window=4), dict(size=6), dict(dtype=np.uint16),
                                 dict(other=(1, 16, 8, 3))])
def test_ssim_refuses_what_it_cannot_compute_exactly(bad):
    size = bad.pop("size", 16)
    views = np.zeros((1, size, size, 3), bad.pop("dtype", np.uint8))
    other = np.zeros(bad.pop("other"), np.uint8) if "other" in bad else views
    with pytest.raises(ValueError, match="SSIM"):
        perceptual.ssim(other, views, **bad)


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


@pytest.fixture()
def fresh_references() -> perceptual.ReferenceFeatures:
    """An empty store of reference features."""
    return perceptual.ReferenceFeatures()


@pytest.mark.parametrize("kind, net", [("stlpips", "alex"), ("lpips", "squeeze")])
def test_split_forward_equals_the_packages_forward(kind, net):
    """Features of each image apart, then the learned distance: the packages' own forward's value,
    bit for bit (LPIPS with a random, never downloaded backbone; squeeze has seven layers)."""
    if kind == "lpips":
        import lpips

        with warnings.catch_warnings():  # lpips passes torchvision's deprecated `pretrained`
            warnings.simplefilter("ignore", UserWarning)
            model = lpips.LPIPS(net=net, pnet_rand=True, verbose=False).eval()
    else:
        model = perceptual._build(kind, net, "cpu")
    pred, gt = to_tensor(images(4, count=1)), to_tensor(images(5, count=1))
    with torch.inference_mode():
        expected = model(pred, gt)
        split = perceptual._feature_distance(model, perceptual._features(model, pred), perceptual._features(model, gt))
    assert torch.equal(split, expected)


def test_reference_features_are_kept_when_a_later_run_scores_the_views_again(empty_hub, fresh_references,
                                                                             monkeypatch):
    """The first run (one metric) keeps nothing however often it scores a view set; the second
    keeps it, and every later one runs the network on its predictions only, with equal values."""
    def run() -> PerceptualMetric:
        return PerceptualMetric(net="alex", reference_mb=100, references=fresh_references)

    pred, gt, other = images(6, count=2), images(7, count=2), images(8, count=2)
    first_run = run()
    first = first_run.compare(pred, gt)
    assert first_run.compare(pred, gt) == first and fresh_references.kept_bytes == 0
    assert run().compare(pred, gt) == first and fresh_references.kept_bytes > 0
    calls = []
    original = perceptual._features
    monkeypatch.setattr(perceptual, "_features", lambda model, image: calls.append(1) or original(model, image))
    assert run().compare(pred, gt) == first
    assert len(calls) == 2, "a kept reference runs the network on the predictions only"
    calls.clear()
    run().compare(pred, other)
    assert len(calls) == 4, "another reference is computed, not confused with the kept one"


def test_reference_features_respect_the_budget(empty_hub, fresh_references, monkeypatch):
    """Nothing is kept with budget 0, or beyond the budget; nothing already kept is evicted; a
    metric with budget 0 does not use what another one kept."""
    def runs(budget_mb: float, pred: np.ndarray, gt: np.ndarray, count: int = 2) -> None:
        for _ in range(count):
            PerceptualMetric(net="alex", reference_mb=budget_mb, references=fresh_references).compare(pred, gt)

    gt = images(9, count=2)
    runs(0, images(10, count=2), gt, count=3)
    assert fresh_references.kept_bytes == 0
    runs(1e6, images(10, count=2), gt)
    size = fresh_references.kept_bytes
    key = ("stlpips", "alex", "cpu", perceptual.views_digest(gt))
    assert size > 0 and fresh_references.get(key) is not None
    runs(1.5 * size / 1e6, images(10, count=2), images(11, count=2))
    assert fresh_references.kept_bytes == size and fresh_references.get(key) is not None
    calls = []
    original = perceptual._features
    monkeypatch.setattr(perceptual, "_features", lambda model, image: calls.append(1) or original(model, image))
    runs(0, images(10, count=2), gt, count=1)
    assert len(calls) == 4


def test_the_scoring_stage_keeps_references_within_the_configured_budget(empty_hub):
    from pipeline.context import Context
    from stages.align_score import perceptual_metric
    from tests.conftest import compose_config

    cfg = compose_config(["debug=default", "perceptual_reference_mb=123"])
    ctx = Context(cfg)
    metric = perceptual_metric(ctx)
    assert metric.reference_mb == 123 and metric.references is perceptual._REFERENCES
    assert perceptual_metric(ctx.for_node(compose_config(["debug=default", "perceptual_reference_mb=123", "seed=1"]),
                                          None)) is metric, "one run's nodes (method and prior branch) are one run"
    assert perceptual_metric(Context(cfg)) is not metric, "another experiment is another run"


def test_reference_features_leave_memory_to_spare(empty_hub, fresh_references, monkeypatch):
    """Where the machine or ``ulimit -v`` has less than the headroom to spare, nothing is kept."""
    monkeypatch.setattr(perceptual, "memory_to_spare", lambda device: perceptual.MEMORY_HEADROOM)
    for _ in range(3):
        PerceptualMetric(net="alex", reference_mb=1e6, references=fresh_references).compare(images(12, count=2),
                                                                                            images(13, count=2))
    assert fresh_references.kept_bytes == 0


def test_memory_to_spare_reads_this_machine():
    spare = perceptual.memory_to_spare()
    assert 0 < spare and (spare == math.inf or spare < 1 << 50)


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="reads Linux' /proc")
def test_memory_to_spare_respects_the_address_space_limit(monkeypatch):
    import resource

    with open("/proc/self/statm") as statm:
        used = int(statm.read().split()[0]) * resource.getpagesize()
    monkeypatch.setattr(resource, "getrlimit", lambda which: (used + (100 << 20), resource.RLIM_INFINITY))
    assert perceptual.memory_to_spare() < 200 << 20


def test_memory_to_spare_on_a_gpu_counts_its_free_memory(monkeypatch):
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device: (5 << 20, 80 << 30))
    assert perceptual.memory_to_spare("cuda:0") == 5 << 20
