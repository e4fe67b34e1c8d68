"""Hand-made capture folders and small simulation settings shared by the capture tests."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from stages.capture.simulate import CaptureSettings, SensorModel
from stages.capture_result import WRITES
from tests.conftest import run_pipeline

H, W = 40, 48
K = [[60.0, 0.0, 24.0], [0.0, 60.0, 20.0], [0.0, 0.0, 1.0]]


def disc(radius: float = 9.0, centre: tuple[float, float] = (20.0, 24.0)) -> np.ndarray:
    """(H, W) bool disc."""
    rows, cols = np.indices((H, W))
    return (rows + 0.5 - centre[0]) ** 2 + (cols + 0.5 - centre[1]) ** 2 <= radius ** 2


def write_capture(folder: Path, depth: np.ndarray | None = None, rgb: np.ndarray | None = None,
                  mask: np.ndarray | None = None, camera: dict | None = None) -> Path:
    """A valid capture: a disc at 0.6 m on no background, with its mask, unless overridden."""
    folder.mkdir(parents=True, exist_ok=True)
    object_pixels = disc()
    depth = np.where(object_pixels, 0.6, 0.0).astype(np.float32) if depth is None else depth
    rgb = np.full((H, W, 3), 200, np.uint8) if rgb is None else rgb
    Image.fromarray(rgb).save(folder / "rgb.png")
    np.save(folder / "depth.npy", depth)
    Image.fromarray((object_pixels if mask is None else mask).astype(np.uint8) * 255).save(folder / "mask.png")
    (folder / "camera.json").write_text(json.dumps({"K": K, "up": [0, -1, 0]} if camera is None else camera))
    return folder


def small_settings(**changes) -> CaptureSettings:
    """Fast settings: an 80 x 64 image (focal 80) and the default sensor unless changed."""
    sensor = changes.pop("sensor", SensorModel())
    base = dict(width=80, height=64, focal=80.0, min_pixels=150, sensor=sensor)
    return CaptureSettings(**{**base, **changes})


def box_distance(points_cam: np.ndarray, object_to_camera: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) of camera-frame points to the box of half sizes `half` placed by
    the similarity object_to_camera."""
    scale = np.cbrt(np.linalg.det(object_to_camera[:3, :3]))
    rotation = object_to_camera[:3, :3] / scale
    local = (points_cam - object_to_camera[:3, 3]) @ rotation / scale
    q = np.abs(local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return scale * np.abs(outside + inside)


DEBUG_RECONSTRUCT = ("debug=default", "sampler.steps=4", "guidance.final_steps=2")
"""A tiny `pipeline.reconstruct` configuration for end-to-end tests."""


def reconstruct_debug(capture: Path, tmp_path: Path, extra: tuple[str, ...] = (),
                      files: tuple[str, ...] = WRITES) -> tuple[Path, dict]:
    """`python -m pipeline.reconstruct` on a capture under DEBUG_RECONSTRUCT and ``extra``
    overrides (outputs in tmp_path): its output folder, checked to hold exactly ``files``, and
    its report."""
    proc = run_pipeline([f"capture={capture}", *DEBUG_RECONSTRUCT, *extra], tmp_path, module="pipeline.reconstruct")
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "reconstruct" / capture.name
    assert sorted(p.name for p in out.iterdir()) == sorted(files)
    return out, json.loads((out / "report.json").read_text())
