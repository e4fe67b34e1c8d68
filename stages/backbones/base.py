"""The backbone interface guidance needs, in the project's single convention.

Time t in [0, 1], t = 0 noise, t = 1 data; linear path x_t = (1 - t) x0 + t x1; the
clean estimate is x1_hat = x_t + (1 - t) v. Latents are dicts keyed by modality; the shape
modality ``"shape"`` holds tokens (B, L^3, C) with token index x * L^2 + y * L + z.
Adapters (SAM 3D, TRELLIS) convert their own conventions to these at this boundary only.
"""
from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch

Latent = dict[str, torch.Tensor]


@dataclass
class ViewBatch:
    """Conditioning views, one per batch element, in the canonical frame.

    rgb (B,3,H,W) in [0,1]; mask (B,1,H,W) in {0,1}; pointmap (B,3,H,W) canonical XYZ with
    NaN where missing (all NaN = no pointmap); K (B,3,3) for this image size;
    world_to_cam (B,4,4) OpenCV convention.
    """

    rgb: torch.Tensor
    mask: torch.Tensor
    pointmap: torch.Tensor
    K: torch.Tensor
    world_to_cam: torch.Tensor

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def index(self, idx: torch.Tensor | slice | list[int]) -> "ViewBatch":
        """Sub-batch (used by CFG batching and multi-view fusion)."""
        return ViewBatch(self.rgb[idx], self.mask[idx], self.pointmap[idx], self.K[idx], self.world_to_cam[idx])

    def without_pointmap(self) -> "ViewBatch":
        """The same views with the pointmap removed (the default prior path)."""
        return ViewBatch(self.rgb, self.mask, torch.full_like(self.pointmap, float("nan")), self.K, self.world_to_cam)


def time_grid(steps: int, rescale_t: float = 3.0) -> torch.Tensor:
    """SAM 3D's warped time grid: linspace(0, 1, steps + 1) mapped by s / (1 + (r - 1)(1 - s)).

    With r > 1 the grid is finer near t = 0 (noise) and coarser near t = 1 (data).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if rescale_t <= 0:
        raise ValueError(f"rescale_t must be > 0, got {rescale_t}")
    s = torch.linspace(0.0, 1.0, steps + 1, dtype=torch.float64)
    return (s / (1.0 + (rescale_t - 1.0) * (1.0 - s))).float()


def cfg_combine(v_cond: torch.Tensor, v_uncond: torch.Tensor, strength: float) -> torch.Tensor:
    """Classifier-free guidance as SAM 3D applies it: (1 + s) v_cond - s v_uncond."""
    return (1.0 + strength) * v_cond - strength * v_uncond


def cfg_active(t: float, interval: tuple[float, float]) -> bool:
    """Whether CFG applies at time t (interval in our time units, inclusive)."""
    return interval[0] <= t <= interval[1]


def tokens_to_grid(tokens: torch.Tensor, L: int) -> torch.Tensor:
    """(B, L^3, C) tokens in x*L^2 + y*L + z order -> (B, C, L, L, L) with dims (x, y, z)."""
    B, N, C = tokens.shape
    if N != L ** 3:
        raise ValueError(f"expected {L ** 3} tokens, got {N}")
    return tokens.transpose(1, 2).reshape(B, C, L, L, L)


def grid_to_tokens(grid: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`tokens_to_grid`."""
    B, C = grid.shape[:2]
    return grid.reshape(B, C, -1).transpose(1, 2)


class Backbone(ABC):
    """What samplers, guidance and baselines need from an image-to-3D flow model."""

    name: str
    latent_resolution: int
    latent_channels: int
    grid_resolution: int
    device: torch.device = torch.device("cpu")

    @abstractmethod
    def condition(self, views: ViewBatch) -> Any:
        """Encode conditioning views once per sample (reused every step)."""

    @abstractmethod
    def velocity(self, x: Latent, t: torch.Tensor, cond: Any, cfg_strength: float = 0.0,
                 cfg_interval: tuple[float, float] = (0.0, 1.0), return_attention: bool = False
                 ) -> Latent | tuple[Latent, list[torch.Tensor]]:
        """Velocity (CFG applied when active at t), differentiable in x["shape"].

        With return_attention, also the per-layer cross-attention over image tokens,
        each (B, N_latent_tokens, N_image_tokens), averaged over heads.
        """

    @abstractmethod
    def decode_logits(self, shape: torch.Tensor) -> torch.Tensor:
        """Shape tokens (B, L^3, C) -> occupancy logits (B, R, R, R) in the canonical frame."""

    @abstractmethod
    def encode_occupancy(self, grid: torch.Tensor) -> torch.Tensor:
        """Occupancy (B, R, R, R) -> shape tokens (posterior mean), for latent initialisation."""

    @abstractmethod
    def stack_conditions(self, conds: list[Any]) -> Any:
        """Per-view conditionings of B objects -> one batch of B * V, object-major."""

    def token_attention(self, attention: torch.Tensor) -> torch.Tensor:
        """Map one layer's attention (B, N_model_tokens, P) to latent tokens (B, L^3, P)."""
        return attention

    def noise(self, batch: int, generator: torch.Generator) -> Latent:
        """Initial noise of the latent dict (drawn on CPU so seeds match across devices)."""
        shape = torch.randn(batch, self.latent_resolution ** 3, self.latent_channels, generator=generator)
        return {"shape": shape.to(self.device)}


DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
"""Compute precisions a backbone may run at (``backbone.dtype``; anything but float32 is autocast)."""


def bf16_supported(device: str) -> bool:
    """Whether ``device`` computes bfloat16 natively (CPU: AVX512-BF16 or AMX tiles; CUDA: the
    GPU says), so that bfloat16 is never emulated, slowly, on a machine without it."""
    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def autocast_context(device: torch.device, dtype: torch.dtype) -> contextlib.nullcontext[None] | torch.autocast:
    """Autocast to ``dtype`` on ``device``; float32 enters no context at all."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def check_dtype(dtype: str, device: str) -> None:
    """Raise a clear error naming ``backbone.dtype`` when it is unknown or this device lacks it."""
    if dtype not in DTYPES:
        raise ValueError(f"backbone.dtype={dtype!r}: must be one of {tuple(DTYPES)}")
    if dtype == "float16" and not device.startswith("cuda"):
        raise ValueError(f"backbone.dtype=float16 needs a CUDA device (backbone.device={device!r}): "
                         "use backbone.dtype=float32 or bfloat16 on the CPU")
    if dtype == "bfloat16" and not bf16_supported(device):
        raise ValueError(f"backbone.dtype=bfloat16 but {device} has no native bfloat16 (CPU: AVX512-BF16 or AMX): "
                         "use backbone.dtype=float32")


@dataclass
class BackboneSpec(ABC):
    """How to build a backbone: instantiated by Hydra from ``conf/backbone/<name>.yaml``
    (``_target_``) without loading anything, so a fully cached run never loads a model.

    Fields:
        name: the backbone's name in tables and run names.
        weights: its checkpoint (a file or a folder; None: the backbone's default).
        device: torch device it runs on.
        batch_size: objects sampled together (never changes a result).
        energy_chunk: objects per decoder and energy pass of a guided step, each pass's
            forward and backward together (0: the whole batch; equal to float rounding).
        energy_kernel: ``auto``, ``compiled`` or ``torch``: whether a guided step's energy runs
            the compiled kernel of stages.guidance.lattice_kernel (equal to float rounding).
        grid_resolution: side of the occupancy grid its decoder outputs.
        attention_layer: cross-attention layer MV-SAM3D's entropy weights read.
        fingerprint: what cache keys read for the weights (filled in before any work from
            ``weights_fingerprint``; never set it by hand).
    """

    name: str
    weights: str | None = None
    device: str = "cpu"
    batch_size: int = 1
    energy_chunk: int = 0
    energy_kernel: str = "auto"
    grid_resolution: int = 32
    attention_layer: int = 0
    fingerprint: str | None = None

    @abstractmethod
    def weights_fingerprint(self) -> str:
        """Identifies the weights' content (so retrained weights never reuse old samples)."""

    @abstractmethod
    def load(self) -> Backbone:
        """The loaded backbone, on ``device``."""

    def check_view_size(self, size: int) -> None:
        """Raise ValueError, naming ``render.size``, unless rendered views of ``size`` x ``size``
        pixels can condition this backbone. Any size can by default (the GPU backbones crop and
        resize their views)."""

    def check(self) -> None:
        """Raise a clear error naming the key or file when this machine cannot run the backbone."""
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"backbone.device={self.device!r} but torch sees no CUDA device on this machine "
                             "(use backbone.device=cpu)")
