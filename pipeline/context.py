"""What a stage's `compute` may use besides its inputs: the (node's) config and shared, lazily
built resources (the backbone, the perceptual metric), so a fully cached run builds none."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Callable

from omegaconf import DictConfig

from pipeline.checkpoints import Checkpoints

if TYPE_CHECKING:
    from stages.backbones.base import Backbone


@dataclass
class Context:
    """The config a node computes under, a progress switch, and resources shared by all nodes.

    `resource(name, build)` returns the object built once per name and process: nodes of one
    run (and runs of one process) share a loaded backbone. `checkpoints` is the computing
    node's store of partial results (`pipeline.checkpoints`; None outside an executor).
    """

    cfg: DictConfig
    progress: bool = True
    resources: dict[str, Any] = field(default_factory=dict)
    checkpoints: Checkpoints | None = None

    def resource(self, name: str, build: Callable[[], Any]) -> Any:
        """The shared object called ``name``, built by ``build`` on first use."""
        if name not in self.resources:
            self.resources[name] = build()
        return self.resources[name]

    def for_node(self, cfg: DictConfig, checkpoints: Checkpoints) -> "Context":
        """The same resources under a node's config (which may replace some values), with that
        node's checkpoint store."""
        return replace(self, cfg=cfg, checkpoints=checkpoints)

    @property
    def backbone(self) -> Backbone:
        """The configured backbone, loaded on first use."""
        from hydra.utils import instantiate

        spec = self.cfg.backbone
        return self.resource(f"backbone:{spec.name}:{spec.fingerprint}:{spec.device}", lambda: instantiate(spec).load())
