"""Stage "capture result": a capture's reconstruction in its own frame, an overlay and a report.

The decoded canonical mesh (coloured from the conditioning view, i.e. the reference photo) is
placed by the frame its views were made under, refined once more with the shape: scaled by the
factor that puts the reconstruction on the measured depth, at most `captures.depth_fit` away
from 1. With one view the scale is about the camera centre (`fitted_depth_scale`: the
silhouette is unchanged), with several about the object's centre (`fitted_centre_scale`). The mesh
is written as mesh.glb and mesh.ply in the world frame of the views' `cam_to_world` (OpenCV
camera axes and metres; one view without a pose: its camera frame); an empty prediction writes
empty mesh files. It is compared with every view in that view's camera frame
(stages.capture.report): overlay.png shows, per view, the photo, the reconstruction's
silhouette over it and the depth residual; report.json holds the metrics pooled over the views
(and each view's with several), object_to_camera (the reference view's) and object_to_world,
where up came from, the method and every sampling setting, and what the reader dropped. With an
ensemble (`sampler.ensemble` > 1) uncertain.ply holds, in the mesh's frame, the centres of the
voxels whose mean occupancy probability lies in (0.1, 0.9): where the samples disagree, a map of
where to look again; the report counts them.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from omegaconf import DictConfig
from PIL import Image

from pipeline.stage import Stage, read_params
from stages import sample
from stages.align_score import UNCERTAIN_BAND, uncertain_voxels
from stages.decode import colour_from_views
from stages.capture.frame import ObjectFrame
from stages.capture.multiview import CaptureSet
from stages.capture.report import (DepthComparison, ReportSettings, box_diagonal, camera_frame_mesh, compare_depth,
                                   fitted_centre_scale, fitted_depth_scale, metrics_of, overlay_image, pooled_metrics,
                                   stacked)

if TYPE_CHECKING:
    from pipeline.context import Context
    from stages.render_observations import RenderedViews

WRITES = ("mesh.glb", "mesh.ply", "overlay.png", "report.json")
UNCERTAIN_FILE = "uncertain.ply"
EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
             b"property float x\nproperty float y\nproperty float z\nend_header\n")
"""A point cloud of no points (trimesh cannot export one): what uncertain.ply holds when the samples agree everywhere."""
CONVENTIONS = ("mesh in the world frame of the views' cam_to_world (a single view without one: its camera "
               "frame), metres; cameras in OpenCV axes (x right, y down, z forward); object_to_camera maps the "
               "canonical cube [-0.5, 0.5]^3 (z up) into the reference (first) view's camera frame by "
               "p_cam = s R p_can + t, object_to_world into the world frame; depth residual = reconstruction z - "
               "measured z in each view's camera")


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


def result_files(cfg: DictConfig) -> tuple[str, ...]:
    """The files a capture's result holds: WRITES, and uncertain.ply for an ensemble."""
    return WRITES + ((UNCERTAIN_FILE,) if sample.ensemble_size(cfg) > 1 else ())


def stage(cfg: DictConfig) -> Stage:
    """The declaration: the report settings and everything the sample depends on (the report
    records those settings)."""
    return Stage(name="capture_result", version=1,
                 reads=("captures.report", "captures.refine_rounds", "captures.depth_fit", *sample.stage(cfg).reads),
                 needs=("decode", "render_observations"), writes=result_files(cfg), figures=("overlay.png",),
                 shapes=("mesh.ply",), shapes_frame="each capture's camera frame (with views, its poses' world frame), in metres",
                 doc="Each capture's reconstruction in its frame (camera, or world with views), overlay and report.")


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


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Place, compare and report each capture's reconstruction."""
    cfg = ctx.cfg
    settings = _grouped(read_params(sample.stage(cfg), cfg), "guidance")
    for spec, decoded, views, out in zip(objects, upstream["decode"], upstream["render_observations"], out_dirs):
        captures: CaptureSet = spec.load()
        canonical = coloured_from_every_view(decoded.mesh, views) if captures.multiview else decoded.mesh
        frame, factor, comparisons = placed(canonical, views.frame, captures, cfg)
        world = ObjectFrame(captures.cam_to_world(0) @ frame.object_to_camera, frame.up, frame.up_source)
        mesh = None if canonical is None else camera_frame_mesh(canonical, world)
        for name in ("mesh.glb", "mesh.ply"):
            (out / name).write_bytes(b"" if mesh is None else mesh.export(file_type=name.split(".")[1]))
        overlays = [overlay_image(v.rgb, v.mask, c) for v, c in zip(captures.views, comparisons)]
        Image.fromarray(stacked(overlays, [f"view {name}" for name in captures.view_names])).save(out / "overlay.png")
        report = {**placement_report(frame, world, factor), "method": cfg.method.name, "settings": settings,
                  "input": views.info, "refine_rounds": int(cfg.captures.refine_rounds), "conventions": CONVENTIONS,
                  "mesh_vertices": 0 if mesh is None else len(mesh.vertices)}
        if sample.ensemble_size(cfg) > 1:
            report["uncertain_voxels"] = write_uncertain(decoded.logits, cfg.decode.threshold, world,
                                                         out / UNCERTAIN_FILE)
        (out / "report.json").write_text(json.dumps({**metrics_report(captures, comparisons), **report}, indent=1))


def coloured_from_every_view(mesh: trimesh.Trimesh | None, views: RenderedViews) -> trimesh.Trimesh | None:
    """The canonical mesh recoloured from every conditioning view (the decoder coloured it from
    the views the method conditioned on, the reference only)."""
    if mesh is None:
        return None
    mesh.visual.vertex_colors = colour_from_views(mesh, list(views.rgb), views.cameras)
    return mesh


def uncertain_centres(logits: np.ndarray, band: tuple[float, float] = UNCERTAIN_BAND) -> np.ndarray:
    """Canonical centres (N, 3) of the voxels whose occupancy probability lies strictly inside
    ``band`` (for an ensemble's mean occupancy: where its members disagree)."""
    return (np.argwhere(uncertain_voxels(logits, band)) + 0.5) / logits.shape[0] - 0.5


def write_uncertain(logits: np.ndarray, threshold: float, world: ObjectFrame, path: Path) -> dict:
    """The uncertain voxels' centres placed by ``world`` (the mesh's frame, metres) as a PLY point
    cloud (a valid PLY of no vertices when there are none); their count and share of the occupied voxels
    (logit > ``threshold``)."""
    centres = uncertain_centres(logits)
    placed = centres @ world.object_to_camera[:3, :3].T + world.object_to_camera[:3, 3]
    path.write_bytes(trimesh.PointCloud(placed).export(file_type="ply") if len(placed) else EMPTY_PLY)
    occupied = int((logits > threshold).sum())
    return {"count": len(centres), "of_occupied": len(centres) / max(occupied, 1),
            "band": list(UNCERTAIN_BAND), "file": UNCERTAIN_FILE}


def placement_report(frame: ObjectFrame, world: ObjectFrame, factor: float) -> dict:
    """The report's placement: both similarities, the scale, up and the depth-fit factor."""
    return {"object_to_camera": frame.object_to_camera.tolist(), "object_to_world": world.object_to_camera.tolist(),
            "scale": frame.scale, "up": frame.up.tolist(), "up_source": frame.up_source, "depth_fit_factor": factor}


def metrics_report(captures: CaptureSet, comparisons: list[DepthComparison]) -> dict:
    """The pooled metrics (top level and under "metrics") and, with several views, each view's."""
    masks = [view.mask for view in captures.views]
    metrics = pooled_metrics(comparisons, masks)
    report = {**metrics, "metrics": metrics}
    if captures.multiview:
        report["views"] = [{"view": name, **metrics_of(c, m)}
                           for name, c, m in zip(captures.view_names, comparisons, masks)]
    return report


def compare_views(canonical: trimesh.Trimesh | None, frame: ObjectFrame, captures: CaptureSet,
                  diagonal: float, settings: ReportSettings) -> list[DepthComparison]:
    """The canonical mesh placed by ``frame`` (reference camera frame) compared with every view
    in its own camera frame; ``diagonal`` (of every view's measured points) sets the tolerance."""
    comparisons = []
    for view, seen in zip(captures.views, captures.view_frames(frame)):
        mesh = None if canonical is None else camera_frame_mesh(canonical, seen)
        comparisons.append(compare_depth(mesh, view.depth, view.mask, view.K, diagonal, settings))
    return comparisons


def placed(canonical: trimesh.Trimesh | None, frame: ObjectFrame, captures: CaptureSet,
           cfg: DictConfig) -> tuple[ObjectFrame, float, list[DepthComparison]]:
    """The final frame, its depth-fit factor and the views' comparisons under it: the frame
    scaled onto the measured depth, about the camera for one view (the silhouette stays), about
    the object's centre for several (`fitted_centre_scale`)."""
    diagonal, settings = box_diagonal(captures.measured_points()), report_settings(cfg)
    comparisons = compare_views(canonical, frame, captures, diagonal, settings)
    limit = float(cfg.captures.depth_fit)
    if canonical is None:
        return frame, 1.0, comparisons
    if captures.multiview:
        centres = [seen.translation for seen in captures.view_frames(frame)]
        factor = fitted_centre_scale(comparisons, [v.depth for v in captures.views], [v.K for v in captures.views],
                                     centres, limit)
        frame = frame.scaled_about_centre(factor)
    else:
        factor = fitted_depth_scale(comparisons[0], captures.reference.depth, limit)
        frame = frame.scaled_about_camera(factor)
    return frame, factor, compare_views(canonical, frame, captures, diagonal, settings)


def load(entry: Path) -> CaptureResult:
    """Read an entry back."""
    report = json.loads((entry / "report.json").read_text())
    return CaptureResult(report["metrics"], report, entry)
