"""Stage "guided sample": the selected method's sample (guided or a baseline).

Declared reads depend on the method, so a baseline's key never contains guidance
settings (a lambda sweep does not re-run MV-SAM3D) and single-view methods that ignore
the observation do not depend on the observability level. Methods that use the rays
depend on the user's observation files (their content hash) when they are the source.
"""
from __future__ import annotations

from omegaconf import DictConfig

from pipeline.stage import Stage

BASE_READS = ("method", "backbone.name", "backbone.fingerprint", "backbone.grid_resolution",
              "sampler.rescale_t", "sampler.cfg_strength", "sampler.cfg_interval", "seed")


def stage_for(cfg: DictConfig) -> Stage:
    """The stage declaration for the configured method."""
    m = cfg.method
    reads = list(BASE_READS)
    if m.init != "latent":
        reads.append("sampler.steps")
    if m.guided or m.multiview or m.init == "latent":
        reads.append("observability.num_views")
    if (m.guided or m.init == "latent") and cfg.observations.source == "files":
        reads += ["observations.source", "observations.content_sha256"]
    if m.guided:
        reads.append("guidance")
    if m.multiview:
        reads.append("backbone.attention_layer")
    return Stage(name="guided_sample", version=1, reads=tuple(reads), needs=("render_observations",),
                 writes=("latent.npy", "trace.json", "views_used.json"),
                 doc="Samples of the configured method (ours, ours_mv or a Table 1 baseline).")
