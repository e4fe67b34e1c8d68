"""Image metrics for novel views: LPIPS when its weights are present, ST-LPIPS, PSNR, SSIM.

``lpips`` loads its ImageNet backbone through torchvision, which downloads it on first
use; offline that fails. LPIPS is therefore built only when torchvision's weight file is
already in the torch hub cache, and never triggers a download. ST-LPIPS
(``stlpips-pytorch``, shift-tolerant LPIPS) ships all its weights in its wheel and always
works: it is a different metric, comparable between our own runs but not with published
LPIPS numbers. Networks are built once per process and reused; ST-LPIPS AlexNet's first
convolution and blur subsampling run as one stride-2 convolution (:mod:`stages.metrics.blur_fold`,
the same values to float rounding). The reference views' network features are kept for views
scored again in the same process (:class:`ReferenceFeatures`): a sweep's later rows compute only
their prediction's half of each distance, with the same values.
"""
from __future__ import annotations

import hashlib
import itertools
import math
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from stages.metrics.blur_fold import fold_blur_subsampling

PSNR_CAP_DB = 100.0
"""PSNR of identical images (infinite) is reported as this finite value."""

BACKBONE_WEIGHT_FILES = {"vgg": "vgg16-397923af.pth", "alex": "alexnet-owt-7be5be79.pth",
                         "squeeze": "squeezenet1_1-b8a52dc0.pth"}
"""The hub-cache file names of torchvision's ImageNet weights (``IMAGENET1K_V1``) by LPIPS backbone,
written out so that asking whether LPIPS can run never imports torchvision (about a second, which
a cached run should not pay); a test checks them against the pinned torchvision."""
STLPIPS_NETS = ("vgg", "alex")
"""The backbones ST-LPIPS ships weights for (the fallback when LPIPS's ImageNet weights are absent)."""
_NETWORKS: dict[tuple[str, str, str], torch.nn.Module] = {}
_STLPIPS_NOTE = ("reporting ST-LPIPS (shift-tolerant LPIPS, weights shipped in stlpips-pytorch), "
                 "a different metric comparable only between our own runs")


def backbone_weight_path(net: str) -> Path:
    """Where torchvision caches the ImageNet weights ``lpips`` needs for backbone ``net``."""
    if net not in BACKBONE_WEIGHT_FILES:
        raise ValueError(f"unknown LPIPS backbone {net!r}; expected one of {sorted(BACKBONE_WEIGHT_FILES)}")
    return Path(torch.hub.get_dir()) / "checkpoints" / BACKBONE_WEIGHT_FILES[net]


def lpips_unavailable_reason(net: str) -> str:
    """Why LPIPS with backbone ``net`` cannot run here ('' when its weights are in the hub cache)."""
    weights = backbone_weight_path(net)
    if weights.is_file():
        return ""
    return (f"LPIPS unavailable: torchvision's ImageNet {net} weights {weights.name} are not in the torch hub "
            f"cache {weights.parent}; put that file there (set $TORCH_HOME, file under $TORCH_HOME/hub/checkpoints/) "
            f"or construct lpips.LPIPS(net='{net}') once with network access")


def describe_perceptual(net: str, with_stlpips: bool = True) -> str:
    """Human-readable note on which perceptual metrics a PerceptualMetric(net, allow_fallback=
    with_stlpips) reports and why, without building its networks."""
    reason = lpips_unavailable_reason(net)
    if reason:
        return f"{reason}; {_STLPIPS_NOTE}"
    lpips_note = f"LPIPS ({net}, torchvision ImageNet weights from the hub cache)"
    return f"{lpips_note}; also {_STLPIPS_NOTE}" if with_stlpips else lpips_note


Features = list[torch.Tensor]
"""One image's unit-normalised activations, one tensor per layer the distance compares."""


class ReferenceFeatures:
    """The reference views' features of each network, kept across the runs of one process.

    A view set is kept when a later run scores it again (each run has its own PerceptualMetric:
    the scoring stage builds one per experiment); the first run only notes its digest. So a
    single run, whose method and prior branches score each object twice, keeps nothing, and a
    sweep's second row keeps what its later rows then find here, running the network on their
    prediction only. Keeping stops, without evicting, once ``budget_mb`` would be exceeded: a
    sweep visits its objects in the same order in every row, so the first objects keep
    hitting. About 86 MB per object (8 views of 256 x 256, ST-LPIPS AlexNet).
    """

    def __init__(self) -> None:
        self._first_run: dict[tuple, int] = {}
        self._kept: dict[tuple, list[Features]] = {}
        self.kept_bytes = 0

    def get(self, key: tuple) -> list[Features] | None:
        """The kept features of ``key``'s views, or None."""
        return self._kept.get(key)

    def wants(self, key: tuple, budget_mb: float, run: int) -> bool:
        """Whether features that ``run`` computes now for ``key`` should be offered (an earlier
        run scored the views too, and there is room left); notes the first run to see them."""
        first = self._first_run.setdefault(key, run)
        return first != run and key not in self._kept and self.kept_bytes < budget_mb * 1e6

    def keep(self, key: tuple, features: list[Features], budget_mb: float) -> None:
        """Keep ``features`` for ``key`` if they fit within ``budget_mb`` and leave the machine,
        the process's address-space limit and their device :data:`MEMORY_HEADROOM` to spare."""
        size = sum(t.numel() * t.element_size() for view in features for t in view)
        device = features[0][0].device
        if self.kept_bytes + size <= budget_mb * 1e6 and memory_to_spare(device) >= size + MEMORY_HEADROOM:
            self._kept[key] = features
            self.kept_bytes += size


_REFERENCES = ReferenceFeatures()
_RUNS = itertools.count()
MEMORY_HEADROOM = 1 << 30
"""Bytes that kept reference features always leave free, of the machine's available memory, of
the process's address-space limit (``ulimit -v``) and of a GPU's memory: a cache must never make
a run fail."""


def memory_to_spare(device: torch.device | str = "cpu") -> float:
    """Bytes this process could still allocate: the lesser of the machine's available memory
    and what ``ulimit -v`` leaves of the address space (Linux' /proc; unbounded elsewhere),
    and on a CUDA ``device`` also of that device's free memory."""
    import resource

    device = torch.device(device)
    spare = float(torch.cuda.mem_get_info(device)[0]) if device.type == "cuda" else math.inf
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    spare = min(spare, int(line.split()[1]) * 1024)
        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit != resource.RLIM_INFINITY:
            with open("/proc/self/statm") as statm:
                spare = min(spare, limit - int(statm.read().split()[0]) * resource.getpagesize())
    except OSError:
        pass
    return spare


def views_digest(images: np.ndarray) -> str:
    """A digest of a uint8 view stack's shape and pixels (what identifies a reference view set)."""
    return hashlib.blake2b(repr(images.shape).encode() + images.tobytes(), digest_size=16).hexdigest()


def _features(model: torch.nn.Module, image: torch.Tensor) -> Features:
    """The (ST-)LPIPS network's unit-normalised activations of one (1,3,H,W) image, as the
    packages' own forward computes them (their scaling layer of version 0.1 and their
    ``normalize_tensor``, the same function in both packages)."""
    from stlpips_pytorch.utils import normalize_tensor

    scaled = model.scaling_layer(image) if model.version == "0.1" else image
    return [normalize_tensor(out) for out in model.net.forward(scaled)]


def _nhwc(image: torch.Tensor) -> torch.Tensor:
    """One (3,H,W) image as a channels-last (1,3,H,W) batch."""
    return image[None].contiguous(memory_format=torch.channels_last)


def _feature_distance(model: torch.nn.Module, pred: Features, ref: Features) -> torch.Tensor:
    """The learned distance between two images' features: per layer, the linear layer on the
    squared difference averaged over space (the packages' ``spatial_average``), summed over
    layers, as their forward does."""
    from stlpips_pytorch.stlpips import spatial_average

    layers = [spatial_average(model.lins[k]((p - r) ** 2)) for k, (p, r) in enumerate(zip(pred, ref))]
    return sum(layers[1:], layers[0])


def _build(kind: str, net: str, device: str) -> torch.nn.Module:
    key = (kind, net, device)
    if key not in _NETWORKS:
        if kind == "lpips":
            import lpips

            with warnings.catch_warnings():  # lpips still passes torchvision's deprecated `pretrained`
                warnings.simplefilter("ignore", UserWarning)
                model = lpips.LPIPS(net=net, verbose=False)
        else:
            from stlpips_pytorch import stlpips

            model = stlpips.LPIPS(net=net, variant="shift_tolerant", verbose=False)
            fold_blur_subsampling(model.net)
        if not model.lpips or model.spatial:
            raise ValueError(f"{kind}: expected the learned, spatially averaged distance")
        _NETWORKS[key] = model.eval().requires_grad_(False).to(device, memory_format=torch.channels_last)
    return _NETWORKS[key]


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (V,H,W,3) images -> float32 (V,3,H,W) in [-1, 1], the input LPIPS expects."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


def _as_batch(images: np.ndarray | list[np.ndarray]) -> np.ndarray:
    batch = np.stack(list(images)) if isinstance(images, list) else np.asarray(images)
    if batch.ndim != 4 or batch.shape[-1] != 3 or batch.dtype != np.uint8:
        raise ValueError(f"expected uint8 images (V,H,W,3), got {batch.dtype} {batch.shape}")
    return batch


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR in dB of two uint8 images (scikit-image's ``peak_signal_noise_ratio`` with
    ``data_range=255``: the mean squared error in float64), capped at PSNR_CAP_DB (identical images)."""
    if np.array_equal(pred, gt):
        return PSNR_CAP_DB
    mse = float(np.mean((gt.astype(np.float64) - pred.astype(np.float64)) ** 2))
    return min(10 * math.log10(255.0 ** 2 / mse), PSNR_CAP_DB)


SSIM_WINDOW = 7
"""scikit-image's default SSIM window: a 7 x 7 uniform filter."""


def _window_sums(maps: torch.Tensor, window: int) -> torch.Tensor:
    """Sums of (N,C,H,W) non-negative integer-valued float32 maps over every ``window`` x ``window``
    window inside the image ((N,C,H-window+1,W-window+1)), as two depthwise convolutions with ones.
    Exact while every window sum stays below 2^24: the summands are non-negative integers, so every
    partial sum, in whatever order the convolution adds, is an integer below the total."""
    channels = maps.shape[1]
    rows = F.conv2d(maps, maps.new_ones(channels, 1, window, 1), groups=channels)
    return F.conv2d(rows, maps.new_ones(channels, 1, 1, window), groups=channels)


def ssim(pred: np.ndarray, gt: np.ndarray, window: int = SSIM_WINDOW) -> np.ndarray:
    """Per-view SSIM of uint8 (V,H,W,3) views: scikit-image's ``structural_similarity(gt, pred,
    channel_axis=-1, data_range=255)`` (uniform ``window``, sample covariance, K1 = 0.01, K2 =
    0.03, the window's radius cropped at the borders, the channels' mean), for all views at once,
    2-3x faster. The window sums are exact integers, so the means' and covariances'
    numerators are too (in float64); scikit-image's running float means agree to float rounding
    (to 1e-14 on the bench's novel views). Windows past 7 x 7 would exceed float32's exact integers
    (49 x 255^2 < 2^24) and are refused."""
    if window % 2 != 1 or not 1 < window <= SSIM_WINDOW:
        raise ValueError(f"the SSIM window must be odd, in 3..{SSIM_WINDOW}, got {window}")
    if pred.shape != gt.shape or gt.ndim != 4 or pred.dtype != np.uint8 or gt.dtype != np.uint8:
        raise ValueError(f"SSIM compares uint8 views (V,H,W,C) of one shape, got {pred.dtype} {pred.shape} "
                         f"and {gt.dtype} {gt.shape}")
    if min(gt.shape[1:3]) < window:
        raise ValueError(f"SSIM needs views of at least {window} x {window} pixels, got {gt.shape[1:3]}")
    x, y = (torch.from_numpy(np.ascontiguousarray(v)).permute(0, 3, 1, 2).float() for v in (gt, pred))
    sums = _window_sums(torch.cat([x, y, x * x, y * y, x * y], 1), window).double()
    sx, sy, sxx, syy, sxy = sums.unflatten(1, (5, -1)).unbind(1)
    n = window * window
    pairs = n * (n - 1)  # sample covariance: n / (n - 1) times the window's mean-centred products
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    sx_sy, sx_sx, sy_sy = sx * sy, sx * sx, sy * sy
    numerator = (sx_sy * (2 / n ** 2) + c1).mul_((n * sxy - sx_sy).mul_(2 / pairs).add_(c2))
    variances = (n * (sxx + syy) - sx_sx - sy_sy).mul_(1 / pairs).add_(c2)
    denominator = (sx_sx + sy_sy).mul_(1 / n ** 2).add_(c1).mul_(variances)
    return numerator.div_(denominator).mean(dim=(2, 3)).mean(dim=1).numpy()


class PerceptualMetric:
    """LPIPS / ST-LPIPS / PSNR / SSIM between rendered and reference views of one object.

    ``net`` picks the backbone of LPIPS and, unless ``fallback_net`` is given, of ST-LPIPS (vgg
    as in the paper; alex is about 3x faster on CPU; squeeze only for LPIPS, as ST-LPIPS ships
    no squeeze weights). LPIPS is used only if torchvision's weight file is in the hub cache
    (``lpips_available``, ``lpips_reason`` tells why not and how to enable it). With
    ``allow_fallback`` ST-LPIPS is always computed too; without it, missing LPIPS weights
    raise RuntimeError. ``device`` defaults to CUDA when available. ``reference_mb``: memory that
    reference features may be kept in (:class:`ReferenceFeatures`; 0 neither keeps nor uses
    any), in ``references`` (the process-wide store unless given); each metric counts as one run.
    """

    def __init__(self, net: str = "vgg", allow_fallback: bool = True, device: str | None = None,
                 fallback_net: str | None = None, reference_mb: float = 0.0,
                 references: ReferenceFeatures | None = None) -> None:
        self.reference_mb = reference_mb
        self.references = _REFERENCES if references is None else references
        self._run = next(_RUNS)
        self.fallback_net = fallback_net or net
        if allow_fallback and self.fallback_net not in STLPIPS_NETS:
            raise ValueError(f"ST-LPIPS has weights only for {STLPIPS_NETS}, not {self.fallback_net!r}; use allow_fallback=False")
        self.net = net
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.lpips_reason = lpips_unavailable_reason(net)
        self.lpips_available = not self.lpips_reason
        if not (self.lpips_available or allow_fallback):
            raise RuntimeError(self.lpips_reason)
        self._lpips = _build("lpips", net, self.device) if self.lpips_available else None
        self._stlpips = _build("stlpips", self.fallback_net, self.device) if allow_fallback else None

    def describe(self) -> str:
        """Human-readable note on which perceptual metrics are reported and why."""
        return describe_perceptual(self.net, self._stlpips is not None)

    def _kept_reference(self, kind: str, model: torch.nn.Module, gt: torch.Tensor, digest: str | None
                        ) -> list[Features] | None:
        """The reference views' features from :class:`ReferenceFeatures` (``digest`` names them),
        computed here and offered to the store when a later run scores them; None otherwise, and
        always with no budget (``digest`` None: the store is neither read nor told of the views)."""
        if digest is None:
            return None
        key = (kind, self.fallback_net if kind == "stlpips" else self.net, self.device, digest)
        refs = self.references.get(key)
        if refs is None and self.references.wants(key, self.reference_mb, self._run):
            refs = [_features(model, _nhwc(g)) for g in gt]
            self.references.keep(key, refs, self.reference_mb)
        return refs

    @torch.inference_mode()
    def _distance(self, kind: str, model: torch.nn.Module, pred: torch.Tensor, gt: torch.Tensor,
                  digest: str | None) -> float:
        """Mean over views of the network's per-view distance, one view at a time: the first
        layer's full-resolution activations of a whole batch were the scoring stage's memory
        peak (8 views of 256 x 256: 390 MB more), and one view at a time is no slower.
        Networks and images are channels-last, the layout oneDNN's CPU convolutions run fastest
        in (ST-LPIPS on 8 pairs: 0.71 s against 1.21 s, values equal to 1e-6). The reference's
        features come from :meth:`_kept_reference` when kept."""
        refs = self._kept_reference(kind, model, gt, digest)
        distances = [_feature_distance(model, _features(model, _nhwc(p)),
                                       refs[i] if refs is not None else _features(model, _nhwc(g)))
                     for i, (p, g) in enumerate(zip(pred, gt))]
        return float(torch.cat([d.reshape(-1) for d in distances]).mean())

    def compare(self, pred_images: np.ndarray | list[np.ndarray], gt_images: np.ndarray | list[np.ndarray]) -> dict:
        """Mean over views of each metric (the networks see one view pair at a time).

        Images are uint8 (H,W,3) on a white background, pred and gt in the same order.
        Keys: lpips (only when available), stlpips_<net> (with fallback), psnr, ssim.
        """
        pred, gt = _as_batch(pred_images), _as_batch(gt_images)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction and ground-truth views differ in shape: {pred.shape} vs {gt.shape}")
        pred_t, gt_t = to_tensor(pred).to(self.device), to_tensor(gt).to(self.device)
        digest = views_digest(gt) if self.reference_mb > 0 else None
        metrics = {}
        if self._lpips is not None:
            metrics["lpips"] = self._distance("lpips", self._lpips, pred_t, gt_t, digest)
        if self._stlpips is not None:
            metrics[f"stlpips_{self.fallback_net}"] = self._distance("stlpips", self._stlpips, pred_t, gt_t, digest)
        metrics["psnr"] = float(np.mean([psnr(p, g) for p, g in zip(pred, gt)]))
        metrics["ssim"] = float(np.mean(ssim(pred, gt)))
        return metrics
