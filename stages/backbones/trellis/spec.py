"""How ``backbone=trellis`` is built: checks before any work, the checkpoint folder or the tiny
test instance, the upstream package imported only here."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import ClassVar

import torch

from stages.backbones.base import DTYPES
from stages.backbones.trellis.backbone import (DECODER, FLOW, PIPELINE, TrellisBackbone, TrellisParts, build_model,
                                               load_parts)
from stages.backbones.upstream import UpstreamSpec, import_upstream, rerandomise_zero_layers

PACKAGE = "trellis"
# Its package __init__ imports the pipelines (rembg), renderers and representations: skipped.
SKIP_INIT = ("trellis",)
MODULES = ("trellis.models.sparse_structure_flow", "trellis.models.sparse_structure_vae")
TINY_SEED = 0


@dataclass
class TrellisSpec(UpstreamSpec):
    """TRELLIS' sparse-structure stage (microsoft/TRELLIS, TRELLIS-image-large).

    Fields: those of :class:`~stages.backbones.upstream.UpstreamSpec`; ``weights`` is the
    TRELLIS-image-large folder (pipeline.json, ckpts/ss_flow_img_dit_L_16l8_fp16 and
    ckpts/ss_dec_conv3d_16l8_fp16 .json/.safetensors, ckpts/ss_enc_conv3d_16l8_fp16 where
    present), plus
        dinov2_repo: torch.hub repository (or local clone, with its hub cache) of the DINOv2
            image encoder that pipeline.json names.
    """

    name: str = "trellis"
    dinov2_repo: str = "facebookresearch/dinov2"

    required_files: ClassVar[tuple[str, ...]] = (PIPELINE, f"{FLOW}.json", f"{FLOW}.safetensors",
                                                 f"{DECODER}.json", f"{DECODER}.safetensors")
    folder_doc: ClassVar[str] = "the TRELLIS-image-large model folder, docs/gpu.md"

    def other_backbone(self, folder: Path) -> str | None:
        """SAM 3D's folders hold pipeline.yaml and ss_generator.yaml."""
        return "sam3d" if (folder / "pipeline.yaml").is_file() or (folder / "ss_generator.yaml").is_file() else None

    def import_modules(self) -> list[ModuleType]:
        """The sparse-structure modules."""
        return import_upstream(PACKAGE, MODULES, SKIP_INIT)

    def load(self) -> TrellisBackbone:
        """The checkpoint folder's model, or the tiny random test instance, on ``device``."""
        self.import_modules()
        float32 = self.dtype == "float32"
        parts = self._tiny_parts() if self.tiny_test_model else load_parts(self.folder, self.dinov2_repo, float32)
        return self.checked(TrellisBackbone(parts, self.device, DTYPES[self.dtype]))

    def _tiny_parts(self) -> TrellisParts:
        from stages.backbones.trellis import tiny

        with torch.random.fork_rng():
            torch.manual_seed(TINY_SEED)
            models = {role: build_model(config, role, True) for role, config in tiny.configs().items()}
            for model in models.values():
                rerandomise_zero_layers(model)
            return TrellisParts(models["flow"], models["decoder"], models["encoder"], tiny.image_encoder())
