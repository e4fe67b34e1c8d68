"""`python -m pipeline.capture_bench`: reconstructions of simulated RGB-D captures (single-view by
default; `bench.capture.views=N` for N views with their poses) against their ground truth.

The unseen meshes of stages/datasets/unseen.py (no procedural kind of the embedded benchmark)
are captured by the simulator (stages.capture.simulate, settings `bench.capture` over its
defaults, seed `bench.seed` + the mesh's index) into `bench.captures`, kept while their
settings and seed are unchanged. They run through the capture graph exactly as
`python -m pipeline dataset=captures` runs them (cached stages; the prior's branch placed by the
same frame estimate): the reconstruction never sees the simulated ground truth, which is read
here only to score. Printed and written to outputs/capture_bench/capture_bench.{json,md}:

- residual / diag: the median absolute depth residual over the GT's bounding-box diagonal (target
  <= `bench.targets.residual_fraction`);
- silhouette IoU (target >= `bench.targets.silhouette_iou`);
- Chamfer distance in the capture's frame (camera; world with several views), no alignment
  (`stages.capture.report.chamfer_to_truth`), of ours and of the prior, and their ratio (target
  <= `bench.targets.chamfer_ratio`);
- the frame estimate against the simulated pose: centre offset over the GT's size, and the
  scale ratio (the boxes are taken in different horizontal axes, so a ratio of 1 is not the aim).
"""
from __future__ import annotations

import dataclasses
import json
import statistics
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
import trimesh
from omegaconf import DictConfig, ListConfig, OmegaConf

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.cache import write_report
from pipeline.capture_graph import RESULT, capture_graph
from pipeline.experiment import Experiment
from pipeline.validate import bad_input_exits, check_number, check_range, validate
from stages.capture.io import GROUND_TRUTH_FILE, read_ground_truth
from stages.capture.report import chamfer_to_truth
from stages.capture.simulate import CaptureSettings, settings_from_config, simulate_capture
from stages.capture_result import CaptureResult
from stages.datasets.unseen import UNSEEN, unseen_meshes

PRIOR = f"{RESULT}_prior"


def captures_current(folder: Path, settings: CaptureSettings, seed: int) -> bool:
    """Whether a simulated capture folder was made with these settings and seed."""
    path = folder / GROUND_TRUTH_FILE
    if not path.is_file():
        return False
    info = json.loads(path.read_text())
    return info.get("seed") == seed and info.get("settings") == json.loads(json.dumps(dataclasses.asdict(settings)))


def check_meshes(names: Any) -> list[str]:
    """The benchmark's mesh names, refused (naming ``bench.meshes``) unless they are a non-empty
    list of distinct unseen meshes: an empty list would read every capture left in the folder,
    and a name given twice would score its capture once."""
    known = sorted(UNSEEN)
    if not isinstance(names, (list, ListConfig)) or not names:
        raise ValueError(f"bench.meshes={names!r}: give a non-empty list of unseen meshes from {known}")
    names = list(names)
    unknown = sorted({str(n) for n in names} - set(known))
    if unknown:
        raise ValueError(f"bench.meshes: unknown meshes {unknown}; choose from {known}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"bench.meshes: {repeated} listed more than once")
    return names


def check_targets(targets: DictConfig) -> None:
    """Refuse targets no capture can meet, naming the key: a residual fraction or Chamfer ratio
    that is not positive, a silhouette IoU outside (0, 1]."""
    check_number("bench.targets.residual_fraction", targets.residual_fraction, positive=True)
    check_number("bench.targets.chamfer_ratio", targets.chamfer_ratio, positive=True)
    check_number("bench.targets.silhouette_iou", targets.silhouette_iou, positive=True)
    check_range("bench.targets.silhouette_iou", targets.silhouette_iou, 0.0, 1.0)


def simulate_all(names: list[str], root: Path, settings: CaptureSettings, seed: int) -> None:
    """Simulate the captures of the named unseen meshes that are missing or out of date."""
    meshes = unseen_meshes()
    for index, name in enumerate(names):
        if not captures_current(root / name, settings, seed + index):
            simulate_capture(meshes[name], root / name, settings, seed=seed + index, overwrite=True)


def _mesh(result: CaptureResult) -> trimesh.Trimesh | None:
    """The camera-frame mesh of a result (None when empty)."""
    path = result.entry / "mesh.ply"
    return None if path.stat().st_size == 0 else trimesh.load(path, process=False)


def score_capture(folder: Path, ours: CaptureResult, prior: CaptureResult, num_points: int) -> dict:
    """One capture's row: our metrics against the ground truth, and the prior's Chamfer distance."""
    truth = read_ground_truth(folder)
    gt_mesh = trimesh.load(truth.mesh_path, process=False)
    diagonal = float(np.linalg.norm(np.ptp(gt_mesh.vertices, axis=0)))
    residual = ours.metrics.get("depth_residual_median_m")
    chamfer, chamfer_prior = (chamfer_to_truth(_mesh(r), gt_mesh, num_points) for r in (ours, prior))
    frame = np.asarray(ours.report["object_to_camera"])
    return {"capture": folder.name, "size_m": truth.info["size_m"], "diagonal_m": diagonal,
            "residual_median_m": residual, "residual_fraction": None if residual is None else residual / diagonal,
            "silhouette_iou": ours.metrics["silhouette_iou"], "coverage": ours.metrics["coverage"],
            "prior_silhouette_iou": prior.metrics["silhouette_iou"], "chamfer_m": chamfer,
            "prior_chamfer_m": chamfer_prior,
            "chamfer_ratio": None if chamfer is None or not chamfer_prior else chamfer / chamfer_prior,
            "centre_offset": float(np.linalg.norm(frame[:3, 3] - truth.object_to_camera[:3, 3])) / truth.info["size_m"],
            "scale_ratio": float(ours.report["scale"]) / truth.scale, "up_source": ours.report["up_source"]}


def _passes(value: float | None, target: float, at_most: bool) -> bool:
    """Whether a value meets its target (a missing value never does)."""
    return value is not None and (value <= target if at_most else value >= target)


def summarise(rows: list[dict], targets: DictConfig) -> dict:
    """Medians over captures and how many captures meet each target."""
    checks = {"residual_fraction": (targets.residual_fraction, True),
              "silhouette_iou": (targets.silhouette_iou, False), "chamfer_ratio": (targets.chamfer_ratio, True)}
    out = {}
    for key, (target, at_most) in checks.items():
        values = [r[key] for r in rows if r[key] is not None]
        median = statistics.median(values) if values else None
        out[key] = {"median": median, "target": target, "at_most": at_most, "median_meets_target":
                    _passes(median, target, at_most), "met": sum(_passes(r[key], target, at_most) for r in rows),
                    "of": len(rows)}
    return out


def _fmt(value: float | None, spec: str) -> str:
    """A number for the table ('-' when missing)."""
    return "-" if value is None else format(value, spec)


def to_markdown(result: dict) -> str:
    """The benchmark as Markdown."""
    lines = [f"Simulated {result['views']}-view captures of {len(result['rows'])} unseen meshes; {result['setup']}", "",
             "| capture | size m | residual med mm | residual / diag | silhouette IoU | coverage | CD ours mm | "
             "CD prior mm | CD ratio | centre offset / size | scale ratio |", "|---|" + "---|" * 10]
    for r in result["rows"]:
        mm = [None if r[k] is None else 1000 * r[k] for k in ("residual_median_m", "chamfer_m", "prior_chamfer_m")]
        lines.append(f"| {r['capture']} | {r['size_m']:.3f} | {_fmt(mm[0], '.2f')} | {_fmt(r['residual_fraction'], '.4f')} "
                     f"| {r['silhouette_iou']:.3f} | {r['coverage']:.3f} | {_fmt(mm[1], '.2f')} | {_fmt(mm[2], '.2f')} "
                     f"| {_fmt(r['chamfer_ratio'], '.3f')} | {r['centre_offset']:.3f} | {r['scale_ratio']:.3f} |")
    lines += ["", "| metric | median | target | captures meeting it |", "|---|---|---|---|"]
    for key, s in result["summary"].items():
        sign = "<=" if s["at_most"] else ">="
        lines.append(f"| {key} | {_fmt(s['median'], '.4f')} | {sign} {s['target']} | {s['met']} / {s['of']} |")
    lines += ["", "CD: mean of the two directions' mean nearest-neighbour distances (unsquared, metres shown in mm) "
              "between surface samples, in the capture's frame (camera; world with several views) without "
              "alignment; CD ratio = ours / prior, the prior placed by the same frame estimate. residual: median |reconstruction z - measured z| over the measured "
              "object pixels the reconstruction covers; diag: the ground truth's bounding-box diagonal."]
    return "\n".join(lines) + "\n"


def check_bench(cfg: DictConfig) -> tuple[list[str], CaptureSettings]:
    """The meshes and simulator settings of the benchmark, after refusing (naming the key) every
    bad value of the run's config, the capture graph's settings and the benchmark's own, before
    any capture is simulated."""
    b = cfg.bench
    if not cfg.summary.prior_baseline:
        raise ValueError("summary.prior_baseline=false: the capture benchmark compares with the prior's branch; "
                         "keep it true")
    check_number("bench.seed", b.seed, 0, integer=True)
    check_number("bench.num_points", b.num_points, 1, integer=True)
    check_targets(b.targets)
    names = check_meshes(b.meshes)  # before the run's config, whose dataset.objects they are
    try:
        settings = settings_from_config(OmegaConf.to_container(b.capture, resolve=True))
    except ValueError as exc:
        raise ValueError(f"bench.capture: {exc}") from None
    validate(cfg)
    capture_graph(cfg)
    return names, settings


@hydra.main(config_path="../conf", config_name="capture_bench", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Simulate, reconstruct, score, write and print."""
    b = cfg.bench
    with bad_input_exits():
        names, settings = check_bench(cfg)
        torch.set_num_threads(cfg.threads)
    root = Path(b.captures)
    simulate_all(names, root, settings, int(b.seed))
    start = time.perf_counter()
    with bad_input_exits():
        experiment = Experiment(cfg, graph=capture_graph(cfg))
    ex = experiment.executor
    ex.run()
    rows = [score_capture(root / spec.object_id, ex.artifact(RESULT, i), ex.artifact(PRIOR, i), int(b.num_points))
            for i, spec in enumerate(experiment.objects)]
    setup = (f"method {cfg.method.name}, baseline {cfg.summary.baseline}, backbone {cfg.backbone.name}, "
             f"{cfg.sampler.steps} steps, {cfg.captures.refine_rounds} frame re-fit(s), {settings.width}x{settings.height} "
             f"px, capture seeds {b.seed}..{int(b.seed) + len(rows) - 1}; {time.perf_counter() - start:.0f} s")
    result = {"setup": setup, "views": settings.views, "rows": rows, "summary": summarise(rows, b.targets),
              "computed": ex.computed}
    markdown = to_markdown(result)
    write_report(Path(cfg.paths.outputs) / "capture_bench", "capture_bench", result, markdown)
    print(markdown)


if __name__ == "__main__":
    main()
