"""The GPU backbones' specs, where ``conf/backbone/{sam3d,trellis}.yaml`` name them: SAM 3D
Objects (``stages/backbones/sam3d``) and TRELLIS (``stages/backbones/trellis``). Importing
this module imports neither upstream package; ``check()`` and ``load()`` do (docs/gpu.md)."""
from stages.backbones.sam3d.spec import Sam3dSpec
from stages.backbones.trellis.spec import TrellisSpec

__all__ = ["Sam3dSpec", "TrellisSpec"]
