"""The embedded default backbone (``backbone=tiny``) behind the common interface."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from stages.backbones.base import (DTYPES, Backbone, BackboneSpec, Latent, ViewBatch, autocast_context, cfg_active,
                                   cfg_combine, check_dtype)
from stages.backbones.tiny.model import VAE, Conditioning, FlowDiT, TinyConfig, use_onednn

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "tiny.safetensors"
CONDITION_CHUNK = 8
"""Views the image encoder sees per forward (bounds its activation memory; results do not depend on it)."""


def save_weights(path: Path, vae: VAE, flow: FlowDiT, latent_mean: torch.Tensor, latent_std: torch.Tensor,
                 provenance: dict) -> None:
    """Write weights (safetensors) and provenance JSON side by side, atomically."""
    from safetensors.torch import save_file

    tensors = {f"vae.{k}": v.contiguous() for k, v in vae.state_dict().items()}
    tensors.update({f"flow.{k}": v.contiguous() for k, v in flow.state_dict().items()})
    tensors["latent_mean"], tensors["latent_std"] = latent_mean.contiguous(), latent_std.contiguous()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"config": json.dumps(provenance["model"])})
    tmp.replace(path)
    meta = path.with_suffix(".json")
    meta_tmp = meta.with_name(meta.name + ".tmp")
    meta_tmp.write_text(json.dumps(provenance, indent=2))
    meta_tmp.replace(meta)


def weights_config(path: str | Path) -> TinyConfig:
    """The model sizes stored in a weights file's metadata (read without loading the tensors)."""
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        return TinyConfig.from_dict(json.loads(f.metadata()["config"]))


class TinyBackbone(Backbone):
    """Small SAM-3D-shaped model trained by this project; runs on a laptop CPU.

    Latents exposed to samplers are normalised per channel (zero mean, unit variance over
    the training set), as SAM 3D's and TRELLIS' latents are; decode/encode undo that.
    """

    name = "tiny"

    def __init__(self, vae: VAE, flow: FlowDiT, latent_mean: torch.Tensor, latent_std: torch.Tensor,
                 device: str = "cpu", dtype: str = "float32", cpu_matmul: str = "auto"):
        self.dtype = DTYPES[dtype]
        self.vae, self.flow = vae.eval().to(device), flow.eval().to(device)
        for module in (self.vae, self.flow):
            module.requires_grad_(False)
        onednn = use_onednn(cpu_matmul, device)
        self.flow.use_onednn(onednn)
        self.vae.use_onednn(onednn)
        self.cfg: TinyConfig = flow.cfg
        self.latent_resolution, self.latent_channels, self.grid_resolution = self.cfg.latent, self.cfg.channels, self.cfg.grid
        self.device = torch.device(device)
        self.mean, self.std = latent_mean.to(device), latent_std.to(device)

    @classmethod
    def load(cls, path: str | Path = DEFAULT_WEIGHTS, device: str = "cpu", dtype: str = "float32",
             cpu_matmul: str = "auto") -> "TinyBackbone":
        """Load shipped weights (safetensors: no pickle, nothing executed on load); a ``dtype``
        other than float32 runs the velocity network and the decoder under autocast (outputs
        float32); ``cpu_matmul`` picks the velocity network's and the VAE's CPU products (:func:`use_onednn`)."""
        from safetensors.torch import load_file

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"tiny backbone weights not found at {path}; train them with `python -m pipeline.train`")
        cfg = weights_config(path)
        tensors = load_file(str(path))
        vae, flow = VAE(cfg), FlowDiT(cfg)
        vae.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("vae.")})
        flow.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("flow.")})
        return cls(vae, flow, tensors["latent_mean"], tensors["latent_std"], device, dtype, cpu_matmul)

    @classmethod
    def random(cls, seed: int = 0, cfg: TinyConfig | None = None) -> "TinyBackbone":
        """Untrained tiny model for tests only (never presented as a result)."""
        torch.manual_seed(seed)
        cfg = cfg or TinyConfig()
        return cls(VAE(cfg), FlowDiT(cfg), torch.zeros(cfg.channels), torch.ones(cfg.channels))

    def _resize(self, views: ViewBatch) -> ViewBatch:
        size = self.cfg.image
        H = views.rgb.shape[-1]
        if H == size:
            return views
        if H % size:
            raise ValueError(f"view size {H} is not a multiple of the model's {size}")
        f = H // size
        K = views.K.clone()
        K[:, :2] /= f
        return ViewBatch(F.avg_pool2d(views.rgb, f), F.avg_pool2d(views.mask, f),
                         views.pointmap[..., f // 2::f, f // 2::f], K, views.world_to_cam)

    def condition(self, views: ViewBatch) -> Conditioning:
        """Camera-aware conditioning, computed once per sample, CONDITION_CHUNK views per
        forward: the image encoder's full-resolution activations of a batch of 30 views were
        about 350 MB, and each view's encoding does not depend on the others in its batch."""
        v = self._resize(views)
        parts = [self._encode(v, start) for start in range(0, v.rgb.shape[0], CONDITION_CHUNK)]
        return Conditioning(*(torch.cat([getattr(p, name) for p in parts]) for name in ("proj", "tokens", "glob")))

    def _encode(self, v: ViewBatch, start: int) -> Conditioning:
        """The conditioning of views start .. start + CONDITION_CHUNK - 1."""
        def part(x: torch.Tensor) -> torch.Tensor:
            return x[start:start + CONDITION_CHUNK].to(self.device)

        with torch.no_grad():
            return self.flow.encode_condition(part(v.rgb), part(v.mask), part(v.pointmap), part(v.K).float(),
                                              part(v.world_to_cam).float())

    def stack_conditions(self, conds: list[Conditioning]) -> Conditioning:
        """Interleave V per-view conditionings into (B * V) in object-major order."""
        def stack(name: str) -> torch.Tensor:
            return torch.stack([getattr(c, name) for c in conds], dim=1).flatten(0, 1)

        return Conditioning(stack("proj"), stack("tokens"), stack("glob"))

    def velocity(self, x: Latent, t: torch.Tensor, cond: Conditioning, cfg_strength: float = 0.0,
                 cfg_interval: tuple[float, float] = (0.0, 1.0), return_attention: bool = False
                 ) -> Latent | tuple[Latent, list[torch.Tensor]]:
        """Shape velocity with CFG batched as one forward pass of 2B when active."""
        shape = x["shape"]
        B = shape.shape[0]
        t = t.expand(B) if t.dim() == 1 and t.numel() == 1 else t.reshape(B)
        use_cfg = cfg_strength != 0 and cfg_active(float(t[0]), cfg_interval)
        if use_cfg:
            both = cond.cached((self.flow, "with_null"), lambda: self._with_null(cond))
            v_all, weights = self._flow(torch.cat([shape, shape]), torch.cat([t, t]), both, return_attention)
            v = cfg_combine(v_all[:B], v_all[B:], cfg_strength)
            weights = [w[:B] for w in weights] if weights else None
        else:
            v, weights = self._flow(shape, t, cond, return_attention)
        return ({"shape": v}, weights) if return_attention else {"shape": v}

    def _with_null(self, cond: Conditioning) -> Conditioning:
        """The conditioning followed by as many null conditionings: CFG's batch of 2B."""
        null = self.flow.null_condition(cond.glob.shape[0])
        return Conditioning(torch.cat([cond.proj, null.proj]), torch.cat([cond.tokens, null.tokens]),
                            torch.cat([cond.glob, null.glob]))

    def _flow(self, shape: torch.Tensor, t: torch.Tensor, cond: Conditioning, want_weights: bool):
        """The velocity network at the backbone's dtype: (velocity, attention or None), float32."""
        with autocast_context(self.device, self.dtype):
            out = self.flow(shape, t, cond, want_weights=want_weights)
        v, weights = out if want_weights else (out, None)
        return v.float(), [w.float() for w in weights] if weights else weights

    def token_attention(self, attention: torch.Tensor) -> torch.Tensor:
        """Each transformer token is a 2^3 patch of latent cells: broadcast its attention to them."""
        B, N, P = attention.shape
        width = self.cfg.channels * self.cfg.patch ** 3
        per_patch = attention.transpose(1, 2).reshape(B * P, N, 1).expand(-1, -1, width)
        cells = self.flow.unpatchify(per_patch.contiguous())[..., 0]
        return cells.reshape(B, P, -1).transpose(1, 2)

    def decode_logits(self, shape: torch.Tensor) -> torch.Tensor:
        """Normalised shape tokens -> occupancy logits (B, 32, 32, 32), float32."""
        with autocast_context(self.device, self.dtype):
            logits = self.vae.decode(shape * self.std + self.mean)
        return logits.float()

    def encode_occupancy(self, grid: torch.Tensor) -> torch.Tensor:
        """Occupancy -> normalised posterior-mean tokens."""
        with torch.no_grad():
            mean, _ = self.vae.encode(grid.to(self.device))
        return (mean - self.mean) / self.std


@dataclass
class TinySpec(BackboneSpec):
    """The embedded backbone (``backbone=tiny``): weights shipped in the repository.

    Fields: those of :class:`BackboneSpec`; ``weights`` None means the shipped file;
    ``dtype`` float32 (default) or bfloat16 (the velocity network and the decoder under autocast;
    refused on a device without native bfloat16; its samples differ, so the fingerprint holds it).
    ``cpu_matmul`` auto (default), onednn or blas: the velocity network's linear layers and the
    VAE's 3D convolutions on the CPU through oneDNN, or torch's BLAS and its own choice of
    convolution (:func:`~stages.backbones.tiny.model.use_onednn`; equal to float rounding, so
    no cache key holds it).
    """

    name: str = "tiny"
    batch_size: int = 30
    attention_layer: int = 2
    dtype: str = "float32"
    cpu_matmul: str = "auto"

    def __post_init__(self) -> None:
        """Refuse an unknown ``cpu_matmul``, or ``onednn`` where it cannot run, before any work."""
        use_onednn(self.cpu_matmul, self.device)

    @property
    def path(self) -> Path:
        """The weights file to load."""
        return Path(self.weights) if self.weights else DEFAULT_WEIGHTS

    def weights_fingerprint(self) -> str:
        """sha256 of the weights file (a moved copy of the same weights reuses the cache), and the
        dtype unless float32 (it changes the samples; float32 keys stay those of earlier versions)."""
        if not self.path.is_file():
            raise FileNotFoundError(f"backbone.weights: tiny backbone weights not found at {self.path}; "
                                    "train them with `python -m pipeline.train`")
        digest = hashlib.sha256(self.path.read_bytes()).hexdigest()
        return digest if self.dtype == "float32" else f"{digest}:{self.dtype}"

    def check(self) -> None:
        """The device exists and the weights file is a complete safetensors file of matching grid
        size, with the cross-attention layer MV-SAM3D reads (``attention_layer``)."""
        from safetensors.torch import load_file

        super().check()
        check_dtype(self.dtype, self.device)
        if not self.path.is_file():
            raise FileNotFoundError(f"backbone.weights: tiny backbone weights not found at {self.path}")
        try:
            cfg = weights_config(self.path)
            load_file(str(self.path))
        except Exception as exc:
            raise ValueError(f"backbone.weights: {self.path} is not a complete tiny-backbone weights file ({exc})") from exc
        if cfg.grid != self.grid_resolution:
            raise ValueError(f"backbone.grid_resolution={self.grid_resolution} but the tiny weights at {self.path} "
                             f"decode to {cfg.grid}^3")
        layer = self.attention_layer
        if isinstance(layer, bool) or not isinstance(layer, int) or not 0 <= layer < cfg.depth:
            raise ValueError(f"backbone.attention_layer={layer!r}: the tiny weights at {self.path} have {cfg.depth} "
                             f"cross-attention layers (0 to {cfg.depth - 1})")

    def check_view_size(self, size: int) -> None:
        """The views are average-pooled to the model's image size, so theirs must be a multiple of it."""
        image = weights_config(self.path).image
        if size % image:
            raise ValueError(f"render.size={size}: must be a multiple of the tiny backbone's image size {image} "
                             "(views are average-pooled to it)")

    def load(self) -> TinyBackbone:
        """The loaded model."""
        return TinyBackbone.load(self.path, device=self.device, dtype=self.dtype, cpu_matmul=self.cpu_matmul)
