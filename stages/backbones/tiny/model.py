"""The embedded backbone's networks: a sparse-structure VAE and a small camera-aware DiT.

Structure follows SAM 3D's geometry stage at small scale: occupancy 32^3 <-> latent
8^3 x 8 (tokens in x*L^2 + y*L + z order), and a flow transformer over the latent with adaLN
time modulation and cross-attention to image tokens. Each transformer token also receives
the image features found where its region projects into the conditioning view, so the
conditioning is camera-aware (the view's pose is part of the conditioning).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, asdict, field
from typing import TYPE_CHECKING, Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from stages.backbones.base import grid_to_tokens, tokens_to_grid

if TYPE_CHECKING:
    from collections.abc import Hashable

    from torch.autograd.function import FunctionCtx


@dataclass
class TinyConfig:
    """Sizes of the embedded backbone (stored with the weights)."""

    grid: int = 32
    latent: int = 8
    channels: int = 8
    patch: int = 2
    width: int = 128
    depth: int = 6
    heads: int = 4
    image: int = 64
    feat: int = 48
    sub: int = 4
    decoder_width: int = 32
    decoder_blocks: int = 2
    decoder_tail: int = 32
    decoder_tail_layers: int = 0

    def __post_init__(self) -> None:
        """Refuse sizes the architecture cannot build, naming the field (``model.<field>`` in
        `python -m pipeline.train`), before any data is rendered."""
        for name, value in asdict(self).items():
            if not isinstance(value, int) or isinstance(value, bool) or value < (0 if name == "decoder_tail_layers" else 1):
                raise ValueError(f"model.{name}={value!r}: must be a positive integer")
        rules = (("grid", self.grid == 4 * self.latent, f"must be 4 x model.latent={self.latent} (the VAE's stride)"),
                 ("latent", self.latent % self.patch == 0, f"must be a multiple of model.patch={self.patch}"),
                 ("width", self.width % self.heads == 0, f"must be a multiple of model.heads={self.heads}"),
                 ("image", self.image % 8 == 0, "must be a multiple of 8 (the image encoder's stride)"),
                 ("feat", self.feat % 8 == 0, "must be a multiple of 8 (GroupNorm's 8 groups)"),
                 ("decoder_width", self.decoder_width % 8 == 0, "must be a multiple of 8 (GroupNorm's 8 groups)"),
                 ("decoder_tail", self.decoder_tail % 8 == 0, "must be a multiple of 8 (GroupNorm's 8 groups)"))
        for name, ok, expectation in rules:
            if not ok:
                raise ValueError(f"model.{name}={getattr(self, name)}: {expectation}")

    def to_dict(self) -> dict:
        """Plain dict for provenance JSON."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "TinyConfig":
        """Sizes read from a weights file; files written before the decoder sizes were recorded
        hold the original, heavier decoder (LEGACY_DECODER), so they still load unchanged."""
        return cls(**(LEGACY_DECODER | values))


# The decoder of weights files that predate the decoder_* sizes (64-channel trunk, two 48-channel tail layers).
LEGACY_DECODER = {"decoder_width": 64, "decoder_blocks": 2, "decoder_tail": 48, "decoder_tail_layers": 1}
DECODER_FIELDS = tuple(LEGACY_DECODER)


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(8, c)


class ResBlock3d(nn.Module):
    """Two 3x3x3 convolutions with a residual connection."""

    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(_gn(c), nn.SiLU(), Conv3d(c, c, 3, padding=1),
                                  _gn(c), nn.SiLU(), Conv3d(c, c, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The input plus its two convolutions: a residual correction, which keeps deep stacks trainable."""
        return x + self.body(x)


def _decoder(cfg: TinyConfig) -> nn.Sequential:
    """Latent grid -> 2^3 sub-voxel logits per latent-grid-doubled cell: a 3x3x3 trunk at the
    latent resolution, a stride-2 transposed convolution, then 1x1 layers (cost scales with
    decoder_width^2 in the trunk and decoder_tail at twice the latent resolution)."""
    w, tail = cfg.decoder_width, cfg.decoder_tail
    layers: list[nn.Module] = [Conv3d(cfg.channels, w, 3, padding=1)]
    layers += [ResBlock3d(w) for _ in range(cfg.decoder_blocks)]
    layers += [nn.ConvTranspose3d(w, tail, 2, stride=2), _gn(tail), nn.SiLU()]
    for _ in range(cfg.decoder_tail_layers):
        layers += [Conv3d(tail, tail, 1), _gn(tail), nn.SiLU()]
    return nn.Sequential(*layers, Conv3d(tail, 8, 1))


class VAE(nn.Module):
    """Occupancy (B,R,R,R) <-> latent tokens (B, L^3, C); the decoder is kept light
    because guidance runs it forward and backward at every sampling step."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.channels
        self.encoder = nn.Sequential(
            Conv3d(1, 16, 3, padding=1), nn.SiLU(),
            Conv3d(16, 32, 4, stride=2, padding=1), ResBlock3d(32),
            Conv3d(32, 64, 4, stride=2, padding=1), ResBlock3d(64),
            _gn(64), nn.SiLU(), Conv3d(64, 2 * C, 1))
        self.decoder = _decoder(cfg)

    def encode(self, occ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance as tokens (B, L^3, C)."""
        h = self.encoder(occ.float().unsqueeze(1) * 2 - 1)
        mean, logvar = h.chunk(2, dim=1)
        return grid_to_tokens(mean), grid_to_tokens(logvar.clamp(-12, 6))

    def use_onednn(self, onednn: bool) -> None:
        """Convolve with frozen weights on the CPU through oneDNN at every batch size (where this
        torch exposes ``torch.mkldnn_convolution``), or as torch chooses (:class:`Conv3d`; equal
        to float rounding)."""
        onednn = onednn and hasattr(torch, "mkldnn_convolution")
        for module in self.modules():
            if isinstance(module, Conv3d):
                module.onednn = onednn

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Occupancy logits (B, R, R, R); the last layer emits 2^3 sub-voxels per cell."""
        h = self.decoder(tokens_to_grid(tokens, self.cfg.latent))
        B, _, n, _, _ = h.shape
        h = h.view(B, 2, 2, 2, n, n, n).permute(0, 4, 1, 5, 2, 6, 3)
        return h.reshape(B, 2 * n, 2 * n, 2 * n)


class ImageEncoder(nn.Module):
    """RGB + mask + pointmap (8 channels) -> a feature map for projection and image tokens."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        f, w = cfg.feat, cfg.width
        self.stem = nn.Sequential(nn.Conv2d(8, 32, 3, padding=1), nn.GELU(),
                                  nn.Conv2d(32, f, 4, stride=2, padding=1), nn.GroupNorm(8, f), nn.GELU(),
                                  nn.Conv2d(f, f, 3, padding=1), nn.GELU())
        self.down = nn.Sequential(nn.Conv2d(f, 96, 4, stride=2, padding=1), nn.GroupNorm(8, 96), nn.GELU(),
                                  nn.Conv2d(96, w, 4, stride=2, padding=1), nn.GELU())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Views (B, 8, H, W) -> the stem's feature map (B, feat, H/2, W/2), which the latent tokens
        sample by projection, and the image tokens (B, H/8 * W/8, width) cross-attention reads."""
        fmap = self.stem(x)
        tokens = self.down(fmap).flatten(2).transpose(1, 2)
        return fmap, tokens


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of time already scaled by 1000 (SAM 3D's units)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class CrossAttention(nn.Module):
    """Multi-head cross-attention that can return its head-averaged weights."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.kv, self.out = Linear(width, width), Linear(width, 2 * width), Linear(width, width)

    def forward(self, x: torch.Tensor, cond: "Conditioning",
                want_weights: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Attention of tokens x to the conditioning's image tokens, whose keys and values the
        conditioning keeps across sampling steps (:meth:`Conditioning.cached`)."""
        B, N, W = x.shape
        h = self.heads
        q = self.q(x).view(B, N, h, W // h).transpose(1, 2)
        kv = cond.cached(self, lambda: self.kv(cond.tokens))
        k, v = kv.view(B, cond.tokens.shape[1], 2, h, W // h).permute(2, 0, 3, 1, 4)
        if not want_weights:
            y = attend(q, k, v)
            return self.out(y.transpose(1, 2).reshape(B, N, W)), None
        attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(W // h), dim=-1)
        y = (attn @ v).transpose(1, 2).reshape(B, N, W)
        return self.out(y), attn.mean(dim=1)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Attention of queries (B, H, N, d) to keys and values (B, H, M, d): softmax(q k^T / sqrt(d)) v.

    Inference on CPU (:func:`cpu_inference`) as three batched products (baddbmm, softmax, bmm):
    with this model's 64 tokens a side, a guided step at batch 30 took 0.152 against 0.160 s
    and an unguided one 0.084 against 0.096 s with ``scaled_dot_product_attention``, whose CPU
    kernel is blocked for long sequences (docs/benchmarks.md); equal to it to float rounding.
    Otherwise ``scaled_dot_product_attention``.
    """
    if not cpu_inference(q):
        return F.scaled_dot_product_attention(q, k, v)
    B, H, N, d = q.shape
    scores = torch.baddbmm(q.new_empty(1), q.reshape(B * H, N, d), k.reshape(B * H, -1, d).transpose(1, 2),
                           beta=0.0, alpha=1.0 / math.sqrt(d))
    return torch.bmm(scores.softmax(dim=-1), v.reshape(B * H, -1, d)).view(B, H, N, d)


MLP_CHUNK_ROWS = 1024
"""Token rows per pass of the inference MLP: a chunk's hidden activations (1024 x 4 * width
floats, 2 MB at width 128) stay in the CPU's caches between the two layers."""

_GELU_SCALE = 2.0 * math.sqrt(2.0 / math.pi)


def tanh_gelu(h: torch.Tensor) -> torch.Tensor:
    """GELU's tanh approximation, 0.5 h (1 + tanh(a)) = h sigmoid(2a) with a = sqrt(2 / pi)
    (h + 0.044715 h^3), computed in one new tensor (``h`` is left as it is): on this CPU
    build torch's tanh costs about four sigmoids, so the sigmoid form is about twice as fast
    as ``F.gelu(approximate="tanh")`` and equal to it to float rounding."""
    u = h * h
    u.mul_(0.044715 * _GELU_SCALE).add_(_GELU_SCALE).mul_(h)
    return u.sigmoid_().mul_(h)


def cpu_inference(h: torch.Tensor) -> bool:
    """Whether ``h`` is on the inference path the block's CPU functions serve: no autograd, CPU,
    no autocast. Training, gradients through the network, autocast and other devices use the
    modules as they are."""
    return not torch.is_grad_enabled() and h.is_cpu and not torch.is_autocast_enabled("cpu")


CPU_MATMULS = ("auto", "onednn", "blas")
"""``backbone.cpu_matmul``: how the velocity network's linear layers multiply and the VAE's 3D
convolutions convolve on the CPU."""


def _onednn_linear(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``h weight^T + bias`` through oneDNN's ``mkldnn::_linear_pointwise`` (no backward)."""
    return torch.ops.mkldnn._linear_pointwise(h, weight, bias, "none", [], "")


@functools.lru_cache(maxsize=1)
def onednn_linear_available() -> bool:
    """Whether this torch build runs a float32 linear layer through oneDNN on the CPU (its
    ``mkldnn::_linear_pointwise`` operator, the one torch.compile's CPU code calls), checked
    once on a small product against ``F.linear``. Torch's own float32 matrix products go to
    its BLAS (MKL on x86), which on AMD CPUs runs without AVX-512: 160-170 against 380
    GFLOP/s for oneDNN on a 2-core AMD EPYC (docs/benchmarks.md)."""
    if not torch.backends.mkldnn.is_available():
        return False
    x, w, b = torch.linspace(-1, 1, 24).view(3, 8), torch.linspace(-2, 2, 32).view(4, 8), torch.linspace(0, 1, 4)
    try:
        got = _onednn_linear(x, w, b)
    except (AttributeError, RuntimeError):
        return False
    return bool(torch.allclose(got, F.linear(x, w, b), rtol=1e-5, atol=1e-5))


def use_onednn(choice: str, device: str | torch.device) -> bool:
    """Whether ``backbone.cpu_matmul`` = ``choice`` runs the velocity network's linear layers
    (with frozen weights: sampling, and guidance through the network) and, from 0.8.5, the
    VAE's 3D convolutions at every batch size through oneDNN: ``auto`` on a CPU where oneDNN
    runs them, ``onednn`` there or a ValueError saying why not, ``blas`` never (torch's BLAS
    and torch's own choice of convolution, as before 0.8.4). Equal to float rounding."""
    if choice not in CPU_MATMULS:
        raise ValueError(f"backbone.cpu_matmul={choice!r}: must be one of {CPU_MATMULS}")
    on_cpu = torch.device(device).type == "cpu"
    if choice == "onednn" and not (on_cpu and onednn_linear_available()):
        why = f"backbone.device={device} is not the CPU" if not on_cpu else "this torch has no oneDNN linear layer"
        raise ValueError(f"backbone.cpu_matmul=onednn: {why} (use auto or blas)")
    return choice != "blas" and on_cpu and onednn_linear_available()


def frozen_on_cpu(h: torch.Tensor, *params: torch.Tensor | None) -> bool:
    """Whether ``h`` meets frozen ``params`` on the CPU in float32 without autocast: inference,
    or gradients to the input alone (guidance through the network; in training the weights
    require gradients)."""
    trained = torch.is_grad_enabled() and any(p is not None and p.requires_grad for p in params)
    return h.is_cpu and h.dtype == torch.float32 and not torch.is_autocast_enabled("cpu") and not trained


class _FrozenOneDNNLinear(torch.autograd.Function):
    """oneDNN's linear layer with the backward of its input (its weights are frozen): the
    input's gradient is the output's gradient through the transposed weight, also a linear
    layer. oneDNN's operator has no backward of its own."""

    @staticmethod
    def forward(ctx: FunctionCtx, h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        """``h weight^T + bias`` through oneDNN; the weight is kept for the input's gradient."""
        ctx.save_for_backward(weight)
        return _onednn_linear(h, weight, bias)

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        """The input's gradient, the output's gradient times the weight (a oneDNN linear layer of the
        transposed weight); the frozen weight and bias get none."""
        (weight,) = ctx.saved_tensors
        return _onednn_linear(grad.contiguous(), weight.t().contiguous(), None), None, None


def dense(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, onednn: bool) -> torch.Tensor:
    """``F.linear(h, weight, bias)``; through oneDNN when ``onednn`` and the weights are frozen
    on the CPU (:func:`frozen_on_cpu`), with the input's gradient when autograd records (also
    through oneDNN). Training keeps ``F.linear``."""
    if not (onednn and frozen_on_cpu(h, weight, bias)):
        return F.linear(h, weight, bias)
    if torch.is_grad_enabled():
        return _FrozenOneDNNLinear.apply(h, weight, bias)
    return _onednn_linear(h, weight, bias)


class Linear(nn.Linear):
    """``nn.Linear`` (the same parameters and state-dict keys) that multiplies through oneDNN
    on the CPU while its weights are frozen (:func:`dense`); ``onednn`` is set by
    :meth:`FlowDiT.use_onednn`."""

    onednn = False

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """The layer's output (:func:`dense`)."""
        return dense(h, self.weight, self.bias, self.onednn)


class _FrozenOneDNNConv3d(torch.autograd.Function):
    """oneDNN's stride-1 3D convolution of one object with the backward of its input (frozen
    weights) as another oneDNN convolution: the output's gradient convolved with the kernel
    flipped in space and transposed in channels, padded by k - 1 - p. Torch's own backward
    of the operator chooses its slower path at batch 1, as its forward would."""

    @staticmethod
    def forward(ctx: FunctionCtx, h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                padding: tuple) -> torch.Tensor:
        """The stride-1 convolution through oneDNN; the kernel and padding are kept for the input's gradient."""
        ctx.save_for_backward(weight)
        ctx.padding = padding
        return torch.mkldnn_convolution(h, weight, bias, padding, (1, 1, 1), (1, 1, 1), 1)

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        """The input's gradient, the output's gradient convolved through oneDNN with the kernel flipped
        and channel-transposed, padded by k - 1 - p; the weight, bias and padding get none."""
        (weight,) = ctx.saved_tensors
        adjoint = weight.flip(2, 3, 4).transpose(0, 1).contiguous()
        padding = tuple(k - 1 - p for k, p in zip(weight.shape[2:], ctx.padding))
        grad_input = torch.mkldnn_convolution(grad.contiguous(), adjoint, None, padding, (1, 1, 1), (1, 1, 1), 1)
        return grad_input, None, None, None


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` (the same parameters and state-dict keys) that convolves through oneDNN
    on the CPU while its weights are frozen (:func:`frozen_on_cpu`; with the input's gradient
    when autograd records, guidance's decoder backward); ``onednn`` is set by
    :meth:`VAE.use_onednn`. Torch itself takes oneDNN for a 3 x 3 x 3 convolution only from
    batch 2 or a large input, and otherwise its own slower path: for the decoder's
    (1, 32, 8, 8, 8) convolutions forward 0.39 against 0.12 ms. At batch 2 and more both are
    oneDNN's kernel, equal bit for bit. At batch 1 a stride-1 layer's input gradient is a
    oneDNN convolution too (:class:`_FrozenOneDNNConv3d`), since torch's backward of the
    operator takes its slower path there."""

    onednn = False

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """The layer's output; through ``torch.mkldnn_convolution`` where it applies."""
        if not (self.onednn and self.padding_mode == "zeros" and not isinstance(self.padding, str)
                and frozen_on_cpu(h, self.weight, self.bias)):
            return super().forward(h)
        if torch.is_grad_enabled() and h.shape[0] == 1 and self._stride_one():
            return _FrozenOneDNNConv3d.apply(h, self.weight, self.bias, self.padding)
        return torch.mkldnn_convolution(h, self.weight, self.bias, self.padding, self.stride, self.dilation,
                                        self.groups)

    def _stride_one(self) -> bool:
        """Stride and dilation 1, one group, padding at most k - 1: the input gradient is then
        a convolution of the same kind."""
        unit = self.stride == (1, 1, 1) and self.dilation == (1, 1, 1) and self.groups == 1
        return unit and all(p <= k - 1 for k, p in zip(self.kernel_size, self.padding))


def token_mlp(mlp: nn.Sequential, h: torch.Tensor, onednn: bool = False) -> torch.Tensor:
    """The block's MLP (Linear, tanh GELU, Linear) on tokens (B, N, W).

    Inference on CPU (:func:`cpu_inference`) runs it MLP_CHUNK_ROWS token rows at a time
    with the sigmoid-form GELU: the MLP at batch 60 (a CFG step of 30 objects) took 9 ms
    against 17 ms as one pass on a 2-core AMD EPYC (docs/benchmarks.md), equal to float rounding;
    its products through oneDNN when ``onednn`` (:func:`dense`).
    """
    if not cpu_inference(h):
        return mlp(h)
    first, last = mlp[0], mlp[2]
    rows = h.reshape(-1, h.shape[-1])
    chunks = [dense(tanh_gelu(dense(part, first.weight, first.bias, onednn)), last.weight, last.bias, onednn)
              for part in rows.split(MLP_CHUNK_ROWS)]
    return (chunks[0] if len(chunks) == 1 else torch.cat(chunks)).view(*h.shape[:-1], last.out_features)


def token_self_attention(attn: nn.MultiheadAttention, h: torch.Tensor, onednn: bool = False) -> torch.Tensor:
    """Self-attention of tokens (B, N, W) with the module's weights.

    Inference on CPU (:func:`cpu_inference`) projects queries, keys and values in one product
    (through oneDNN when ``onednn``, :func:`dense`) and attends with :func:`attend`: at batch 60
    (a CFG step of 30 objects) 5.4-6.0 ms a block against 9.8-10.3 ms for
    ``nn.MultiheadAttention``'s own inference path, whose bias-and-rescale reshuffle of the
    projections alone cost 2.7 ms (docs/benchmarks.md); equal to it to float rounding.
    The same path, differentiable, where autograd records gradients to ``h`` through frozen
    weights on the CPU (guidance through the network, :func:`frozen_on_cpu`). Otherwise the
    module as it is.
    """
    if not (cpu_inference(h) or frozen_on_cpu(h, attn.in_proj_weight, attn.out_proj.weight)):
        return attn(h, h, h, need_weights=False)[0]
    B, N, W = h.shape
    heads = attn.num_heads
    qkv = dense(h.reshape(-1, W), attn.in_proj_weight, attn.in_proj_bias, onednn)
    q, k, v = qkv.view(B, N, 3, heads, W // heads).permute(2, 0, 3, 1, 4).unbind(0)
    y = attend(q, k, v).transpose(1, 2).reshape(B * N, W)
    return dense(y, attn.out_proj.weight, attn.out_proj.bias, onednn).view(B, N, W)


class DiTBlock(nn.Module):
    """adaLN-zero transformer block: self-attention, cross-attention to image tokens, MLP."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        self.cross = CrossAttention(width, heads)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(Linear(width, 4 * width), nn.GELU(approximate="tanh"), Linear(4 * width, width))
        self.ada = nn.Sequential(nn.SiLU(), Linear(width, 6 * width))
        self.onednn = False  # the self-attention's and the MLP's products through oneDNN (FlowDiT.use_onednn)
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, cond: "Conditioning",
                want_weights: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Tokens x (B, N, W) through the block, modulated by the time-and-view vector c (B, W), and
        the cross-attention's head-averaged weights when ``want_weights`` (else None)."""
        s1, b1, g1, s2, b2, g2 = self.ada(c)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + s1) + b1
        x = x + g1 * token_self_attention(self.attn, h, self.onednn)
        y, weights = self.cross(self.norm2(x), cond, want_weights)
        x = x + y
        h = self.norm3(x) * (1 + s2) + b2
        return x + g2 * token_mlp(self.mlp, h, self.onednn), weights


@dataclass
class Conditioning:
    """Per-sample conditioning computed once: projected token features, image tokens, global vector.

    ``memo`` keeps what a sampler would otherwise recompute from these tensors at every step
    (:meth:`cached`): each cross-attention's keys and values of the image tokens, and the
    conditioning paired with the null one for CFG.
    """

    proj: torch.Tensor
    tokens: torch.Tensor
    glob: torch.Tensor
    memo: dict = field(default_factory=dict, repr=False, compare=False)

    def cached(self, key: Hashable, compute: Callable[[], object]) -> Any:
        """``compute()``, kept under ``key`` and returned again on later calls without autograd
        (values that depend only on this conditioning and fixed weights: at batch 30 the six
        blocks' key-value projections of the image tokens were 10 % of an unguided step). With
        autograd on (training, gradients through the network) it is computed every time, so
        no graph outlives its step."""
        if torch.is_grad_enabled():
            return compute()
        if key not in self.memo:
            self.memo[key] = compute()
        return self.memo[key]

    def index(self, idx: torch.Tensor | slice | list[int]) -> "Conditioning":
        """Sub-batch."""
        return Conditioning(self.proj[idx], self.tokens[idx], self.glob[idx])

    def repeat(self, n: int) -> "Conditioning":
        """Each sample repeated n times along the batch (for batched multi-view)."""
        return Conditioning(self.proj.repeat_interleave(n, 0), self.tokens.repeat_interleave(n, 0),
                            self.glob.repeat_interleave(n, 0))


class FlowDiT(nn.Module):
    """Velocity network v(t, x_t, c) over patchified latent tokens."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        self.cfg = cfg
        W, P, C = cfg.width, cfg.patch, cfg.channels
        self.n_side = cfg.latent // P
        n_tokens = self.n_side ** 3
        self.image = ImageEncoder(cfg)
        self.point_mlp = nn.Sequential(Linear(cfg.feat + 4, 24), nn.GELU())
        self.proj_in = Linear(24 * cfg.sub ** 3, W)
        self.x_in = Linear(C * P ** 3, W)
        self.pos = nn.Parameter(torch.randn(1, n_tokens, W) * 0.02)
        self.t_mlp = nn.Sequential(Linear(W, W), nn.SiLU(), Linear(W, W))
        self.g_mlp = nn.Sequential(Linear(W + 3, W), nn.SiLU(), Linear(W, W))
        self.null_proj = nn.Parameter(torch.zeros(1, n_tokens, W))
        self.null_tokens = nn.Parameter(torch.randn(1, (cfg.image // 8) ** 2, W) * 0.02)
        self.null_glob = nn.Parameter(torch.zeros(1, W))
        self.blocks = nn.ModuleList([DiTBlock(W, cfg.heads) for _ in range(cfg.depth)])
        self.norm_out = nn.LayerNorm(W, elementwise_affine=False)
        self.ada_out = nn.Sequential(nn.SiLU(), Linear(W, 2 * W))
        self.out = Linear(W, C * P ** 3)
        for layer in (self.ada_out[1], self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.register_buffer("points", self._sample_points(), persistent=False)

    def use_onednn(self, onednn: bool) -> None:
        """Multiply every linear layer with frozen weights on the CPU through oneDNN, or through
        torch's BLAS (:func:`use_onednn` decides which; equal to float rounding)."""
        for module in self.modules():
            if isinstance(module, (Linear, DiTBlock)):
                module.onednn = onednn

    def _sample_points(self) -> torch.Tensor:
        """Canonical sample points, ordered (token, sub-point): (n_tokens * sub^3, 3)."""
        n, s = self.n_side, self.cfg.sub
        m = n * s
        c = (torch.arange(m) + 0.5) / m - 0.5
        g = torch.stack(torch.meshgrid(c, c, c, indexing="ij"), -1)
        g = g.view(n, s, n, s, n, s, 3).permute(0, 2, 4, 1, 3, 5, 6)
        return g.reshape(-1, 3)

    def patchify(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, L^3, C) -> (B, n^3, C * P^3)."""
        B = tokens.shape[0]
        n, P, C = self.n_side, self.cfg.patch, self.cfg.channels
        g = tokens_to_grid(tokens, self.cfg.latent).view(B, C, n, P, n, P, n, P)
        return g.permute(0, 2, 4, 6, 1, 3, 5, 7).reshape(B, n ** 3, C * P ** 3)

    def unpatchify(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`patchify`."""
        B = x.shape[0]
        n, P, C = self.n_side, self.cfg.patch, self.cfg.channels
        g = x.view(B, n, n, n, C, P, P, P).permute(0, 4, 1, 5, 2, 6, 3, 7)
        return grid_to_tokens(g.reshape(B, C, n * P, n * P, n * P))

    def encode_condition(self, rgb: torch.Tensor, mask: torch.Tensor, pointmap: torch.Tensor, K: torch.Tensor,
                         world_to_cam: torch.Tensor) -> Conditioning:
        """Camera-aware conditioning for views already resized to cfg.image."""
        valid = torch.isfinite(pointmap).all(dim=1, keepdim=True).float()
        xyz = torch.nan_to_num(pointmap, nan=0.0) * valid
        fmap, tokens = self.image(torch.cat([rgb * 2 - 1, mask, xyz, valid], dim=1))
        proj = self._projected_features(fmap, mask, xyz, valid, K, world_to_cam)
        center = -world_to_cam[:, :3, :3].transpose(1, 2) @ world_to_cam[:, :3, 3:]
        direction = F.normalize(center[..., 0], dim=-1)
        glob = torch.cat([tokens.mean(dim=1), direction], dim=-1)
        return Conditioning(proj=proj, tokens=tokens, glob=glob)

    def _projected_features(self, fmap, mask, xyz, valid, K, w2c) -> torch.Tensor:
        B = fmap.shape[0]
        size = self.cfg.image
        pts = self.points[None].expand(B, -1, -1)
        cam = pts @ w2c[:, :3, :3].transpose(1, 2) + w2c[:, None, :3, 3]
        z = cam[..., 2].clamp_min(1e-3)
        u = K[:, None, 0, 0] * cam[..., 0] / z + K[:, None, 0, 2]
        v = K[:, None, 1, 1] * cam[..., 1] / z + K[:, None, 1, 2]
        grid = torch.stack([u / size * 2 - 1, v / size * 2 - 1], dim=-1)[:, :, None]
        inside = ((grid.abs() <= 1).all(dim=-1).float())
        feat = F.grid_sample(fmap, grid, align_corners=False).squeeze(-1).transpose(1, 2)
        m = F.grid_sample(mask, grid, align_corners=False).squeeze(-1).transpose(1, 2)
        obs_cam = torch.einsum("bij,bjhw->bihw", w2c[:, :3, :3], xyz) + w2c[:, :3, 3, None, None]
        obs_z = torch.cat([obs_cam[:, 2:3] * valid, valid], dim=1)
        zs = F.grid_sample(obs_z, grid, mode="nearest", align_corners=False).squeeze(-1).transpose(1, 2)
        dz = ((z[..., None] - zs[..., :1]) * 8).clamp(-4, 4) * zs[..., 1:]
        per_point = self.point_mlp(torch.cat([feat, m, inside, dz, zs[..., 1:]], dim=-1))
        return self.proj_in(per_point.reshape(B, self.n_side ** 3, -1))

    def null_condition(self, batch: int) -> Conditioning:
        """The learned unconditional embedding (CFG and conditioning dropout)."""
        W = self.cfg.width
        return Conditioning(self.null_proj.expand(batch, -1, -1), self.null_tokens.expand(batch, -1, -1),
                            torch.cat([self.null_glob, torch.zeros(1, 3, device=self.null_glob.device)], -1).expand(batch, W + 3))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: Conditioning, want_weights: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor | None]]:
        """Velocity tokens (B, L^3, C) for latent tokens x at time t in [0, 1] (scaled x1000 inside)."""
        h = self.x_in(self.patchify(x)) + self.pos + cond.proj
        c = self.t_mlp(timestep_embedding(t * 1000.0, self.cfg.width)) + self.g_mlp(cond.glob)
        weights = []
        for block in self.blocks:
            h, w = block(h, c, cond, want_weights)
            weights.append(w)
        shift, scale = self.ada_out(c)[:, None].chunk(2, dim=-1)
        out = self.unpatchify(self.out(self.norm_out(h) * (1 + scale) + shift))
        return (out, weights) if want_weights else out
