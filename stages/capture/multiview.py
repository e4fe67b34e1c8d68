"""A capture of one or several views of one object, in one frame.

A capture folder is either one view (rgb.png, depth, mask.png, camera.json: stages.capture.io)
or a folder `views/` of such view folders, each camera.json with its rigid `cam_to_world`
pose (metres)::

    my_capture/
      views/
        front/   rgb.png  depth.npy  [mask.png]  camera.json  {"K": ..., "cam_to_world": 4x4, ["up": ...]}
        left/    ...

The views are taken in name order; the first is the **reference**: its photo conditions the
backbone and the object's frame is estimated in its camera frame (the other views' points are
moved there by their poses). Results are written in the **world frame** of `cam_to_world`;
for one view without a pose that is its camera frame. Gravity `up` may be given by any view
(in its own camera axes); the views that give it must agree with the first that does within
`UP_AGREEMENT_DEG`, and their mean is used.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage

from stages.capture.frame import ObjectFrame
from stages.capture.io import (CAMERA_FILE, CAPTURE_FILES, DEPTH_NPY, DEPTH_PNG, MASK_FILE, RGB_FILES, Capture,
                               CaptureError, MissingCaptureFile, ObjectRule, capture_points, read_capture)
from stages.metrics.alignment import transform_points
from stages.rendering.cameras import POSE_MISREADINGS, Camera, angle_between_deg, project

VIEWS_DIR = "views"
VIEW_FILES = (*RGB_FILES, DEPTH_NPY, DEPTH_PNG, MASK_FILE, CAMERA_FILE)
UP_AGREEMENT_DEG = 5.0
"""Views giving gravity up may disagree by at most this angle (once rotated into one frame)."""
MIN_SILHOUETTE_AGREEMENT = 0.25
"""A view whose object points land in the other views' silhouettes less often than this (on
average over them) has a wrong pose: every point of the object lies inside every silhouette."""
AGREEMENT_POINTS = 2000
"""Object points per view used to measure the agreement."""
AGREEMENT_MARGIN = 0.02
"""Silhouettes are widened by this fraction of the image diagonal (at least 2 pixels) for pose
and mask error."""


@dataclass
class CaptureSet:
    """The views of one capture and their poses.

    Fields:
        folder: the capture folder.
        name: its name.
        views: the views (Capture each), the reference first.
        view_names: their folder names (the capture's own name for a single view).
    """

    folder: Path
    name: str
    views: tuple[Capture, ...]
    view_names: tuple[str, ...]

    @property
    def reference(self) -> Capture:
        """The view whose photo conditions the backbone and whose camera frame holds the frame estimate."""
        return self.views[0]

    @property
    def multiview(self) -> bool:
        """Whether the capture has several views."""
        return len(self.views) > 1

    def cam_to_world(self, index: int) -> np.ndarray:
        """View ``index``'s camera-to-world pose (identity for a single view without one)."""
        pose = self.views[index].cam_to_world
        return np.eye(4) if pose is None else pose

    def to_reference(self, index: int) -> np.ndarray:
        """The rigid map from view ``index``'s camera frame to the reference's."""
        return np.linalg.inv(self.cam_to_world(0)) @ self.cam_to_world(index)

    def in_reference(self, index: int, points: np.ndarray) -> np.ndarray:
        """View ``index``'s camera-frame points (N, 3) in the reference camera frame."""
        return transform_points(points, self.to_reference(index))

    def view_frames(self, frame: ObjectFrame) -> list[ObjectFrame]:
        """``frame`` (in the reference camera frame) as each view's camera sees it, in view order."""
        return [frame.seen_from(self.to_reference(i)) for i in range(len(self.views))]

    @cached_property
    def view_points(self) -> tuple[np.ndarray, ...]:
        """Each view's measured object points (N_i, 3) in its own camera frame."""
        return tuple(capture_points(view)[0] for view in self.views)

    def measured_points(self) -> np.ndarray:
        """Every view's measured object points (N, 3) in the reference camera frame."""
        return np.concatenate([self.in_reference(i, points) for i, points in enumerate(self.view_points)])

    def given_ups(self) -> list[tuple[int, np.ndarray]]:
        """(view index, its gravity up rotated into reference camera axes) of every view giving one."""
        return [(i, self.to_reference(i)[:3, :3] @ v.up) for i, v in enumerate(self.views) if v.up is not None]

    def up(self) -> np.ndarray | None:
        """Gravity up in reference camera axes: the mean of the views' (rotated), None when none gives one."""
        given = [up for _, up in self.given_ups()]
        if not given:
            return None
        mean = np.mean(given, axis=0)
        return mean / np.linalg.norm(mean)

    def info(self) -> dict:
        """The views' names and poses, for the report."""
        return {"views": list(self.view_names), "cam_to_world": [self.cam_to_world(i).tolist()
                                                                 for i in range(len(self.views))]}


def has_views(folder: Path) -> bool:
    """Whether a folder holds a `views/` folder of views."""
    return (folder / VIEWS_DIR).is_dir()


def read_capture_set(folder: str | Path, find_object: bool = True, rule: ObjectRule = ObjectRule()) -> CaptureSet:
    """Read and validate a capture folder of one view or of `views/` (module docstring); every
    view is checked as `read_capture` checks one, and in `views/` each needs `cam_to_world`.
    Raises CaptureError naming the file at fault."""
    folder = Path(folder)
    if not has_views(folder):
        capture = read_capture(folder, find_object, rule)
        return CaptureSet(folder, folder.name, (capture,), (folder.name,))
    _refuse_mixed(folder)
    view_folders = _view_folders(folder / VIEWS_DIR)
    views = tuple(read_capture(view, find_object, rule) for view in view_folders)
    for view, capture in zip(view_folders, views):
        if capture.cam_to_world is None:
            raise CaptureError(view / CAMERA_FILE, 'no "cam_to_world" (the 4x4 rigid camera-to-world pose in metres): '
                                                   f"every view in {VIEWS_DIR}/ needs one")
    captures = CaptureSet(folder, folder.name, views, tuple(v.name for v in view_folders))
    _check_up_agreement(captures, view_folders)
    _check_silhouette_agreement(captures, view_folders)
    return captures


def silhouette_agreement(captures: CaptureSet, poses: list[np.ndarray] | None = None) -> np.ndarray:
    """(V, V) fractions: entry (j, i) is how many of view j's object points (up to
    AGREEMENT_POINTS) land, through the poses (the views' own by default), in front of camera i and
    inside its silhouette widened by AGREEMENT_MARGIN; the diagonal is NaN. Every point of an
    object lies inside each silhouette of it, so correct poses give fractions near 1."""
    poses = poses or [captures.cam_to_world(i) for i in range(len(captures.views))]
    cameras = [Camera(view.K, pose, view.width, view.height) for view, pose in zip(captures.views, poses)]
    near = [_widened(view.mask) for view in captures.views]
    fractions = np.full((len(poses),) * 2, np.nan)
    for j, points in enumerate(captures.view_points):
        world = transform_points(points[:: max(1, len(points) // AGREEMENT_POINTS)], poses[j])
        for i, camera in enumerate(cameras):
            if i != j:
                fractions[j, i] = _inside(world, camera, near[i])
    return fractions


def _widened(mask: np.ndarray) -> np.ndarray:
    """The mask grown by AGREEMENT_MARGIN of the image diagonal (at least 2 pixels)."""
    margin = max(2.0, AGREEMENT_MARGIN * float(np.hypot(*mask.shape)))
    return ndimage.distance_transform_edt(~mask) <= margin


def _inside(points: np.ndarray, camera: Camera, mask: np.ndarray) -> float:
    """The fraction of world points in front of ``camera`` whose pixel lies in ``mask``
    (`project` puts the depth of points behind the camera at its floor, 1e-6)."""
    cols, rows, z = project(points, camera)
    seen = (z > 1e-6) & (cols >= 0) & (cols < mask.shape[1]) & (rows >= 0) & (rows < mask.shape[0])
    return float(mask[rows[seen], cols[seen]].sum()) / max(len(points), 1)


def _check_silhouette_agreement(captures: CaptureSet, view_folders: list[Path]) -> None:
    """Each view's object points land in the other views' silhouettes (MIN_SILHOUETTE_AGREEMENT on
    average), else its cam_to_world is wrong: the error names the view that agrees least, and the
    common misreading of the poses (POSE_MISREADINGS) that would make the views agree, if one does.
    Skipped where a view has no mask."""
    if any(view.mask is None for view in captures.views):
        return
    agreement = np.nanmean(silhouette_agreement(captures), axis=1)
    worst = int(np.argmin(agreement))
    if agreement[worst] >= MIN_SILHOUETTE_AGREEMENT:
        return
    raise CaptureError(view_folders[worst] / CAMERA_FILE,
                       f"its object points land in the other views' silhouettes {agreement[worst]:.0%} of the time "
                       f"(at least {MIN_SILHOUETTE_AGREEMENT:.0%} expected; every point of the object lies inside each "
                       "silhouette): its cam_to_world looks wrong (camera to world, OpenCV camera axes x right, y down, "
                       f"z forward, metres){_misreading_hint(captures, worst)}")


def _misreading_hint(captures: CaptureSet, worst: int) -> str:
    """Advice naming the first misreading, of every pose or of view ``worst``'s alone, under which
    the views would agree ('' if none)."""
    poses = [captures.cam_to_world(i) for i in range(len(captures.views))]
    for reading, mend, read in POSE_MISREADINGS:
        for which, changed in (("every pose", range(len(poses))), (f"{captures.view_names[worst]}'s pose", [worst])):
            trial = [read(p) if i in changed else p for i, p in enumerate(poses)]
            score = float(np.nanmean(silhouette_agreement(captures, trial)))
            if score >= 2 * MIN_SILHOUETTE_AGREEMENT:
                return f"; with {which} read {reading} the views agree {score:.0%} of the time: {mend}"
    return ""


def _refuse_mixed(folder: Path) -> None:
    """A folder with `views/` must not also hold a single view's files (ambiguous)."""
    present = [name for name in VIEW_FILES if (folder / name).is_file()]
    if present:
        raise CaptureError(folder, f"holds both {VIEWS_DIR}/ and a single view's {', '.join(present)}: ambiguous, "
                                   f"move the single view into {VIEWS_DIR}/<name>/ with a cam_to_world")


def _view_folders(views: Path) -> list[Path]:
    """The non-hidden sub-folders of `views/`, in name order (at least one)."""
    folders = sorted(p for p in views.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not folders:
        raise MissingCaptureFile(views, f"holds no view folder (each: {CAPTURE_FILES})")
    return folders


def _check_up_agreement(captures: CaptureSet, view_folders: list[Path]) -> None:
    """Views that give gravity up agree with the first that gives it within UP_AGREEMENT_DEG,
    once in the reference frame (the error names the later view)."""
    given = [(view_folders[i], up) for i, up in captures.given_ups()]
    for view, up in given[1:]:
        angle = angle_between_deg(up, given[0][1])
        if angle > UP_AGREEMENT_DEG:
            raise CaptureError(view / CAMERA_FILE, f'"up" disagrees with {given[0][0].name}\'s by {angle:.1f} degrees '
                                                   f"(at most {UP_AGREEMENT_DEG}) once rotated by cam_to_world: check "
                                                   "up and cam_to_world")
