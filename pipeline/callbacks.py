"""Hydra callbacks of a multirun: one validates every job before the first runs, one opens an
MLflow parent run and closes it with a summary.

Configure them under `hydra.callbacks` (in this order):

    hydra:
      callbacks:
        validate:
          _target_: pipeline.callbacks.ValidateSweepCallback
        mlflow:
          _target_: pipeline.callbacks.MlflowSweepCallback
          experiment: obsguide

Hydra calls on_multirun_start/on_multirun_end in the launching process, before the first job and
after the last (basic, joblib and submitit launchers alike); jobs find the parent through
`job_parent_run()`. on_job_start/on_job_end run in the job processes and are not used.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import sys
from pathlib import Path
from typing import Any

from hydra import compose
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pipeline.sweeps import (SEED_KEY, comparison_plot, comparison_rows, rows_csv, rows_markdown, seed_means, swept_keys,
                             sweep_description, sweep_jobs, sweep_name)
from pipeline.validate import ConfigError, validate
from pipeline.tracking import (
    PARENT_RUN_ENV,
    TAG_DESCRIPTION,
    JobRun,
    find_child_runs,
    mark_stale_runs,
    read_parent_run,
    resolve_tracking_uri,
    write_parent_run,
)

_log = logging.getLogger(__name__)


def job_parent_run() -> dict[str, str | None] | None:
    """Inside a Hydra job: the parent run of its multirun ({"run_id", "experiment", "uri"}), or None.

    None outside Hydra and in single runs, where a leftover sweep dir must not adopt the run.
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return None
    hydra_cfg = HydraConfig.get()
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return None
    return read_parent_run(hydra_cfg.sweep.dir)


def _summary_csv(runs: list[Any]) -> str:
    """One row per child run: id, name, status and its latest value of every metric."""
    metrics = sorted({name for run in runs for name in run.data.metrics})
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["run_id", "run_name", "status", *metrics])
    for run in runs:
        values = [run.data.metrics.get(name, "") for name in metrics]
        writer.writerow([run.info.run_id, run.info.run_name, run.info.status, *values])
    return out.getvalue()


def _log_comparison(parent: JobRun, children: list[Any]) -> None:
    """The parent's comparison of its children: comparison.{csv,md}, an MLflow table and
    comparison_cd.png (CD against each swept key); a sweep over ``seed`` also by_setting.{csv,md}
    (each setting's mean and spread over its seeds), and its plot shows those means."""
    import tempfile

    keys = getattr(parent, "swept", [])
    rows = comparison_rows(children, keys)
    if not rows:
        return
    parent.log_text(rows_csv(rows), "comparison/comparison.csv")
    parent.log_text(rows_markdown(rows, f"{parent.run_name}: one row per run"), "comparison/comparison.md")
    columns = list(dict.fromkeys(c for r in rows for c in r))
    parent.log_table({c: [r.get(c) for r in rows] for c in columns}, "comparison/comparison_table.json")
    plotted, plot_keys = rows, keys
    if any(k.lstrip("+~") == SEED_KEY for k in keys):
        plotted, plot_keys = seed_means(rows, keys), [k for k in keys if k.lstrip("+~") != SEED_KEY]
        parent.log_text(rows_csv(plotted), "comparison/by_setting.csv")
        parent.log_text(rows_markdown(plotted, f"{parent.run_name}: one row per setting, mean ± sample standard "
                                               "deviation over its finished benchmark seeds"),
                        "comparison/by_setting.md")
    with tempfile.TemporaryDirectory() as tmp:
        plot = comparison_plot(plotted, plot_keys, Path(tmp) / "comparison_cd.png")
        if plot:
            parent.log_artifact(str(plot), "comparison")


BASIC_SWEEPER = "hydra._internal.core_plugins.basic_sweeper.BasicSweeper"


class ValidateSweepCallback(Callback):
    """Validate every job's config (`pipeline.validate`) before the first job of a multirun runs.

    Hydra's basic sweeper only checks that each job composes, so a bad value in a later job
    (``guidance.lambda_g=512,-1``) surfaced when that job started, after the earlier ones had
    run, and stopped the rest. A refused sweep exits with code 2 naming the job and the key;
    Hydra turns a callback's exceptions into warnings, so this one exits instead. Sweepers other
    than the basic one (which choose their jobs as they go) are not checked.
    """

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Compose and validate each job the basic sweeper will launch."""
        if OmegaConf.select(config, "hydra.sweeper._target_", default=BASIC_SWEEPER) != BASIC_SWEEPER:
            return
        try:
            jobs = sweep_jobs(config)
        except Exception as exc:  # e.g. glob(), which needs Hydra's config loader to list a group
            _log.warning("sweep jobs not validated before the first runs (each job validates itself): %s", exc)
            return
        for overrides in jobs:
            try:
                validate(compose(config_name=config.hydra.job.config_name, overrides=overrides))
            except ConfigError as exc:
                print(f"error: sweep job `{' '.join(overrides)}`: {exc} (no job of this sweep has run)", file=sys.stderr)
                raise SystemExit(2) from None


class MlflowSweepCallback(Callback):
    """Parent MLflow run for a Hydra multirun: started before the jobs, summarised after them.

    Settings come from the composed config: `tracking.enabled` (false skips everything),
    `tracking.uri` (see resolve_tracking_uri), `tracking.experiment` (else this callback's
    `experiment`), `tracking.sweep_name` (else `<hydra.job.name>-<timestamp>`). MLflow failures are
    logged, never raised: tracking must not kill a sweep.

    The parent ends FINISHED even when children failed: its metrics children_finished,
    children_failed and children_total, and summary.csv, say how the sweep went.
    """

    def __init__(self, experiment: str = "obsguide", enabled: bool = True) -> None:
        """Default experiment name, and a switch to turn the callback off from the config."""
        self.experiment = experiment
        self.enabled = enabled
        self._parent: JobRun | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        """Close stale runs, start the parent run, publish its id to the jobs."""
        if not self.enabled or not OmegaConf.select(config, "tracking.enabled", default=True):
            return
        try:
            self._parent = self._start_parent(config)
        except Exception:
            _log.exception("MLflow parent run not started; the sweep goes on without one")

    def _start_parent(self, config: DictConfig) -> JobRun:
        """Start the parent run, write PARENT_RUN_FILE into the sweep dir and set PARENT_RUN_ENV."""
        uri = resolve_tracking_uri(OmegaConf.select(config, "tracking.uri", default=None),
                                   OmegaConf.select(config, "paths.outputs", default="outputs"))
        experiment = OmegaConf.select(config, "tracking.experiment", default=None) or self.experiment
        name, swept = sweep_name(config), swept_keys(config)
        sweep_dir = Path(str(config.hydra.sweep.dir))
        sweeper_params = OmegaConf.select(config, "hydra.sweeper.params", default=None)
        tags = {
            "obsguide.kind": "sweep",
            "obsguide.overrides": " ".join(OmegaConf.select(config, "hydra.overrides.task", default=[]) or []),
            "obsguide.sweep_dir": str(sweep_dir.absolute()),
            "obsguide.swept": ",".join(swept),
            TAG_DESCRIPTION: sweep_description(config),
        }
        if sweeper_params:
            tags["obsguide.sweeper_params"] = str(OmegaConf.to_container(sweeper_params, resolve=True))
        parent = JobRun(uri, experiment, name, tags=tags).start()
        parent.swept = swept
        write_parent_run(sweep_dir, parent.run_id, experiment, uri, swept)
        os.environ[PARENT_RUN_ENV] = parent.run_id
        _log.info("MLflow parent run %s (%s) in experiment %r at %s", parent.run_id, name, experiment, uri)
        return parent

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Log summary.csv and the child counts on the parent, then end it FINISHED."""
        parent, self._parent = self._parent, None
        if parent is None:
            return
        if os.environ.get(PARENT_RUN_ENV) == parent.run_id:
            del os.environ[PARENT_RUN_ENV]
        try:
            mark_stale_runs(parent.uri, parent.experiment_id)
            children = find_child_runs(parent.uri, parent.run_id)
            statuses = [run.info.status for run in children]
            parent.log_text(_summary_csv(children), "summary.csv")
            _log_comparison(parent, children)
            parent.log_metrics(
                {
                    "children_finished": statuses.count("FINISHED"),
                    "children_failed": statuses.count("FAILED"),
                    "children_total": len(children),
                }
            )
            parent.end("FINISHED")
        except Exception:
            _log.exception("MLflow parent run %s not summarised or ended", parent.run_id)
