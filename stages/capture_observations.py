"""Stage "capture observations": an RGB-D capture made into the views the sampling stage reads.

The capture (camera frame, metres) gets an object frame estimated from its measured points and
the rest of its silhouette (stages.capture.frame), and its photo becomes one conditioning view
in the canonical frame (stages.capture.view): the same artifact type as "render observations"
(RGB, mask, depth and camera of each view), so the sampling and decoding stages run on it
unchanged. Its depth is the virtual view's splatted
measurement, NaN where unknown (no background ray, no point: stages.observations.from_views
counts neither).

The same module declares the refinement rounds of the frame (node config `captures.refine_round`
> 0, set by the capture graph): stage "capture_refine" re-fits the frame to the measured points
and to the shape decoded in the previous round's frame (`refined_frame`), and makes the view
again under it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from PIL import Image

from pipeline.stage import Stage
from stages.capture.frame import FrameSettings, ObjectFrame, initial_frame, refined_frame, silhouette_points
from stages.capture.io import Capture, capture_points
from stages.capture.view import ConditioningView, ViewSettings, conditioning_view
from stages.datasets.meshing import voxel_centers
from stages.render_observations import RenderedViews
from stages.rendering.cameras import Camera

REFINE_ROUND = "captures.refine_round"
READS = ("captures.frame", "captures.view", "dataset.extent")
WRITES = ("views.npz", "cameras.json", "frame.json", "conditioning.png")


@dataclass
class CaptureViews(RenderedViews):
    """One capture's conditioning view (V = 1) in the canonical frame, as RenderedViews (no
    ground truth: gt_path is None; depth NaN where unknown), with the frame it was made under.

    Fields:
        frame: the estimated object frame (canonical cube -> camera frame).
        info: the capture's name, image size, K, mask source, drop counts and reader notes.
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
    return FrameSettings(extent=float(cfg.dataset.extent), default_up=tuple(f.default_up), trim=float(f.trim))


def view_settings(cfg: DictConfig) -> ViewSettings:
    """The virtual view's settings from the config."""
    v = cfg.captures.view
    return ViewSettings(size=int(v.size), focal=float(v.focal), distance=float(v.distance))


def compute(ctx, objects: list, upstream: dict, out_dirs: list[Path]) -> None:
    """Estimate (or re-fit) each capture's frame and write its conditioning view."""
    cfg = ctx.cfg
    for k, (spec, out) in enumerate(zip(objects, out_dirs)):
        capture: Capture = spec.load()
        points, _ = capture_points(capture)
        extent = np.concatenate([points, silhouette_points(capture.depth, capture.mask, capture.K)])
        if refine_round(cfg) == 0:
            frame = initial_frame(extent, capture.up, frame_settings(cfg))
        else:
            frame = refit(upstream["render_observations"][k].frame, extent, upstream["decode"][k].logits,
                          float(cfg.decode.threshold), frame_settings(cfg))
        view = conditioning_view(capture.rgb, capture.mask, points, capture.K, frame, view_settings(cfg))
        write_entry(out, view, frame, capture_info(capture, len(points)))


def refit(frame: ObjectFrame, points: np.ndarray, logits: np.ndarray, threshold: float,
          settings: FrameSettings) -> ObjectFrame:
    """The frame re-fitted to measured points and the occupied voxels of logits decoded in ``frame``."""
    return refined_frame(frame, points, voxel_centers(logits.shape[0])[logits > threshold], settings)


def capture_info(capture: Capture, measured_points: int) -> dict:
    """What the report says about the input."""
    return {"capture": capture.name, "width": capture.width, "height": capture.height, "K": capture.K.tolist(),
            "depth_file": capture.depth_file, "mask_source": capture.mask_source, "measured_points": measured_points,
            "dropped_nonfinite_depth": capture.dropped_nonfinite_depth,
            "dropped_negative_depth": capture.dropped_negative_depth, "notes": list(capture.notes)}


def write_entry(out: Path, view: ConditioningView, frame: ObjectFrame, info: dict) -> None:
    """The view as a one-view RenderedViews entry, the frame and a picture of the view."""
    np.savez_compressed(out / "views.npz", rgb=view.rgb[None], mask=view.mask[None], depth=view.depth[None])
    (out / "cameras.json").write_text(json.dumps([view.camera.to_dict()]))
    (out / "frame.json").write_text(json.dumps({"frame": frame.to_dict(), "info": info}, indent=1))
    Image.fromarray(view_picture(view)).save(out / "conditioning.png")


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
