"""TRELLIS' sparse-structure stage (microsoft/TRELLIS, image-large) behind the backbone interface.

Conventions converted here and nowhere else:
- time runs the other way: TRELLIS' t_T = 1 is noise and t_T = 0 data, so t_T = 1 - t, the
  network gets 1000 t_T as a (B,) tensor and our velocity is minus its velocity (its Euler step
  x - (t_T - t_T') v_T is ours, x + (t' - t) v); its sigma_min = 1e-5 is left out of the path;
- CFG: (1 + s) v_c - s v_neg with zero tokens as the negative condition, inside the interval
  in our units (TRELLIS compares its own t_T, so its [a, b] is our [1 - b, 1 - a]);
- tokens: the latent cube (B, 8, L, L, L) has dims (x, y, z); shape tokens are its
  ``grid_to_tokens`` (x * L^2 + y * L + z order, the order of TRELLIS' own position embedding);
- conditioning: the image premultiplied by the mask, cropped around it (1.2 x its bounding
  box), resized to the image encoder's size (bilinear with antialiasing, not Lanczos), DINOv2's layer-normed pre-norm tokens (class,
  registers and patches). TRELLIS has no pointmap input: a view's pointmap is ignored.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision.transforms.functional as TF
from torch import nn

from stages.backbones.base import ViewBatch, grid_to_tokens, tokens_to_grid
from stages.backbones.upstream import TokenCondition, UpstreamBackbone

PIPELINE = "pipeline.json"
FLOW, DECODER, ENCODER = "ckpts/ss_flow_img_dit_L_16l8_fp16", "ckpts/ss_dec_conv3d_16l8_fp16", "ckpts/ss_enc_conv3d_16l8_fp16"
CLASSES = {"flow": "SparseStructureFlowModel", "decoder": "SparseStructureDecoder", "encoder": "SparseStructureEncoder"}
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
CROP_FACTOR = 1.2


@dataclass
class TrellisParts:
    """The upstream modules of TRELLIS' sparse-structure stage.

    Fields:
        flow: the sparse-structure flow transformer (``SparseStructureFlowModel``).
        decoder: the sparse-structure decoder (latent cube -> occupancy logits).
        encoder: the sparse-structure encoder, or None when the folder has none.
        image_encoder: the DINOv2 image model (torch.hub).
    """

    flow: nn.Module
    decoder: nn.Module
    encoder: nn.Module | None
    image_encoder: nn.Module


def build_model(config: dict, role: str, float32: bool) -> nn.Module:
    """One model from its config (``{"name", "args"}``, the format of the ckpts/*.json files);
    float32 switches its fp16 storage off."""
    from trellis import models

    if config.get("name") != CLASSES[role]:
        raise ValueError(f"the TRELLIS {role} config names {config.get('name')!r}, expected {CLASSES[role]!r}")
    args = {**config["args"], **({"use_fp16": False} if float32 else {})}
    return getattr(models, config["name"])(**args)


def load_model(stem: Path, role: str, float32: bool) -> nn.Module:
    """``<stem>.json`` built and ``<stem>.safetensors`` loaded (strict)."""
    from safetensors.torch import load_file

    model = build_model(json.loads(Path(f"{stem}.json").read_text()), role, float32)
    model.load_state_dict(load_file(f"{stem}.safetensors"))
    return model


def load_parts(folder: Path, dinov2_repo: str, float32: bool) -> TrellisParts:
    """The parts from a TRELLIS-image-large folder; DINOv2 (the model pipeline.json names) through
    torch.hub from ``dinov2_repo``: a GitHub repository (cached under $TORCH_HOME) or a local clone."""
    name = json.loads((folder / PIPELINE).read_text())["args"].get("image_cond_model", "dinov2_vitl14_reg")
    encoder = load_model(folder / ENCODER, "encoder", float32) if Path(f"{folder / ENCODER}.json").is_file() else None
    source = "local" if Path(dinov2_repo).expanduser().is_dir() else "github"
    image_encoder = torch.hub.load(dinov2_repo, name, source=source, pretrained=True)
    return TrellisParts(load_model(folder / FLOW, "flow", float32), load_model(folder / DECODER, "decoder", float32),
                        encoder, image_encoder)


def crop_box(mask: torch.Tensor) -> tuple[int, int, int]:
    """(top, left, side) of the square crop: 1.2 x the mask's bounding box, centred on it."""
    ys, xs = torch.nonzero(mask > 0.8, as_tuple=True)
    if len(ys) == 0:
        raise ValueError("a conditioning view's mask is empty")
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    half = int(max(x1 - x0, y1 - y0) * CROP_FACTOR) // 2
    return int((y0 + y1) / 2 - half), int((x0 + x1) / 2 - half), 2 * half


class TrellisBackbone(UpstreamBackbone):
    """TRELLIS' stage 1: the flow transformer's velocity, its decoder and encoder."""

    name = "trellis"

    def __init__(self, parts: TrellisParts, device: str, dtype: torch.dtype):
        self.parts = parts
        flow = parts.flow
        grid = flow.resolution * 2 ** (len(parts.decoder.channels) - 1)
        super().__init__(flow.resolution, flow.in_channels, grid, device, dtype, [b.cross_attn for b in flow.blocks])
        for module in (flow, parts.decoder, parts.encoder, parts.image_encoder):
            if module is not None:
                module.to(self.device).eval().requires_grad_(False)
        self.image_size = parts.image_encoder.patch_embed.img_size[0]
        self.first_patch = 1 + getattr(parts.image_encoder, "num_register_tokens", 0)

    def shape_velocity(self, shape: torch.Tensor, t: float, tokens: torch.Tensor) -> torch.Tensor:
        """Minus TRELLIS' velocity at its time 1000 (1 - t)."""
        time = torch.full((shape.shape[0],), 1000.0 * (1.0 - t), device=self.device)
        return -grid_to_tokens(self.parts.flow(tokens_to_grid(shape, self.latent_resolution), time, tokens))

    def decode_grid(self, grid: torch.Tensor) -> torch.Tensor:
        """The sparse-structure decoder on the latent cube."""
        return self.parts.decoder(grid)

    def encode_grid(self, occupancy: torch.Tensor) -> torch.Tensor:
        """The encoder's posterior mean."""
        if self.parts.encoder is None:
            raise FileNotFoundError(f"the TRELLIS checkpoint folder has no {ENCODER}.json / .safetensors: "
                                    "encoding an occupancy grid (method=spacecontrol) needs them")
        return self.parts.encoder(occupancy, sample_posterior=False, return_raw=True)[1]

    def condition(self, views: ViewBatch) -> TokenCondition:
        """DINOv2 tokens of each view's object crop (once per sample)."""
        images = torch.stack([self._crop(views.rgb[b].float(), views.mask[b, 0].float()) for b in range(len(views))])
        images = TF.normalize(images.to(self.device), IMAGENET_MEAN, IMAGENET_STD)
        with torch.no_grad(), self.autocast():
            features = self.parts.image_encoder(images, is_training=True)["x_prenorm"].float()
        tokens = F.layer_norm(features, features.shape[-1:])
        return TokenCondition(tokens, slice(self.first_patch, tokens.shape[1]))

    def _crop(self, rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The object crop premultiplied by its mask (outside the image: 0), resized to the
        encoder's size (Pillow, which TRELLIS resizes with, resamples RGBA premultiplied)."""
        top, left, side = crop_box(mask)
        crop = TF.crop(rgb * mask, top, left, side, side)
        return TF.resize(crop, [self.image_size, self.image_size], antialias=True)
