"""SAM 3D Objects' geometry stage (facebookresearch/sam-3d-objects) behind the backbone interface.

Conventions converted here and nowhere else:
- time: the same direction as ours (t = 0 noise); the network gets t x ``time_scale`` (1000)
  and the shortcut step size d = 0 (the non-distilled sampler passes d = 0, which still adds
  the step-size embedding), as shape-(1,) tensors;
- CFG: (1 + s) v_c - s v_u, the unconditional pass with zeroed condition tokens (what the
  release's ``force_zeros_cond`` does), inside the interval in our units (upstream's x 1000);
- pose latents (rotation, translation, scale) are required inputs but the shape velocity does
  not depend on them (shape tokens attend only to shape tokens): they are fed as zeros;
- tokens: ``shape`` (B, L^3, 8) in x * L^2 + y * L + z order, the decoder's cube (B, 8, L, L, L)
  is ``tokens_to_grid`` (what the upstream pipeline's permute/view computes);
- conditioning: image and mask through the release's preprocessor (crop around the mask) and
  DINOv2 embedders; the observed pointmap (canonical XYZ) goes to the camera in PyTorch3D axes
  (x left, y up, z forward) through the pointmap embedder; without one the pointmap modality
  is dropped (its tokens zeroed: the path the model was trained with by modality dropout; the
  release instead estimates a pointmap with MoGe, which this project does not run).
"""
from __future__ import annotations

import copy
import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stages.backbones.base import ViewBatch
from stages.backbones.upstream import GPU_DOC, TokenCondition, UpstreamBackbone, UpstreamMissing, check_targets

ALLOWED_TARGETS = ("sam3d_objects.", "torch.", "torchvision.")
IMAGE_KWARG = "image"
# The checkpoint folder's files (the release's checkpoints/hf): config and weights of each part.
PIPELINE = "pipeline.yaml"
GENERATOR = ("ss_generator.yaml", "ss_generator.ckpt")
DECODER = ("ss_decoder.yaml", "ss_decoder.ckpt")
ENCODER = ("ss_encoder.yaml", "ss_encoder.ckpt")
GENERATOR_PREFIX, EMBEDDER_PREFIX = "_base_models.generator.", "_base_models.condition_embedder."


@dataclass
class Sam3dParts:
    """The upstream modules of SAM 3D's geometry stage.

    Fields:
        generator: the shortcut flow-matching generator (``ShortCut``); its ``reverse_fn`` is the
            CFG wrapper and ``reverse_fn.backbone`` the flow transformer.
        embedder: the condition embedder (``EmbedderFuser``).
        decoder: the sparse-structure decoder (latent cube -> occupancy logits).
        encoder: the sparse-structure encoder, or None when the folder has none.
        preprocessor: the stage-1 image / mask / pointmap preprocessor (``PreProcessor``).
    """

    generator: nn.Module
    embedder: nn.Module
    decoder: nn.Module
    encoder: nn.Module | None
    preprocessor: Any


def build_parts(configs: dict[str, Any], source: str) -> Sam3dParts:
    """Instantiate the parts from the folder's configs (file stem -> dict), refusing targets
    outside the upstream packages."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    check_targets(configs, ALLOWED_TARGETS, source)
    node = {name: OmegaConf.create(value) for name, value in configs.items()}
    module = node["ss_generator"]["module"]
    encoder = instantiate(node["ss_encoder"]) if "ss_encoder" in node else None
    return Sam3dParts(instantiate(module["generator"]["backbone"]), instantiate(module["condition_embedder"]["backbone"]),
                      instantiate(node["ss_decoder"]), encoder, instantiate(node["pipeline"]["ss_preprocessor"]))


def read_configs(folder: Path) -> dict[str, Any]:
    """The folder's config files as plain dicts (the encoder's only when present)."""
    from omegaconf import OmegaConf

    has_encoder = all((folder / name).is_file() for name in ENCODER)
    names = [PIPELINE, GENERATOR[0], DECODER[0]] + ([ENCODER[0]] if has_encoder else [])
    return {Path(name).stem: OmegaConf.to_container(OmegaConf.load(folder / name)) for name in names}


def _state(path: Path, key: str | None = None) -> dict[str, torch.Tensor]:
    """A checkpoint's state dict (under ``key``). The release's .ckpt files are Lightning
    checkpoints and need pickle (weights_only=False): load only folders from the official hub."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    return state[key] if key else state


def _strip(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def load_weights(parts: Sam3dParts, folder: Path) -> None:
    """Load the folder's weights into the parts (strict: every parameter must match)."""
    generator = _state(folder / GENERATOR[1], "state_dict")
    parts.generator.load_state_dict(_strip(generator, GENERATOR_PREFIX))
    parts.embedder.load_state_dict(_strip(generator, EMBEDDER_PREFIX))
    parts.decoder.load_state_dict(_state(folder / DECODER[1]))
    if parts.encoder is not None:
        parts.encoder.load_state_dict(_state(folder / ENCODER[1]))


def in_float32(configs: dict[str, Any]) -> dict[str, Any]:
    """The configs with every network's fp16 storage switched off (backbone.dtype=float32)."""
    out = copy.deepcopy(configs)
    out["ss_generator"]["module"]["generator"]["backbone"]["reverse_fn"]["backbone"]["use_fp16"] = False
    for name in ("ss_decoder", "ss_encoder"):
        if name in out:
            out[name]["use_fp16"] = False
    return out


def camera_pointmap(pointmap: torch.Tensor, world_to_cam: torch.Tensor) -> torch.Tensor:
    """Canonical XYZ (3, H, W) -> camera coordinates in PyTorch3D axes (x left, y up, z
    forward), the frame SAM 3D's pointmaps are in; NaN stays NaN."""
    points = pointmap.reshape(3, -1)
    cam = world_to_cam[:3, :3].to(points) @ points + world_to_cam[:3, 3:].to(points)
    flip = torch.tensor([-1.0, -1.0, 1.0], dtype=points.dtype, device=points.device)[:, None]
    return (flip * cam).reshape(pointmap.shape)


class Sam3dBackbone(UpstreamBackbone):
    """SAM 3D's stage 1: the multi-modal flow transformer's shape velocity, its decoder and encoder."""

    name = "sam3d"

    def __init__(self, parts: Sam3dParts, device: str, dtype: torch.dtype):
        self.parts = parts
        self.flow = parts.generator.reverse_fn.backbone
        shape = self.flow.latent_mapping["shape"]
        L = round(shape.pos_emb.shape[0] ** (1 / 3))
        grid = L * 2 ** (len(parts.decoder.channels) - 1)
        super().__init__(L, shape.input_layer.in_features, grid, device, dtype,
                         [block.cross_attn["shape"] for block in self.flow.blocks])
        for module in (parts.generator, parts.embedder, parts.decoder, parts.encoder):
            if module is not None:
                module.to(self.device).eval().requires_grad_(False)
        self.pose = {name: (m.pos_emb.shape[0], m.input_layer.in_features)
                     for name, m in self.flow.latent_mapping.items() if name != "shape"}
        self.time_scale = float(parts.generator.time_scale)
        self.kwarg_names = [kw for _, info in parts.embedder.embedder_list for kw, _ in info]
        self.pointmap_kwargs = [kw for emb, info in parts.embedder.embedder_list
                                if type(emb).__name__ == "PointPatchEmbed" for kw, _ in info]
        pre = parts.preprocessor
        self.crop_only = dataclasses.replace(pre, img_mask_joint_transform=pre.img_mask_pointmap_joint_transform)

    def shape_velocity(self, shape: torch.Tensor, t: float, tokens: torch.Tensor) -> torch.Tensor:
        """The flow's shape output at t x time_scale with d = 0 and zero pose latents."""
        B = shape.shape[0]
        latents = {"shape": shape, **{k: shape.new_zeros(B, *dims) for k, dims in self.pose.items()}}
        time = torch.full((1,), t * self.time_scale, device=self.device)
        return self.flow(latents, time, tokens, d=torch.zeros(1, device=self.device))["shape"]

    def decode_grid(self, grid: torch.Tensor) -> torch.Tensor:
        """The sparse-structure decoder on the latent cube."""
        decoder = self.parts.decoder
        return decoder(decoder.flat_to_cube(grid) if decoder.reshape_input_to_cube else grid)

    def encode_grid(self, occupancy: torch.Tensor) -> torch.Tensor:
        """The encoder's posterior mean (its first positional argument is not the input)."""
        if self.parts.encoder is None:
            raise FileNotFoundError(f"the SAM 3D checkpoint folder has no {ENCODER[0]} / {ENCODER[1]}: "
                                    "encoding an occupancy grid (method=spacecontrol) needs them")
        return self.parts.encoder(x=occupancy)["mean"]

    def condition(self, views: ViewBatch) -> TokenCondition:
        """Each view through the release's preprocessor and condition embedder (once per sample)."""
        with torch.no_grad(), self.autocast(), _token_counts(self.parts.embedder.module_list) as counts:
            tokens = torch.cat([self._embed(views.index([b])) for b in range(len(views))]).float()
        if not torch.isfinite(tokens).all():
            raise ValueError("SAM 3D's conditioning tokens are not finite (check the views' images and pointmaps)")
        image = self.kwarg_names.index(IMAGE_KWARG)
        start = sum(counts[:image])
        return TokenCondition(tokens, slice(start + 1, start + counts[image]))

    def _inputs(self, view: ViewBatch) -> tuple[dict[str, torch.Tensor], bool]:
        """The embedder's inputs of one view and whether it has a pointmap. Without one, the
        release's crop transforms run on image and mask alone and the pointmap inputs are zeros
        (their tokens are dropped)."""
        rgb, mask = view.rgb[0].float(), view.mask[0].float()
        if not torch.isfinite(view.pointmap).any():
            inputs = self.crop_only._process_image_mask_pointmap_mess(rgb, mask, None)
            inputs.update({kw: torch.zeros_like(inputs["image"]) for kw in self.pointmap_kwargs})
            return {k: v[None].to(self.device) for k, v in inputs.items()}, False
        pointmap = camera_pointmap(view.pointmap[0].float(), view.world_to_cam[0].float())
        try:
            inputs = self.parts.preprocessor._process_image_mask_pointmap_mess(rgb, mask, pointmap)
        except ModuleNotFoundError as exc:
            raise UpstreamMissing(f"SAM 3D's pointmap normalisation needs `{exc.name}` ({GPU_DOC})") from exc
        return {k: v[None].to(self.device) for k, v in inputs.items()}, True

    def _embed(self, view: ViewBatch) -> torch.Tensor:
        inputs, has_pointmap = self._inputs(view)
        with self._dropped([] if has_pointmap else self.pointmap_kwargs):
            return self.parts.embedder(**inputs)

    @contextmanager
    def _dropped(self, names: list[str]):
        """Zero the tokens of these embedder inputs (the embedder's own forced modality drop)."""
        embedder = self.parts.embedder
        before = embedder.force_drop_modalities
        if names:
            embedder.force_drop_modalities = names
        try:
            yield
        finally:
            embedder.force_drop_modalities = before


@contextmanager
def _token_counts(embedders: nn.ModuleList):
    """Record the token count of every embedder call, in call order (the embedder's input order)."""
    counts: list[int] = []
    handles = [m.register_forward_hook(lambda module, args, out: counts.append(out.shape[1])) for m in embedders]
    try:
        yield counts
    finally:
        for handle in handles:
            handle.remove()
