"""What a job logs to its MLflow run, read from the graph's declarations (no stage is named here):
metrics, each node's key as a tag, the per-object tables, the resolved config, and every
declared figure as labelled grid pages (object id and the branch's CD under each cell)."""
from __future__ import annotations

import tempfile
from pathlib import Path

from omegaconf import OmegaConf

from pipeline.experiment import Experiment, Outcome
from pipeline.summary import labelled_grid, per_object_csv


def _labels(objects: list, rows: list[dict]) -> list[str]:
    """Cell labels: the object id, and its CD when the figure belongs to a scored branch."""
    cds = {r["object"]: r.get("cd") for r in rows}
    labels = []
    for o in objects:
        cd = cds.get(o.object_id)
        labels.append(o.object_id if cd is None else f"{o.object_id}   CD {cd:.2f}")
    return labels


def figure_pages(experiment: Experiment, out: Path) -> list[Path]:
    """Write every node's declared figures (per-object sheets, then run figures) under ``out``,
    once per distinct entry set; returns the files, relative layout <node>/<figure>.png."""
    ex = experiment.executor
    written, seen = [], set()
    for name, run in ex.runs.items():
        ident = (run.stage.name, str(run.key))
        if ident in seen:
            continue
        seen.add(ident)
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        rows = ex.rows(run.node.branch) if run.node.branch is not None else []
        for figure in run.stage.figures:
            images = [entry / figure for entry in run.entries]
            written += labelled_grid(images, _labels(experiment.objects, rows), folder / Path(figure).stem)
        if hasattr(run.node.module, "run_figures"):
            written += run.node.module.run_figures(ex.artifacts(name), folder)
        if not any(folder.iterdir()):
            folder.rmdir()
    return written


def log_experiment(run, experiment: Experiment, outcome: Outcome, metrics: dict) -> list[str]:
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
    with tempfile.TemporaryDirectory() as tmp:
        pages = figure_pages(experiment, Path(tmp))
        if pages:
            run.log_artifact(tmp, "figures")
        return [f"figures/{p.relative_to(tmp).as_posix()}" for p in pages]
