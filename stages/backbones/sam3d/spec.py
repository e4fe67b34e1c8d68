"""How ``backbone=sam3d`` is built: checks before any work, the checkpoint folder or the tiny
test instance, the upstream package imported only here."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import ClassVar

import torch

from stages.backbones.base import DTYPES
from stages.backbones.sam3d.backbone import (DECODER, GENERATOR, PIPELINE, Sam3dBackbone, build_parts, in_float32,
                                             load_weights, read_configs)
from stages.backbones.upstream import UpstreamSpec, import_upstream, rerandomise_zero_layers

PACKAGE = "sam3d_objects"
# Its models package __init__ imports the stage-2 sparse modules (spconv): skipped.
SKIP_INIT = ("sam3d_objects.model.backbone.tdfy_dit.models",)
MODULES = tuple(f"sam3d_objects.{name}" for name in (
    "model.backbone.tdfy_dit.models.mot_sparse_structure_flow", "model.backbone.tdfy_dit.models.mm_latent",
    "model.backbone.tdfy_dit.models.sparse_structure_vae", "model.backbone.generator.shortcut.model",
    "model.backbone.generator.classifier_free_guidance", "model.backbone.dit.embedder.embedder_fuser",
    "model.backbone.dit.embedder.dino", "model.backbone.dit.embedder.pointmap",
    "data.dataset.tdfy.preprocessor", "data.dataset.tdfy.img_and_mask_transforms"))
TINY_SEED = 0


@dataclass
class Sam3dSpec(UpstreamSpec):
    """SAM 3D Objects' geometry stage (facebookresearch/sam-3d-objects).

    Fields: those of :class:`~stages.backbones.upstream.UpstreamSpec`; ``weights`` is the
    release's ``checkpoints/hf`` folder (pipeline.yaml, ss_generator.yaml/.ckpt,
    ss_decoder.yaml/.ckpt, and ss_encoder.yaml/.ckpt where the folder has them).
    """

    name: str = "sam3d"

    required_files: ClassVar[tuple[str, ...]] = (PIPELINE, *GENERATOR, *DECODER)
    folder_doc: ClassVar[str] = "the checkpoints/hf folder of the SAM 3D Objects release, docs/gpu.md"

    def other_backbone(self, folder: Path) -> str | None:
        """TRELLIS' folders hold pipeline.json."""
        return "trellis" if (folder / "pipeline.json").is_file() else None

    def import_modules(self) -> list[ModuleType]:
        """The geometry-stage modules (the upstream's own notebook sets LIDRA_SKIP_INIT too)."""
        os.environ.setdefault("LIDRA_SKIP_INIT", "true")
        return import_upstream(PACKAGE, MODULES, SKIP_INIT)

    def load(self) -> Sam3dBackbone:
        """The checkpoint folder's model, or the tiny random test instance, on ``device``."""
        self.import_modules()
        if self.tiny_test_model:
            return self.checked(Sam3dBackbone(self._tiny_parts(), self.device, DTYPES[self.dtype]))
        configs = read_configs(self.folder)
        parts = build_parts(in_float32(configs) if self.dtype == "float32" else configs, str(self.folder))
        load_weights(parts, self.folder)
        return self.checked(Sam3dBackbone(parts, self.device, DTYPES[self.dtype]))

    def _tiny_parts(self):
        from stages.backbones.sam3d import tiny

        with torch.random.fork_rng():
            torch.manual_seed(TINY_SEED)
            parts = build_parts(tiny.configs(), "the tiny test configs")
            for module in (parts.generator, parts.decoder, parts.encoder):
                rerandomise_zero_layers(module)
        return parts
