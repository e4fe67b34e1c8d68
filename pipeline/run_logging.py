"""What a job logs to its MLflow run, read from the graph's declarations (no stage is named here):
metrics, each node's key as a tag, the per-object tables, the resolved config, and every
declared figure as labelled grid pages (object id and the branch's CD under each cell)."""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

from omegaconf import OmegaConf

from pipeline.cache import canonical_json
from pipeline.experiment import Experiment, Outcome
from pipeline.summary import labelled_grid, per_object_csv

if TYPE_CHECKING:
    from pipeline.tracking import JobRun


def _labels(objects: list, rows: list[dict]) -> list[str]:
    """Cell labels: the object id, and its CD when the figure belongs to a scored branch."""
    cds = {r["object"]: r.get("cd") for r in rows}
    labels = []
    for o in objects:
        cd = cds.get(o.object_id)
        labels.append(o.object_id if cd is None else f"{o.object_id}   CD {cd:.2f}")
    return labels


FIGURE_LAYOUT_VERSION = 1
"""Bump when the pages' drawing changes: the cached pages of earlier runs are then redrawn."""


def _draw_pages(experiment: Experiment, name: str, labels: list[str], folder: Path) -> None:
    """One node's declared figures as labelled grid pages, then its run figures, into ``folder``."""
    ex = experiment.executor
    run = ex.runs[name]
    for figure in run.stage.figures:
        labelled_grid([entry / figure for entry in run.entries], labels, folder / Path(figure).stem)
    if hasattr(run.node.module, "run_figures"):
        run.node.module.run_figures(ex.artifacts(name), folder)


def figure_pages(experiment: Experiment) -> list[tuple[str, Path]]:
    """Every node's figure pages as (node name, folder of PNGs), once per distinct entry set.
    The pages are a function of the node's key, its objects and their labels: they are drawn
    once and kept in the cache, so a cached run only logs them."""
    ex = experiment.executor
    folders, seen = [], set()
    for name, run in ex.runs.items():
        ident = (run.stage.name, str(run.key))
        if ident in seen or not (run.stage.figures or hasattr(run.node.module, "run_figures")):
            continue
        seen.add(ident)
        labels = _labels(experiment.objects, ex.rows(run.node.branch) if run.node.branch is not None else [])
        digest = hashlib.sha256(canonical_json({"version": FIGURE_LAYOUT_VERSION, "stage": run.stage.name,
                                                "key": str(run.key), "entries": [e.name for e in run.entries],
                                                "labels": labels}).encode()).hexdigest()
        folder = ex.cache.derived("figures", digest, lambda tmp, n=name, lb=labels: _draw_pages(experiment, n, lb, tmp))
        if _pages(folder):
            folders.append((name, folder))
    return folders


def _pages(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.png"))


def log_experiment(run: JobRun, experiment: Experiment, outcome: Outcome, metrics: dict) -> list[str]:
    """Log one job's results to its MLflow run; returns the figure artifacts' paths."""
    run.log_metrics(metrics)
    run.set_tags({f"stage_key.{node}": key for node, key in outcome.keys.items()})
    run.log_text(per_object_csv(outcome.rows), "per_object.csv")
    if outcome.prior_rows:
        run.log_text(per_object_csv(outcome.prior_rows), "per_object_prior.csv")
    run.log_text(OmegaConf.to_yaml(experiment.cfg), "config.yaml")
    if experiment.observation_counts:
        run.log_text(per_object_csv([{"object": o, **c} for o, c in experiment.observation_counts.items()]),
                     "observations.csv")
    logged = []
    for name, folder in figure_pages(experiment):
        for page in _pages(folder):
            run.log_artifact(page, f"figures/{name}")
            logged.append(f"figures/{name}/{page.name}")
    return logged
