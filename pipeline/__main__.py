"""`python -m pipeline`: one experiment (or, with -m / an ablation, a sweep of them).

Validates the composed config before any work, runs the stages through the cache, logs
the job to MLflow (a child of the sweep's parent run when there is one) and prints a
short summary with where the run is.
"""
from __future__ import annotations

import contextlib
import sys
from typing import TYPE_CHECKING

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from pipeline.config import peak_memory_mib  # importing pipeline.config registers ${repo_root:}
from pipeline.summary import aggregate, format_summary, observation_line, observation_totals, seconds_line
from pipeline.sweeps import job_name, job_values, param_key
from pipeline.validate import bad_input_exits

if TYPE_CHECKING:
    from pipeline.experiment import Experiment

KNOBS = ("method.name", "backbone.name", "dataset.name", "observability.name", "guidance.lambda_g",
         "guidance.likelihood", "guidance.through_network", "score.num_points", "render.novel_views", "render.novel_min_angle",
         "guidance.lambda_f", "sampler.steps", "guidance.schedule", "seed", "guidance.reduction",
         "sampler.cfg_strength", "guidance.cooldown_start", "dataset.num_objects", "sampler.ensemble")


def knob_params(cfg: DictConfig, swept: dict[str, str]) -> dict:
    """The chosen knobs logged as MLflow params (never the whole flattened config), and the
    job's values of its sweep's swept keys (see pipeline.sweeps.param_key)."""
    params = {k: OmegaConf.select(cfg, k) for k in KNOBS}
    if OmegaConf.select(cfg, "ablation_row") is not None:
        params["ablation_row"] = cfg.ablation_row
    params.update({param_key(k): v for k, v in swept.items()})
    return params


_INTERRUPTS: list[int] = []


def _interrupt(signum, frame) -> None:
    """SIGINT (Ctrl-C) and SIGTERM (schedulers, preemption) end the job, its run marked KILLED.

    The signal is also recorded, because a library can turn the KeyboardInterrupt into its
    own error and swallow it (SQLite reports an interrupted query as OperationalError); the
    job checks the record before it reports success.
    """
    _INTERRUPTS.append(signum)
    raise KeyboardInterrupt(f"signal {signum}")


def _raise_if_interrupted() -> None:
    if _INTERRUPTS:
        raise KeyboardInterrupt(f"signal {_INTERRUPTS[0]} received during the job")


def run_job(cfg: DictConfig, experiment: Experiment | None = None) -> dict:
    """Validate (unless ``experiment`` is given, already validated), run, track; returns the
    aggregate metrics."""
    import signal

    import torch

    from pipeline.callbacks import job_parent_run
    from pipeline.experiment import Experiment
    from pipeline.run_logging import log_experiment, log_shapes, shapes_line
    from pipeline.tracking import JobRun, check_tracking_uri, resolve_tracking_uri, ui_hint

    experiment = experiment or Experiment(cfg)
    parent = job_parent_run()
    uri = (parent or {}).get("uri") or resolve_tracking_uri(cfg.tracking.uri, cfg.paths.outputs)
    if cfg.tracking.enabled:
        check_tracking_uri(uri)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    torch.set_num_threads(cfg.threads)
    task = list(HydraConfig.get().overrides.task)
    swept = (parent or {}).get("swept")
    name = job_name(task, swept)
    experiment_name = (parent or {}).get("experiment") or cfg.tracking.experiment
    run = None
    if cfg.tracking.enabled:
        run = JobRun(uri, experiment_name, name, params=knob_params(cfg, job_values(task, swept or [])),
                     tags={"obsguide.kind": "job"},
                     parent_run_id=parent["run_id"] if parent else None).start()
    figures: list[str] = []
    meshes: list[str] = []
    try:
        _raise_if_interrupted()
        outcome = experiment.run()
        _raise_if_interrupted()
        metrics = aggregate(outcome.rows) | aggregate(outcome.prior_rows, "prior_")
        metrics.update({f"computed.{k}": float(v) for k, v in outcome.computed.items()})
        metrics.update({f"seconds.{k}": v for k, v in outcome.seconds.items()})
        metrics.update(observation_totals(experiment.observation_counts))
        note = _perceptual_note(experiment)
        if run is not None:
            figures = log_experiment(run, experiment, outcome, metrics)
            meshes = log_shapes(run, experiment)
            run.log_metrics({"peak_memory_mib": peak_memory_mib()})
            run.set_tags({"obsguide.perceptual_note": note})
            _raise_if_interrupted()
            run.end("FINISHED")
    except BaseException as exc:
        if run is not None:
            run.end("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        raise
    print(format_summary(metrics, note))
    if experiment.observation_counts:
        print(observation_line(experiment.observation_counts))
    if spent := seconds_line(outcome.seconds):
        print(spent)
    print(f"peak memory: {peak_memory_mib():,.0f} MiB resident (this process so far)")
    if run is not None:
        print(f"MLflow run {run.run_id} in experiment '{experiment_name}' at {uri}")
        print(f"compare runs: {ui_hint(uri, run.experiment_id)}")
        if figures:
            print("figures logged: " + ", ".join(figures))
    if where := shapes_line(experiment, meshes):
        print(where)
    return metrics


def _perceptual_note(experiment) -> str:
    """What the perceptual metric is ('' when no node of the graph scores one); builds no network."""
    from stages import align_score
    from stages.metrics.perceptual import describe_perceptual

    if not any(node.module is align_score for node in experiment.graph.nodes):
        return ""
    return describe_perceptual(experiment.cfg.score.perceptual.net)


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns the mean CD (for sweepers that optimise). A single run's
    refused input ends it with one `error:` line and exit 2, as the other entry points do (a
    sweep's jobs are validated before the first runs, and a job's failure is the sweep's)."""
    from pipeline.experiment import Experiment

    with bad_input_exits() if HydraConfig.get().mode == RunMode.RUN else contextlib.nullcontext():
        experiment = Experiment(cfg)
    try:
        metrics = run_job(cfg, experiment)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print("error: " + "\n".join([str(exc), *getattr(exc, "__notes__", [])]), file=sys.stderr)
        raise
    return metrics.get("cd")


if __name__ == "__main__":
    main()
