"""Stage "sample prior": the backbone alone from the first selected view (paired noise).

Its key reads no guidance, method or observability setting, so lambda sweeps, method
comparisons and observability levels all reuse the same prior samples.
"""
from __future__ import annotations

from pipeline.stage import Stage

STAGE = Stage(
    name="sample_prior", version=1,
    reads=("backbone.name", "backbone.fingerprint", "backbone.grid_resolution", "sampler.steps",
           "sampler.rescale_t", "sampler.cfg_strength", "sampler.cfg_interval", "seed"),
    needs=("render_observations",),
    writes=("latent.npy", "trace.json", "views_used.json"),
    doc="Unguided samples of the prior conditioned on view 0 (image + mask).")
