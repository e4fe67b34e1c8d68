"""Stage "sample": shape latents of the configured method for a batch of objects.

Its reads depend on the method (`Method.reads`): a baseline's key holds no guidance setting
(a lambda sweep never re-runs MV-SAM3D) and single-view methods that ignore the observation
do not depend on the observability level. The prior's branch of an experiment is this stage
again with the baseline method, so a run of `method=prior` reuses those entries.

With ``sampler.ensemble`` = K > 1 every object is sampled K times, from its own noise (member
0, the single sample's) and K - 1 further noises; the decode stage averages their occupancy
probabilities. Member 0 stays in ``latent.npy``, the others go to ``members.npy``, and the key
reads ``sampler.ensemble`` only when it is above 1, so single-sample entries are unchanged.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from hydra.utils import instantiate
from omegaconf import DictConfig

from pipeline.stage import Stage
from stages.inputs import member_inputs, object_inputs

if TYPE_CHECKING:
    from pipeline.context import Context

BASE_READS = ("method", "backbone._target_", "backbone.name", "backbone.fingerprint", "backbone.grid_resolution",
              "sampler.rescale_t", "sampler.cfg_strength", "sampler.cfg_interval", "seed")


MEMBERS_FILE = "members.npy"


@dataclass
class Sample:
    """One object's final shape tokens (L^3, C), its guidance trace and how many views conditioned
    it; with an ensemble, the further members' tokens (K - 1, L^3, C) and member 0's trace."""

    latent: np.ndarray
    trace: dict
    views_used: int
    members: np.ndarray | None = None

    @property
    def latents(self) -> np.ndarray:
        """Every member's tokens, member 0 first: (K, L^3, C)."""
        return self.latent[None] if self.members is None else np.concatenate([self.latent[None], self.members])


def ensemble_size(cfg: DictConfig) -> int:
    """How many samples each object gets (``sampler.ensemble``; 1 = the paper's single sample)."""
    return int(cfg.sampler.ensemble)


def stage(cfg: DictConfig) -> Stage:
    """The declaration under the configured method."""
    method = instantiate(cfg.method)
    ensemble = ensemble_size(cfg) > 1
    reads = (BASE_READS + (("sampler.steps",) if method.uses_steps() else ()) + method.reads(cfg)
             + (("sampler.ensemble",) if ensemble else ()))
    needs = ("render_observations", "observations") if method.uses_likelihood else ("render_observations",)
    return Stage(name="sample", version=1, reads=reads, needs=needs,
                 writes=("latent.npy", "trace.json", "views_used.json") + ((MEMBERS_FILE,) if ensemble else ()),
                 batch="backbone.batch_size",
                 doc="Shape latents of the configured method (ours, a baseline, or the prior's branch).")


def _needs_rays(method, counted) -> bool:
    """Whether the method needs the rays themselves: a method that only scores them with the
    likelihood reads the observations stage's counts instead (building a batch's rays costs
    about 0.4 s and 16 MB per object at five views)."""
    return method.uses_rays and not (method.uses_likelihood and counted is not None)


def _trajectory(method, ctx, objects: list, member: int) -> dict:
    """The batch's trajectory checkpoints for a guided method (``sampler.checkpoints`` > 0):
    runs that share the first steps of a trajectory compute them once (stages/methods/resume.py).
    An ensemble member's trajectory is named after its object and number (member 0 as the
    single sample's, which it equals)."""
    if not method.resumable or ctx.checkpoints is None or not ctx.cfg.sampler.checkpoints:
        return {}
    from stages.methods.resume import TrajectoryStore

    suffix = f"#member{member}" if member else ""
    return {"trajectory": TrajectoryStore(ctx.checkpoints, [spec.entry + suffix for spec in objects])}


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Sample the batch; a non-finite latent is an error (nothing of the batch is cached)."""
    cfg, backbone = ctx.cfg, ctx.backbone
    method = instantiate(cfg.method)
    counted = upstream.get("observations", [None] * len(objects))
    inputs = [object_inputs(cfg, spec.object_id, views, backbone, method.num_views(cfg), _needs_rays(method, obs), obs)
              for spec, views, obs in zip(objects, upstream["render_observations"], counted)]
    members, traces = [], None
    for member in range(ensemble_size(cfg)):
        batch = [member_inputs(inp, backbone, cfg.seed, spec.object_id, member) for inp, spec in zip(inputs, objects)]
        latents, member_traces = method.sample(backbone, batch, cfg, ctx.progress,
                                               **_trajectory(method, ctx, objects, member))
        members.append(latents.numpy())
        if member == 0:
            traces = member_traces
    stacked = np.stack(members, axis=1)
    bad = [spec.object_id for spec, z in zip(objects, stacked) if not np.isfinite(z).all()]
    if bad:
        raise ValueError(f"method {method.name} produced non-finite latents for {bad}; "
                                 "check the guidance weights (guidance.lambda_g, guidance.lambda_f)")
    for inp, latents, trace, out in zip(inputs, stacked, traces, out_dirs):
        np.save(out / "latent.npy", latents[0])
        if len(latents) > 1:
            np.save(out / MEMBERS_FILE, latents[1:])
        (out / "trace.json").write_text(json.dumps(trace))
        (out / "views_used.json").write_text(json.dumps(len(inp.cameras)))


def load(entry: Path) -> Sample:
    """Read an entry back (its further ensemble members where it has them)."""
    members = np.load(entry / MEMBERS_FILE) if (entry / MEMBERS_FILE).exists() else None
    return Sample(np.load(entry / "latent.npy"), json.loads((entry / "trace.json").read_text()),
                  int(json.loads((entry / "views_used.json").read_text())), members)


def run_figures(samples: list[Sample], out_dir: Path) -> list[Path]:
    """The guidance trace of the run (energy terms, gradient and velocity norms against t)."""
    from stages.metrics.figures import trace_plot

    plot = trace_plot([s.trace for s in samples], out_dir / "guidance_trace.png")
    return [plot] if plot else []
