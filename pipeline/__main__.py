"""`python -m pipeline`: one experiment (or, with -m / an ablation, a sweep of them).

Validates the composed config before any work, runs the stages through the cache, logs
the job to MLflow (a child of the sweep's parent run when there is one) and prints a
short summary with where the run is.
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.summary import aggregate, format_summary, per_object_csv, picture_sheet, trace_plot
from pipeline.validate import validate

KNOBS = ("method.name", "backbone.name", "dataset.name", "observability.name", "guidance.lambda_g",
         "guidance.lambda_f", "sampler.steps", "guidance.schedule", "seed", "guidance.reduction",
         "sampler.cfg_strength", "guidance.cooldown_start", "dataset.num_objects")


def knob_params(cfg: DictConfig) -> dict:
    """The chosen knobs logged as MLflow params (never the whole flattened config)."""
    params = {k: OmegaConf.select(cfg, k) for k in KNOBS}
    if OmegaConf.select(cfg, "ablation_row") is not None:
        params["ablation_row"] = cfg.ablation_row
    return params


def _job_name() -> str:
    """The run name: the job's own overrides (what distinguishes it within a sweep)."""
    overrides = [o for o in HydraConfig.get().overrides.task if not o.startswith(("tracking.", "hydra"))]
    return ",".join(overrides) or "default"


def _log_outputs(run, cfg: DictConfig, outcome, metrics: dict) -> None:
    from pipeline.cache import Cache

    run.log_metrics(metrics)
    run.set_tags({f"stage_key.{k}": v for k, v in outcome.keys.items()})
    run.log_text(per_object_csv(outcome.rows), "per_object.csv")
    if outcome.prior_rows:
        run.log_text(per_object_csv(outcome.prior_rows), "per_object_prior.csv")
    run.log_text(OmegaConf.to_yaml(cfg), "config.yaml")
    cache = Cache(cfg.paths.cache)
    score_key = outcome.keys.get("align_score") or outcome.keys.get("align_score_prior")
    prior_key = outcome.keys.get("align_score_prior")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("novel_views", "error_figure"):
            paths = [cache.entry_dir("align_score", score_key, e) / f"{name}.png" for e in outcome.entries["objects"]]
            sheet = picture_sheet(paths, Path(tmp) / f"{name}_sheet.png")
            if sheet:
                run.log_artifact(str(sheet), "figures")
        if prior_key and prior_key != score_key:
            paths = [cache.entry_dir("align_score", prior_key, e) / "novel_views.png" for e in outcome.entries["objects"]]
            sheet = picture_sheet(paths, Path(tmp) / "prior_novel_views_sheet.png")
            if sheet:
                run.log_artifact(str(sheet), "figures")
        render_key = outcome.keys["render_observations"]
        contact = [cache.entry_dir("render_observations", render_key, e) / "contact_sheet.png" for e in outcome.entries["objects"]]
        sheet = picture_sheet(contact, Path(tmp) / "observations_sheet.png")
        if sheet:
            run.log_artifact(str(sheet), "figures")
        if "guided_sample" in outcome.keys:
            entries = [cache.entry_dir("guided_sample", outcome.keys["guided_sample"], e) for e in outcome.entries["objects"]]
            plot = trace_plot([json.loads((e / "trace.json").read_text()) for e in entries], Path(tmp) / "guidance_trace.png")
            if plot:
                run.log_artifact(str(plot), "figures")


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


def run_job(cfg: DictConfig) -> dict:
    """Validate, run, track; returns the aggregate metrics."""
    import signal

    import torch

    from pipeline.runner import Runner
    from pipeline.callbacks import job_parent_run
    from pipeline.tracking import JobRun, resolve_tracking_uri

    validate(cfg)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    torch.set_num_threads(cfg.threads)
    runner = Runner(cfg)
    name = _job_name()
    parent = job_parent_run()
    uri = (parent or {}).get("uri") or resolve_tracking_uri(cfg.tracking.uri)
    experiment = (parent or {}).get("experiment") or cfg.tracking.experiment
    run = None
    if cfg.tracking.enabled:
        run = JobRun(uri, experiment, name, params=knob_params(cfg), tags={"obsguide.kind": "job"},
                     parent_run_id=parent["run_id"] if parent else None).start()
    try:
        _raise_if_interrupted()
        outcome = runner.run()
        _raise_if_interrupted()
        outcome.entries["objects"] = [o.entry for o in runner.objects]
        metrics = aggregate(outcome.rows) | aggregate(outcome.prior_rows, "prior_")
        metrics.update({f"computed.{k}": float(v) for k, v in outcome.computed.items()})
        note = _perceptual_note(cfg)
        if run is not None:
            _log_outputs(run, cfg, outcome, metrics)
            run.set_tags({"obsguide.perceptual_note": note})
            _raise_if_interrupted()
            run.end("FINISHED")
    except BaseException as exc:
        if run is not None:
            run.end("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        raise
    print(format_summary(metrics, note))
    if run is not None:
        print(f"MLflow run {run.run_id} in experiment '{experiment}' at {uri}")
    return metrics


def _perceptual_note(cfg: DictConfig) -> str:
    from pipeline.runner import _perceptual

    return _perceptual(cfg.score.perceptual.net, cfg.score.perceptual.fallback_net).describe()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float | None:
    """Hydra entry point; returns the mean CD (for sweepers that optimise)."""
    try:
        metrics = run_job(cfg)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise
    return metrics.get("cd")


if __name__ == "__main__":
    main()
