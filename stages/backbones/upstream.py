"""What the SAM 3D and TRELLIS adapters share: importing only the upstream geometry stage,
checking checkpoint folders before any work, recording cross-attention maps, the CFG-batched
velocity in the project's convention, and the tiny random instances the tests build.

The upstream packages are imported only when one of these backbones is selected (never at
import time of this module), so the project runs without them.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import os
import sys
from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, ClassVar, Iterable, Sequence

import torch
from torch import nn

from stages.backbones.base import (Backbone, BackboneSpec, Latent, autocast_context, cfg_active, cfg_combine,
                                   check_dtype, grid_to_tokens, tokens_to_grid)

if TYPE_CHECKING:
    import contextlib

GPU_DOC = "docs/gpu.md"
# The tiny DINOv2 stand-in of the test instances, loaded through torch.hub like the real one.
TINY_HUB = Path(__file__).resolve().parent / "sam3d" / "tiny_hub"
# Attention maps are computed in chunks of query tokens holding at most this many probabilities.
ATTENTION_CHUNK_ELEMENTS = 2 ** 26
FINGERPRINT_SAMPLE_BYTES = 1 << 20


class UpstreamMissing(ImportError, RuntimeError):
    """An upstream package (or one of its dependencies) is not importable (a RuntimeError too,
    so the pipeline's entry point reports it as an error line)."""


def import_upstream(package: str, modules: Sequence[str], skip_init: Sequence[str] = ()) -> list[ModuleType]:
    """Import the upstream ``modules``; the packages in ``skip_init`` are registered without
    running their ``__init__`` (those pull in stage-2 code: sparse convolutions, renderers,
    background removal, which the geometry stage never uses).

    Both code bases pick their attention kernel from ``ATTN_BACKEND`` at import: unless the
    user set it, PyTorch's scaled_dot_product_attention is used (differentiable, no extra package).
    """
    if importlib.util.find_spec(package) is None:
        raise UpstreamMissing(f"the upstream package `{package}` is not importable; install it as {GPU_DOC} says")
    os.environ.setdefault("ATTN_BACKEND", "sdpa")
    try:
        for name in skip_init:
            _register_without_init(name)
        return [importlib.import_module(name) for name in modules]
    except ImportError as exc:
        raise UpstreamMissing(f"importing `{package}` failed: {exc} (see {GPU_DOC} for its dependencies)") from exc


def _register_without_init(name: str) -> None:
    if name in sys.modules:
        return
    spec = importlib.util.find_spec(name)
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError(f"`{name}` is not an importable package")
    sys.modules[name] = importlib.util.module_from_spec(spec)


def check_targets(node: Any, allowed: tuple[str, ...], source: str) -> None:
    """Refuse a config (read from a checkpoint folder) whose ``_target_`` leaves ``allowed``
    (instantiating it would run arbitrary code)."""
    if isinstance(node, dict):
        target = node.get("_target_")
        if target is not None and not str(target).startswith(allowed):
            raise ValueError(f"{source}: _target_ {target!r} is not under {allowed}; refusing to instantiate it")
        for value in node.values():
            check_targets(value, allowed, source)
    elif isinstance(node, list):
        for value in node:
            check_targets(value, allowed, source)


def rerandomise_zero_layers(model: nn.Module) -> list[str]:
    """Give every all-zero Linear / Conv3d layer PyTorch's default random init and return their
    names. Upstream zero-initialises adaLN, time-step-size, output and residual layers, so a
    fresh instance has no time dependence and no gradients: tiny test instances only."""
    names = []
    for name, module in model.named_modules():
        if isinstance(module, (nn.Linear, nn.Conv3d)) and not module.weight.detach().any():
            module.reset_parameters()
            names.append(name)
    return names


def files_fingerprint(folder: Path, names: Iterable[str]) -> str:
    """sha256 over each file's name, size and first and last MiB (checkpoints are several GB:
    hashing them whole before every run would take minutes)."""
    digest = hashlib.sha256()
    for name in names:
        path = folder / name
        size = path.stat().st_size
        digest.update(f"{name}:{size}".encode())
        with path.open("rb") as f:
            digest.update(f.read(FINGERPRINT_SAMPLE_BYTES))
            f.seek(max(0, size - FINGERPRINT_SAMPLE_BYTES))
            digest.update(f.read(FINGERPRINT_SAMPLE_BYTES))
    return digest.hexdigest()


def single_time(t: torch.Tensor) -> float:
    """The one time of a velocity call (both upstream models take one time per batch here)."""
    if t.numel() != 1:
        raise ValueError(f"expected one time per velocity call, got t of shape {tuple(t.shape)}")
    return float(t.reshape(()))


def head_probabilities(module: nn.Module, x: torch.Tensor, context: torch.Tensor,
                       rows: slice = slice(None)) -> torch.Tensor:
    """Per-head cross-attention probabilities (B, H, rows, T) of an upstream cross-attention
    layer (``to_q`` / ``to_kv`` projections, optional q / k RMS norms), recomputed from its
    inputs for the query tokens ``rows`` (its attention kernel returns no weights)."""
    B, heads = x.shape[0], module.num_heads
    q = module.to_q(x[:, rows]).reshape(B, -1, heads, module.channels // heads)
    k = module.to_kv(context).reshape(B, context.shape[1], 2, heads, -1)[:, :, 0]
    if module.qk_rms_norm:
        q, k = module.q_rms_norm(q), module.k_rms_norm(k)
    logits = torch.einsum("bqhd,bkhd->bhqk", q.float(), k.float()) / math.sqrt(q.shape[-1])
    return logits.softmax(dim=-1)


class CrossAttentionRecorder:
    """Context manager: while active, a forward hook on each cross-attention layer records its
    head-averaged attention of the first ``batch`` elements over the key tokens ``keys``
    (each (batch, N, len(keys))), computed in chunks of query tokens so full size fits."""

    def __init__(self, layers: Sequence[nn.Module], keys: slice, batch: int, enabled: bool = True):
        self.layers, self.keys, self.batch, self.enabled = layers, keys, batch, enabled
        self.maps: list[torch.Tensor] = []
        self._handles: list = []

    def __enter__(self) -> "CrossAttentionRecorder":
        if self.enabled:
            self.maps = [torch.empty(0)] * len(self.layers)
            self._handles = [layer.register_forward_hook(self._hook(i)) for i, layer in enumerate(self.layers)]
        return self

    def __exit__(self, *exc) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def _hook(self, index: int):
        def record(module: nn.Module, args: tuple, output: torch.Tensor) -> None:
            with torch.no_grad():
                self.maps[index] = self._averaged(module, args[0][:self.batch], args[1][:self.batch])
        return record

    def _averaged(self, module: nn.Module, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        per_row = x.shape[0] * module.num_heads * context.shape[1]
        chunk = max(1, ATTENTION_CHUNK_ELEMENTS // per_row)
        parts = [head_probabilities(module, x, context, slice(s, s + chunk)).mean(dim=1)[..., self.keys]
                 for s in range(0, x.shape[1], chunk)]
        return torch.cat(parts, dim=1)


@dataclass
class TokenCondition:
    """Conditioning of a batch of views for an upstream flow model.

    Fields:
        tokens: (B, T, C) the cross-attention context of the flow model.
        image_tokens: which of the T tokens are the conditioning image's patch tokens (the
            keys attention maps are read over).
    """

    tokens: torch.Tensor
    image_tokens: slice


class UpstreamBackbone(Backbone):
    """The parts of an upstream adapter in the project's convention: CFG batched as one pass of
    2B ((1 + s) v_c - s v_u with zero conditioning tokens as the unconditional input, active
    inside the interval in our time units), precision by autocast, attention recording.

    Subclasses give the model's shape velocity in our convention, the decoder and the encoder.
    """

    def __init__(self, latent_resolution: int, latent_channels: int, grid_resolution: int, device: str,
                 dtype: torch.dtype, cross_attention: Sequence[nn.Module]):
        self.latent_resolution, self.latent_channels = latent_resolution, latent_channels
        self.grid_resolution, self.device, self.dtype = grid_resolution, torch.device(device), dtype
        self.cross_attention = list(cross_attention)

    @property
    def num_layers(self) -> int:
        """Cross-attention layers (one per transformer block)."""
        return len(self.cross_attention)

    def autocast(self) -> contextlib.nullcontext[None] | torch.autocast:
        """The configured precision (float32: autocast off)."""
        return autocast_context(self.device, self.dtype)

    @abstractmethod
    def shape_velocity(self, shape: torch.Tensor, t: float, tokens: torch.Tensor) -> torch.Tensor:
        """The model's velocity of shape tokens (B, L^3, C) at our time t, in our convention."""

    @abstractmethod
    def decode_grid(self, grid: torch.Tensor) -> torch.Tensor:
        """Latent grid (B, C, L, L, L) -> logits (B, 1, R, R, R)."""

    @abstractmethod
    def encode_grid(self, occupancy: torch.Tensor) -> torch.Tensor:
        """Occupancy (B, 1, R, R, R) -> posterior-mean latent grid (B, C, L, L, L)."""

    def velocity(self, x: Latent, t: torch.Tensor, cond: TokenCondition, cfg_strength: float = 0.0,
                 cfg_interval: tuple[float, float] = (0.0, 1.0), return_attention: bool = False
                 ) -> Latent | tuple[Latent, list[torch.Tensor]]:
        """Shape velocity (CFG applied when active at t), differentiable in x["shape"]; with
        return_attention also every layer's attention over the image patch tokens."""
        shape = x["shape"]
        B, s = shape.shape[0], single_time(t)
        use_cfg = cfg_strength != 0 and cfg_active(s, cfg_interval)
        tokens = torch.cat([cond.tokens, torch.zeros_like(cond.tokens)]) if use_cfg else cond.tokens
        latent = torch.cat([shape, shape]) if use_cfg else shape
        with self.autocast(), CrossAttentionRecorder(self.cross_attention, cond.image_tokens, B,
                                                     return_attention) as recorder:
            v = self.shape_velocity(latent, s, tokens).float()
        if use_cfg:
            v = cfg_combine(v[:B], v[B:], cfg_strength)
        return ({"shape": v}, recorder.maps) if return_attention else {"shape": v}

    def decode_logits(self, shape: torch.Tensor) -> torch.Tensor:
        """Shape tokens (B, L^3, C) -> occupancy logits (B, R, R, R), dims (x, y, z)."""
        with self.autocast():
            logits = self.decode_grid(tokens_to_grid(shape, self.latent_resolution))
        return logits.float()[:, 0]

    def encode_occupancy(self, grid: torch.Tensor) -> torch.Tensor:
        """Occupancy (B, R, R, R) -> posterior-mean shape tokens (B, L^3, C)."""
        with torch.no_grad(), self.autocast():
            mean = self.encode_grid(grid.to(self.device).float()[:, None])
        return grid_to_tokens(mean.float())

    def stack_conditions(self, conds: list[TokenCondition]) -> TokenCondition:
        """Per-view conditionings of B objects -> one batch of B * V, object-major."""
        return TokenCondition(torch.stack([c.tokens for c in conds], dim=1).flatten(0, 1), conds[0].image_tokens)


@dataclass
class UpstreamSpec(BackboneSpec):
    """A backbone provided by an upstream package (docs/gpu.md says how to install it).

    Fields: those of :class:`BackboneSpec` (``weights``: the checkpoint folder, as the upstream
    project documents it), plus
        dtype: compute precision: float32, float16 or bfloat16 (autocast; float16 needs CUDA).
        tiny_test_model: build a tiny instance of the upstream classes with random weights
            instead of loading a checkpoint (tests only; never a result).
    """

    device: str = "cuda"
    grid_resolution: int = 64
    attention_layer: int = 9
    dtype: str = "float16"
    tiny_test_model: bool = False

    required_files: ClassVar[tuple[str, ...]] = ()
    folder_doc: ClassVar[str] = ""
    tiny_grid: ClassVar[int] = 32
    tiny_layers: ClassVar[int] = 2

    def check(self) -> None:
        """Device, precision, checkpoint folder and upstream package, each failing with the key or file."""
        super().check()
        check_dtype(self.dtype, self.device)
        if self.tiny_test_model:
            self._check_tiny()
        else:
            self._check_folder()
        self.import_modules()

    def _check_tiny(self) -> None:
        if self.grid_resolution != self.tiny_grid:
            raise ValueError(f"backbone.grid_resolution={self.grid_resolution} but the tiny test model "
                             f"decodes to {self.tiny_grid}^3")
        if not 0 <= self.attention_layer < self.tiny_layers:
            raise ValueError(f"backbone.attention_layer={self.attention_layer}: the tiny test model has "
                             f"{self.tiny_layers} layers")

    @property
    def folder(self) -> Path:
        """The checkpoint folder (``backbone.weights``)."""
        if self.weights is None:
            raise ValueError(f"backbone.weights is not set: give the {self.name} checkpoint folder ({self.folder_doc})")
        return Path(self.weights).expanduser()

    def _check_folder(self) -> None:
        folder = self.folder
        if not folder.is_dir():
            raise FileNotFoundError(f"backbone.weights={self.weights}: no such folder ({self.folder_doc})")
        other = self.other_backbone(folder)
        if other:
            raise ValueError(f"backbone.weights={self.weights} holds a {other} checkpoint folder, not {self.name}'s: "
                             f"use backbone={other}, or give the {self.name} folder ({self.folder_doc})")
        missing = [name for name in self.required_files if not (folder / name).is_file()]
        if missing:
            raise FileNotFoundError(f"backbone.weights={self.weights} is incomplete: missing "
                                    f"{', '.join(missing)} ({self.folder_doc})")

    @abstractmethod
    def other_backbone(self, folder: Path) -> str | None:
        """The other backbone's name when ``folder`` is its checkpoint folder."""

    @abstractmethod
    def import_modules(self) -> list[ModuleType]:
        """Import the upstream modules the adapter uses (UpstreamMissing when absent)."""

    def weights_fingerprint(self) -> str:
        """The tiny test model's name or a digest of the checkpoint files (names, sizes, ends),
        with the precision (it changes the samples)."""
        weights = "tiny-test-model" if self.tiny_test_model else files_fingerprint(self.folder, self.required_files)
        return f"{self.name}:{weights}:{self.dtype}"

    def checked(self, backbone: UpstreamBackbone) -> UpstreamBackbone:
        """The loaded backbone, refusing a grid resolution or an attention layer it does not have."""
        if backbone.grid_resolution != self.grid_resolution:
            raise ValueError(f"backbone.grid_resolution={self.grid_resolution} but the {self.name} decoder outputs "
                             f"{backbone.grid_resolution}^3")
        if not 0 <= self.attention_layer < backbone.num_layers:
            raise ValueError(f"backbone.attention_layer={self.attention_layer}: the model has {backbone.num_layers} "
                             "cross-attention layers")
        return backbone
