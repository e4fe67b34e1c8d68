"""Resuming a guided trajectory from a run that took the same first steps.

A guided trajectory's state after k steps depends on the noise, the observations, the
model, the sampler's grid and the guidance settings, but on the weight schedule only
through the k weights lambda_g * schedule(t_i) of the steps taken, and not at all on the
final projection, which runs after the loop. Runs that differ only there share a prefix:
Table 2's rows 4 and 5 (a constant weight, then a cooldown from t = 0.7, which on the
rescaled 200-step grid is step 176), a sweep over cooldown starts, a sweep over final
projection steps. Each object's state is saved at milestones (every ``sampler.checkpoints``-th
of the steps, and the loop's end) with its guidance trace so far; a later run resumes from
the latest milestone that every object of its batch shares. The latent and the trace are
those computed from the noise, bit for bit when the batch holds the same objects (a
different batch differs by float rounding, as it would from the noise).
"""
from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from stages.backbones.base import Latent
from stages.methods.guided import GuidanceTrace
from stages.methods.sampler import StepHook

SCHEDULE_READS = ("guidance.lambda_g", "guidance.schedule", "guidance.schedules", "guidance.cooldown_start",
                  "guidance.cooldown_shape", "guidance.cooldown_end", "guidance.posterior_max")
"""Reads that reach the trajectory only through the step weights (which the digest holds instead)."""
AFTER_LOOP_READS = ("guidance.final_steps", "guidance.final_lr")
"""Reads of the final projection, which runs after the last checkpoint."""
ENSEMBLE_READS = ("sampler.ensemble",)
"""The ensemble's size: each member's trajectory is its own, named by its entry (its noise)."""
SHARED_FIELDS = ("t", "weight")
PER_OBJECT_FIELDS = ("energy", "occupancy", "free", "grad_norm", "velocity_norm", "fallback")


def milestones(steps: int, count: int) -> list[int]:
    """Grid indices whose states are saved: every ``steps // count`` steps (at least 1) and the
    loop's end; none when ``count`` is 0."""
    if count < 0:
        raise ValueError(f"sampler.checkpoints must be >= 0, got {count}")
    if count == 0:
        return []
    every = max(1, steps // count)
    return sorted(set(range(every, steps, every)) | {steps})


class PartialResults(Protocol):
    """A node's store of partial results (the executor gives one, `pipeline.checkpoints`)."""

    def digest(self, entry: str, independent: Iterable[str], depends_on: Mapping[str, Any]) -> str:
        """The identity of object ``entry``'s partial result: the node's key without the reads
        ``independent`` of it, with ``depends_on`` instead."""

    def find(self, digest: str) -> Path | None:
        """The saved folder of ``digest``, or None."""

    def save(self, digest: str, write: Callable[[Path], None]) -> Path:
        """Save ``write(folder)`` as ``digest``, atomically."""


@dataclass(frozen=True)
class TrajectoryStore:
    """Where a batch's trajectory checkpoints live: the node's store and the objects' folder
    names, in batch order."""

    store: PartialResults
    entries: list[str]


class TrajectoryCheckpoints:
    """Save and find one batch's states at the milestones of a trajectory whose steps have
    ``weights`` (one per step)."""

    def __init__(self, where: TrajectoryStore, weights: list[float], saved_at: list[int]) -> None:
        """Bind the batch's store to its step weights and milestones."""
        self.where, self.weights, self.saved_at = where, [float(w) for w in weights], saved_at

    def _digest(self, b: int, step: int) -> str:
        partial = {"trajectory_step": step, "weights": self.weights[:step]}
        return self.where.store.digest(self.where.entries[b], SCHEDULE_READS + AFTER_LOOP_READS + ENSEMBLE_READS, partial)

    def _folders(self, step: int) -> list[Path] | None:
        folders = [self.where.store.find(self._digest(b, step)) for b in range(len(self.where.entries))]
        return folders if all(folder is not None for folder in folders) else None

    def resume(self, trace: GuidanceTrace, noise: torch.Tensor) -> tuple[int, torch.Tensor] | None:
        """The latest milestone every object has, as (step, latents shaped like ``noise``), its
        trace so far put into ``trace``; None when there is none. A checkpoint that does not
        read back as saved is warned about and passed over."""
        for step in reversed(self.saved_at):
            folders = self._folders(step)
            if folders is None:
                continue
            try:
                latents = torch.from_numpy(np.stack([np.load(f / "latent.npy") for f in folders]))
                rows = [np.load(f / "trace.npy") for f in folders]
            except (OSError, ValueError) as exc:
                warnings.warn(f"trajectory checkpoint at step {step} unreadable ({exc}); passed over", stacklevel=2)
                continue
            if latents.shape != noise.shape or any(r.shape != (step, len(SHARED_FIELDS) + len(PER_OBJECT_FIELDS))
                                                   for r in rows):
                warnings.warn(f"trajectory checkpoint at step {step} has the wrong shape; passed over", stacklevel=2)
                continue
            trace.steps = [_step_record(rows, i) for i in range(step)]
            trace.nonfinite_fallbacks = sum(int(r[:, -1].sum()) for r in rows)
            return step, latents.to(noise.dtype)
        return None

    def saver(self, trace: GuidanceTrace) -> StepHook:
        """The sampler's ``after_step`` hook: at a milestone, each object's latent and trace."""
        def save(step: int, x: Latent) -> None:
            if step not in self.saved_at or len(trace.steps) != step:
                return
            shape = x["shape"].detach().cpu().numpy()
            for b in range(len(self.where.entries)):
                rows = _trace_rows(trace, b)
                self.where.store.save(self._digest(b, step),
                                      lambda tmp, z=shape[b], r=rows: _write_state(tmp, z, r))
        return save


def _trace_rows(trace: GuidanceTrace, b: int) -> np.ndarray:
    """Object b's trace as float64 rows (t, weight, then PER_OBJECT_FIELDS), exact for its floats."""
    return np.array([[s[k] for k in SHARED_FIELDS] + [float(s[k][b]) for k in PER_OBJECT_FIELDS]
                     for s in trace.steps], dtype=np.float64).reshape(len(trace.steps), -1)


def _step_record(rows: list[np.ndarray], i: int) -> dict:
    """Step i of a batch's trace rebuilt from each object's rows (as GuidanceTrace records it)."""
    record = {k: float(rows[0][i, j]) for j, k in enumerate(SHARED_FIELDS)}
    for j, k in enumerate(PER_OBJECT_FIELDS, start=len(SHARED_FIELDS)):
        values = [float(r[i, j]) for r in rows]
        record[k] = [bool(v) for v in values] if k == "fallback" else values
    return record


def _write_state(folder: Path, latent: np.ndarray, rows: np.ndarray) -> None:
    np.save(folder / "latent.npy", latent)
    np.save(folder / "trace.npy", rows)
