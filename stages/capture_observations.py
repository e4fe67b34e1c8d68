"""Stage "capture observations": an RGB-D capture made into the views the sampling stage reads.

The capture (one view, or several with their poses: stages.capture.multiview) gets an object
frame estimated from its measured points and the rest of its silhouettes (stages.capture.frame)
in the reference view's camera frame, and each view's photo becomes a conditioning view in the
canonical frame (stages.capture.view), the reference first: the same artifact type as "render
observations" (RGB, mask, depth and camera of each view), so the sampling and decoding stages
run on it unchanged (the backbone is conditioned on the first view; the guidance reads the rays
of every view). A view's depth is its virtual view's splatted measurement, NaN where unknown
(no background ray, no point: stages.observations.from_views counts neither).

The same module declares the refinement rounds of the frame (node config `captures.refine_round`
> 0, set by the capture graph): stage "capture_refine" re-fits the frame to the measured points
and to the shape decoded in the previous round's frame (`refined_frame`), and makes the view
again under it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from omegaconf import DictConfig, OmegaConf
from PIL import Image

from pipeline.stage import Stage
from stages.capture.frame import FrameSettings, ObjectFrame, initial_frame, refined_frame, silhouette_points
from stages.capture.io import Capture
from stages.capture.multiview import CaptureSet
from stages.capture.view import ConditioningView, ViewSettings, conditioning_view
from stages.datasets.meshing import voxel_centers
from stages.render_observations import RenderedViews
from stages.rendering.cameras import Camera

if TYPE_CHECKING:
    from pipeline.context import Context

REFINE_ROUND = "captures.refine_round"
READS = ("captures.frame", "captures.view", "dataset.extent")
WRITES = ("views.npz", "cameras.json", "frame.json", "conditioning.png")


@dataclass
class CaptureViews(RenderedViews):
    """One capture's conditioning views (V = its views, the reference first) in the canonical
    frame, as RenderedViews (no ground truth: gt_path is None; depth NaN where unknown), with
    the frame they were made under.

    Fields:
        frame: the estimated object frame (canonical cube -> the reference camera frame).
        info: the reference view's name, image size, K, mask source, drop counts and reader
            notes; `views` and `cam_to_world` (every view's name and pose), and with several
            views `view_inputs` (the same facts for each view).
    """

    frame: ObjectFrame
    info: dict


def refine_round(cfg: DictConfig) -> int:
    """The node's refinement round (0: the initial estimate)."""
    return int(OmegaConf.select(cfg, REFINE_ROUND, default=0) or 0)


def stage(cfg: DictConfig) -> Stage:
    """The initial estimate's declaration, or a refinement round's (which needs the previous
    round's views and decoded shape)."""
    if refine_round(cfg) == 0:
        return Stage(name="capture_observations", version=1, reads=READS, writes=WRITES, figures=("conditioning.png",),
                     doc="Object frame estimated from a capture's points, and its photo as the conditioning view.")
    return Stage(name="capture_refine", version=1, reads=(*READS, "decode.threshold"),
                 needs=("decode", "render_observations"), writes=WRITES, figures=("conditioning.png",),
                 doc="Object frame re-fitted to the measured points and the previous round's shape; the view again.")


def frame_settings(cfg: DictConfig) -> FrameSettings:
    """The frame estimate's settings from the config."""
    f = cfg.captures.frame
    up = tuple(f.default_up) if OmegaConf.is_list(f.default_up) else (f.default_up,)
    return FrameSettings(extent=float(cfg.dataset.extent), default_up=up, trim=float(f.trim))


def view_settings(cfg: DictConfig) -> ViewSettings:
    """The virtual view's settings from the config."""
    v = cfg.captures.view
    return ViewSettings(size=int(v.size), focal=float(v.focal), distance=float(v.distance))


def compute(ctx: Context, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Estimate (or re-fit) each capture's frame and write its conditioning views."""
    cfg = ctx.cfg
    for k, (spec, out) in enumerate(zip(objects, out_dirs)):
        captures: CaptureSet = spec.load()
        extent = extent_points(captures)
        if refine_round(cfg) == 0:
            frame = initial_frame(extent, captures.up(), frame_settings(cfg), front_filled=not captures.multiview)
        else:
            frame = refit(upstream["render_observations"][k].frame, extent, upstream["decode"][k].logits,
                          float(cfg.decode.threshold), frame_settings(cfg))
        views = [conditioning_view(view.rgb, view.mask, points, view.K, seen, view_settings(cfg))
                 for view, points, seen in zip(captures.views, captures.view_points, captures.view_frames(frame))]
        write_entry(out, views, frame, captures_info(captures))


def extent_points(captures: CaptureSet) -> np.ndarray:
    """Every view's measured points and silhouette points in the reference camera frame."""
    return np.concatenate([captures.measured_points(), *(
        captures.in_reference(i, silhouette_points(view.depth, view.mask, view.K))
        for i, view in enumerate(captures.views))])


def refit(frame: ObjectFrame, points: np.ndarray, logits: np.ndarray, threshold: float,
          settings: FrameSettings) -> ObjectFrame:
    """The frame re-fitted to measured points and the occupied voxels of logits decoded in ``frame``."""
    return refined_frame(frame, points, voxel_centers(logits.shape[0])[logits > threshold], settings)


def captures_info(captures: CaptureSet) -> dict:
    """What the report says about the input: the reference view's facts, every view's name and
    pose, and with several views each view's facts."""
    per_view = [capture_info(view, len(points)) for view, points in zip(captures.views, captures.view_points)]
    info = {**per_view[0], "capture": captures.name, **captures.info()}
    return {**info, "view_inputs": per_view} if captures.multiview else info


def capture_info(capture: Capture, measured_points: int) -> dict:
    """What the report says about one view of the input."""
    return {"capture": capture.name, "width": capture.width, "height": capture.height, "K": capture.K.tolist(),
            "depth_file": capture.depth_file, "mask_source": capture.mask_source, "measured_points": measured_points,
            "dropped_nonfinite_depth": capture.dropped_nonfinite_depth,
            "dropped_negative_depth": capture.dropped_negative_depth, "notes": list(capture.notes)}


def write_entry(out: Path, views: list[ConditioningView], frame: ObjectFrame, info: dict) -> None:
    """The views as a RenderedViews entry, the frame and a picture of the views (one row each)."""
    np.savez_compressed(out / "views.npz", rgb=np.stack([v.rgb for v in views]),
                        mask=np.stack([v.mask for v in views]), depth=np.stack([v.depth for v in views]))
    (out / "cameras.json").write_text(json.dumps([v.camera.to_dict() for v in views]))
    (out / "frame.json").write_text(json.dumps({"frame": frame.to_dict(), "info": info}, indent=1))
    Image.fromarray(np.concatenate([view_picture(v) for v in views], axis=0)).save(out / "conditioning.png")


def view_picture(view: ConditioningView) -> np.ndarray:
    """RGB, mask and depth side by side (depth: near dark, far light, unknown grey, free white)."""
    depth = view.depth
    measured = np.isfinite(depth) & (depth > 0)
    shade = np.full(depth.shape, 255.0)
    shade[~np.isfinite(depth)] = 160.0
    if measured.any():
        lo, hi = depth[measured].min(), depth[measured].max()
        shade[measured] = 20 + 180 * (depth[measured] - lo) / max(hi - lo, 1e-9)
    panels = [view.rgb, np.repeat(view.mask[..., None] * 255, 3, -1).astype(np.uint8),
              np.repeat(shade[..., None], 3, -1).astype(np.uint8)]
    return np.concatenate(panels, axis=1)


def load(entry: Path) -> CaptureViews:
    """Read an entry back."""
    with np.load(entry / "views.npz") as data:
        rgb, mask, depth = data["rgb"], data["mask"], data["depth"]
    cameras = [Camera.from_dict(c) for c in json.loads((entry / "cameras.json").read_text())]
    stored = json.loads((entry / "frame.json").read_text())
    return CaptureViews(rgb, mask, depth, cameras, None, ObjectFrame.from_dict(stored["frame"]), stored["info"])
