"""SAM 3D and TRELLIS (GPU only, optional): their specs fail at once, before any work, with
what is missing, so no run silently falls back to another model."""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from typing import ClassVar

import torch

from stages.backbones.base import Backbone, BackboneSpec


@dataclass
class UpstreamSpec(BackboneSpec):
    """A backbone provided by an upstream package (see the README's GPU section).

    Fields: those of :class:`BackboneSpec`; ``weights`` is the checkpoint folder.
    """

    package: ClassVar[str] = ""

    def missing(self) -> list[str]:
        """What this machine lacks to run the backbone."""
        missing = []
        if importlib.util.find_spec(self.package) is None:
            missing.append(f"the upstream package `{self.package}` (README: GPU backbones)")
        if not torch.cuda.is_available():
            missing.append("a CUDA GPU")
        missing.append("the adapter itself (not implemented in this version)")
        return missing

    def check(self) -> None:
        """Fail naming everything that is missing."""
        raise RuntimeError(f"backbone={self.name} cannot run here: missing {'; '.join(self.missing())}")

    def weights_fingerprint(self) -> str:
        """The configured checkpoint location (its content is not hashed)."""
        return f"{self.name}:{self.weights}"

    def load(self) -> Backbone:
        """Never reached: check() refuses first."""
        self.check()
        raise AssertionError("unreachable")


@dataclass
class Sam3dSpec(UpstreamSpec):
    """SAM 3D Objects' geometry stage (facebookresearch/sam-3d-objects)."""

    package: ClassVar[str] = "sam3d_objects"


@dataclass
class TrellisSpec(UpstreamSpec):
    """TRELLIS' sparse-structure stage (microsoft/TRELLIS)."""

    package: ClassVar[str] = "trellis"
