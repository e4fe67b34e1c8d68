"""Stage "capture result": a capture's reconstruction in its camera frame, an overlay and a report.

The decoded canonical mesh (coloured from the conditioning view, i.e. the photo) is placed in
the camera frame (OpenCV axes, metres) by the frame its views were made under, refined once more
with the shape: scaled about the camera centre by the factor that puts the reconstruction on
the measured depth (`fitted_depth_scale`, at most `captures.depth_fit` away from 1; the
silhouette is unchanged). It is written as mesh.glb and mesh.ply; an empty prediction writes
empty mesh files. It is compared with the
capture (stages.capture.report): overlay.png shows the photo, the reconstruction's silhouette
over it and the depth residual; report.json holds the metrics, object_to_camera, where up came
from, the method and every sampling setting, and what the reader dropped from the input.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig
from PIL import Image

from pipeline.stage import Stage, read_params
from stages import sample
from stages.capture.io import capture_points
from stages.capture.report import (ReportSettings, box_diagonal, camera_frame_mesh, compare_depth,
                                   fitted_depth_scale, metrics_of, overlay_image)

WRITES = ("mesh.glb", "mesh.ply", "overlay.png", "report.json")
CONVENTIONS = ("mesh and object_to_camera in the capture's camera frame: OpenCV axes (x right, y down, "
               "z forward), metres; object_to_camera maps the canonical cube [-0.5, 0.5]^3 (z up) by "
               "p_cam = s R p_can + t; depth residual = reconstruction z - measured z")


@dataclass
class CaptureResult:
    """One capture's reconstruction report and where its files are.

    Fields:
        metrics: the flat metrics (the summary's per-object row).
        report: the whole report.json.
        entry: the entry folder (mesh.glb, mesh.ply, overlay.png, report.json).
    """

    metrics: dict[str, float]
    report: dict
    entry: Path


def stage(cfg: DictConfig) -> Stage:
    """The declaration: the report settings and everything the sample depends on (the report
    records those settings)."""
    return Stage(name="capture_result", version=1,
                 reads=("captures.report", "captures.refine_rounds", "captures.depth_fit", *sample.stage(cfg).reads),
                 needs=("decode", "render_observations"), writes=WRITES, figures=("overlay.png",),
                 doc="Camera-frame mesh, overlay and report of each capture's reconstruction.")


def report_settings(cfg: DictConfig) -> ReportSettings:
    """The report's settings from the config."""
    r = cfg.captures.report
    return ReportSettings(coverage_tolerance=float(r.coverage_tolerance), coverage_min_m=float(r.coverage_min_m))


def _grouped(params: dict, group: str) -> dict:
    """``params`` with the dotted keys of ``group`` gathered under ``params[group]`` (the report
    shows the guidance as one section)."""
    prefix = f"{group}."
    inner = {key[len(prefix):]: value for key, value in params.items() if key.startswith(prefix)}
    outer = {key: value for key, value in params.items() if not key.startswith(prefix)}
    return {**outer, group: inner} if inner else outer


def compute(ctx, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Place, compare and report each capture's reconstruction."""
    cfg = ctx.cfg
    settings = _grouped(read_params(sample.stage(cfg), cfg), "guidance")
    for spec, decoded, views, out in zip(objects, upstream["decode"], upstream["render_observations"], out_dirs):
        capture = spec.load()
        canonical = decoded.mesh
        frame, factor = views.frame, 1.0
        mesh = None if canonical is None else camera_frame_mesh(canonical, frame)
        points, _ = capture_points(capture)
        diagonal = box_diagonal(points)
        comparison = compare_depth(mesh, capture.depth, capture.mask, capture.K, diagonal, report_settings(cfg))
        if mesh is not None:
            factor = fitted_depth_scale(comparison, capture.depth, float(cfg.captures.depth_fit))
            frame = frame.scaled_about_camera(factor)
            mesh = camera_frame_mesh(canonical, frame)
            comparison = compare_depth(mesh, capture.depth, capture.mask, capture.K, diagonal, report_settings(cfg))
        metrics = metrics_of(comparison, capture.mask)
        for name in ("mesh.glb", "mesh.ply"):
            (out / name).write_bytes(b"" if mesh is None else mesh.export(file_type=name.split(".")[1]))
        Image.fromarray(overlay_image(capture.rgb, capture.mask, comparison)).save(out / "overlay.png")
        report = {**metrics, "metrics": metrics, "object_to_camera": frame.object_to_camera.tolist(),
                  "scale": frame.scale, "up": frame.up.tolist(), "up_source": frame.up_source,
                  "depth_fit_factor": factor, "method": cfg.method.name, "settings": settings, "input": views.info,
                  "refine_rounds": int(cfg.captures.refine_rounds), "conventions": CONVENTIONS,
                  "mesh_vertices": 0 if mesh is None else len(mesh.vertices)}
        (out / "report.json").write_text(json.dumps(report, indent=1))


def load(entry: Path) -> CaptureResult:
    """Read an entry back."""
    report = json.loads((entry / "report.json").read_text())
    return CaptureResult(report["metrics"], report, entry)
