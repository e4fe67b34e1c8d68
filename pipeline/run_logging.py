"""What a job logs to its MLflow run, read from the graph's declarations (no stage is named here):
metrics, each node's key as a tag, the per-object tables, the resolved config, and every
declared figure as labelled grid pages (object id and the branch's CD under each cell)."""
from __future__ import annotations

import hashlib
import re
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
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


_SAFE_FILE_NAME = re.compile(r"[A-Za-z0-9_+=-][A-Za-z0-9_.+=-]*")


def shape_files(experiment: Experiment) -> dict[str, list[tuple[Path, str]]]:
    """Each branch node's declared result meshes (`Stage.shapes`) as (cached file, file name in
    the run) per object, by node name: the name is the object id, or its cache entry's name where
    the id is not a safe file name, with the mesh's suffix."""
    found = {}
    for name, run in experiment.executor.runs.items():
        if run.node.branch is None or not run.stage.shapes:
            continue
        files = []
        for spec, entry in zip(experiment.objects, run.entries):
            stem = spec.object_id if _SAFE_FILE_NAME.fullmatch(spec.object_id) else entry.name
            for shape in run.stage.shapes:
                suffix = Path(shape).suffix if len(run.stage.shapes) == 1 else f"_{shape}"
                files.append((entry / shape, f"{stem}{suffix}"))
        found[name] = files
    return found


def log_shapes(run: JobRun, experiment: Experiment) -> list[str]:
    """With ``tracking.log_meshes``: every branch's result shapes as ``meshes/<node>/<object>.ply``
    (each in its stage's ``shapes_frame``), and, for objects read from mesh files,
    ``meshes/to_file_frame.json``: the 4x4 similarity from the canonical frame back to each mesh
    file's own frame. Returns what it logged (folders end in /)."""
    if not experiment.cfg.tracking.get("log_meshes", False):
        return []
    folders = []
    for name, files in shape_files(experiment).items():
        with tempfile.TemporaryDirectory() as tmp:
            for source, file_name in files:
                shutil.copyfile(source, Path(tmp) / file_name)
            run.log_artifact(tmp, f"meshes/{name}")
        folders.append(f"meshes/{name}/")
    frames = {spec.object_id: np.linalg.inv(spec.to_canonical()).tolist()
              for spec in experiment.objects if spec.to_canonical is not None}
    if frames:
        run.log_dict({"about": "p_file = M @ [p_canonical, 1]: each object's canonical frame back to its mesh file's",
                      "to_file_frame": frames}, "meshes/to_file_frame.json")
        folders.append("meshes/to_file_frame.json")
    return folders


def shapes_line(experiment: Experiment, logged: list[str]) -> str:
    """Where a run's shapes are: the folders logged to the run, else the cache folder holding the
    method branch's final result meshes (the last node declaring shapes: the decoded shapes, or a
    capture's reconstruction), one entry per object, in its frame, and how to log them ('' for a
    graph without result meshes)."""
    files, runs = shape_files(experiment), experiment.executor.runs
    if logged:
        frames = {name: runs[name].stage.shapes_frame for name in files if f"meshes/{name}/" in logged}
        where = (f"the shapes in {next(iter(frames.values()))}" if len(set(frames.values())) == 1
                 else "; ".join(f"meshes/{name}/ in {frame}" for name, frame in frames.items()))
        return f"meshes logged: {', '.join(logged)} ({where})"
    method = next((name for name in reversed(list(runs)) if name in files and runs[name].node.branch == ""), None)
    if method is None or not files[method]:
        return ""
    folder = files[method][0][0].parent.parent
    shape = files[method][0][0].name
    logging = (f"tracking.log_meshes=true logs them to the run as meshes/{method}/" if experiment.cfg.tracking.enabled
               else "no run is tracked, tracking.enabled=false")
    return f"shapes: {folder}/*/{shape} ({runs[method].stage.shapes_frame}, one cache entry per object; {logging})"
