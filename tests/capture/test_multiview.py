"""Multi-view captures (views/<name>/ with cam_to_world): simulated against their truth, read and
refused, the frame, the conditioning views the guidance reads, the report's fits and pooled
metrics, and `python -m pipeline.reconstruct` end to end in the world frame."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from stages import capture_observations
from stages.capture.frame import initial_frame
from stages.capture.io import CaptureError, MissingCaptureFile, capture_points, read_ground_truth
from stages.capture.multiview import VIEWS_DIR, read_capture_set, silhouette_agreement
from stages.capture.report import (DepthComparison, compare_depth, fitted_centre_scale, metrics_of,
                                   pooled_metrics, stacked)
from stages.capture.simulate import SensorModel, simulate_capture
from stages.datasets.captures import Captures, capture_fingerprint, is_capture_folder
from stages.inputs import views_used
from stages.rendering.render import render_depths
from tests.capture.util import DEBUG_RECONSTRUCT, reconstruct_debug, small_settings, write_capture
from tests.conftest import run_pipeline

BLOB = trimesh.creation.icosphere(3).apply_scale([1.0, 0.8, 0.6])
EXACT = SensorModel(sigma_base=0.0, sigma_quadratic=0.0, quantization="none", holes_mean=0.0)


@pytest.fixture(scope="module")
def exact3(tmp_path_factory) -> Path:
    """Three noiseless views of an ellipsoid."""
    return simulate_capture(BLOB, tmp_path_factory.mktemp("mv") / "blob", small_settings(sensor=EXACT, views=3), seed=5)


@pytest.fixture(scope="module")
def noisy2(tmp_path_factory) -> Path:
    """Two views with the default sensor."""
    return simulate_capture(BLOB, tmp_path_factory.mktemp("mv2") / "ellipsoid", small_settings(views=2), seed=6)


def _world(captures, index: int, points: np.ndarray) -> np.ndarray:
    T = captures.cam_to_world(index)
    return points @ T[:3, :3].T + T[:3, 3]


def test_simulated_views_agree_with_the_truth_in_the_world_frame(exact3):
    captures, truth = read_capture_set(exact3), read_ground_truth(exact3)
    assert captures.view_names == ("view0", "view1", "view2") and captures.multiview
    assert sorted(p.name for p in exact3.iterdir()) == ["ground_truth.json", "ground_truth.ply", VIEWS_DIR]
    world_mesh = trimesh.load(truth.mesh_path)
    for index, view in enumerate(captures.views):
        _, distance, _ = trimesh.proximity.closest_point(world_mesh, _world(captures, index, capture_points(view)[0]))
        assert np.max(distance) < 1e-5
        np.testing.assert_allclose(captures.cam_to_world(index), truth.info["views"][index]["cam_to_world"])
    assert not np.allclose(captures.cam_to_world(0), np.eye(4))
    np.testing.assert_allclose(truth.object_to_world, captures.cam_to_world(0) @ truth.object_to_camera, atol=1e-12)
    np.testing.assert_allclose(captures.up(), truth.info["pose"]["up"], atol=1e-9)


def test_views_are_turned_about_gravity_around_the_object(exact3):
    captures, truth = read_capture_set(exact3), read_ground_truth(exact3)
    centre = truth.object_to_world[:3, 3]
    up_world = captures.cam_to_world(0)[:3, :3] @ captures.up()
    offsets = [captures.cam_to_world(i)[:3, 3] - centre for i in range(3)]
    heights = [o @ up_world for o in offsets]
    assert np.ptp(heights) < 1e-9 and np.ptp([np.linalg.norm(o) for o in offsets]) < 1e-9
    flat = [o - (o @ up_world) * up_world for o in offsets]
    angles = sorted(np.degrees(np.arccos(np.clip(flat[0] @ f / np.linalg.norm(flat[0]) / np.linalg.norm(f), -1, 1)))
                    for f in flat[1:])
    assert angles[0] == pytest.approx(120, abs=10.01) and angles[1] == pytest.approx(120, abs=10.01)


def _copy(folder: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(folder, tmp_path / folder.name))


def _edit_camera(folder: Path, view: str, change) -> Path:
    path = folder / VIEWS_DIR / view / "camera.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


def test_a_view_without_a_pose_is_refused_naming_its_camera_json(exact3, tmp_path):
    folder = _copy(exact3, tmp_path)
    path = _edit_camera(folder, "view1", lambda d: d.pop("cam_to_world"))
    with pytest.raises(CaptureError, match="cam_to_world") as info:
        read_capture_set(folder)
    assert info.value.path == path


@pytest.mark.parametrize("pose, problem", [
    (np.diag([2.0, 2.0, 2.0, 1.0]), "rigid"), (np.diag([1.0, 1.0, -1.0, 1.0]), "rigid"),
    (np.eye(3), "4x4"), (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row")])
def test_a_pose_that_is_not_rigid_is_refused(exact3, tmp_path, pose, problem):
    folder = _copy(exact3, tmp_path)
    path = _edit_camera(folder, "view2", lambda d: d.update(cam_to_world=pose.tolist()))
    with pytest.raises(CaptureError, match=problem) as info:
        read_capture_set(folder)
    assert info.value.path == path


def test_views_whose_up_disagrees_are_refused(exact3, tmp_path):
    folder = _copy(exact3, tmp_path)
    path = _edit_camera(folder, "view1", lambda d: d.update(up=[1.0, 0.0, 0.0]))
    with pytest.raises(CaptureError, match="disagrees") as info:
        read_capture_set(folder)
    assert info.value.path == path


def test_simulated_views_land_in_each_others_silhouettes(exact3, noisy2):
    for folder in (exact3, noisy2):
        fractions = silhouette_agreement(read_capture_set(folder))
        assert np.all(np.isnan(np.diag(fractions))) and np.nanmin(fractions) > 0.95


def _pose_edit(change):
    """A camera.json edit: cam_to_world changed, gravity up dropped (so the pose check speaks first)."""
    def edit(data: dict) -> None:
        data["cam_to_world"] = change(np.array(data["cam_to_world"])).tolist()
        data.pop("up", None)
    return edit


def test_poses_given_the_common_wrong_ways_are_refused_with_the_mend(exact3, tmp_path):
    """Poses in OpenGL / Blender camera axes or a world-to-camera matrix put each view's points
    outside the other silhouettes; the result was written all the same (silhouette IoU 0.0 in the
    later views). Now refused naming the view and the mend; a pose a little off still reads."""
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    folder = _copy(exact3, tmp_path / "gl")
    for view in ("view0", "view1", "view2"):
        path = _edit_camera(folder, view, _pose_edit(lambda pose: pose @ flip))
    with pytest.raises(CaptureError, match="silhouettes 0% of the time") as info:
        read_capture_set(folder)
    assert info.value.path == folder / VIEWS_DIR / "view0" / "camera.json"
    assert str(info.value).endswith("with every pose read in OpenGL / Blender camera axes (y up, z backward) the views "
                                    "agree 100% of the time: negate the second and third columns of cam_to_world")
    folder = _copy(exact3, tmp_path / "w2c")
    path = _edit_camera(folder, "view2", _pose_edit(np.linalg.inv))
    with pytest.raises(CaptureError, match="with view2's pose read as world-to-camera the views agree") as info:
        read_capture_set(folder)
    assert info.value.path == path and str(info.value).endswith(": invert cam_to_world")
    turn = trimesh.transformations.rotation_matrix(np.radians(3.0), [0.0, 0.0, 1.0])
    folder = _copy(exact3, tmp_path / "near")
    _edit_camera(folder, "view1", _pose_edit(lambda pose: turn @ pose))
    assert np.nanmin(silhouette_agreement(read_capture_set(folder))) > 0.5


def test_views_next_to_a_single_view_or_no_view_are_refused(exact3, tmp_path):
    folder = _copy(exact3, tmp_path)
    write_capture(tmp_path / "single")
    shutil.copy(tmp_path / "single" / "rgb.png", folder / "rgb.png")
    with pytest.raises(CaptureError, match="ambiguous"):
        read_capture_set(folder)
    empty = tmp_path / "empty"
    (empty / VIEWS_DIR).mkdir(parents=True)
    with pytest.raises(MissingCaptureFile, match="no view folder"):
        read_capture_set(empty)


def test_a_single_view_is_a_set_of_one_in_its_camera_frame(tmp_path):
    captures = read_capture_set(write_capture(tmp_path / "one"))
    assert not captures.multiview and captures.view_names == ("one",)
    np.testing.assert_array_equal(captures.cam_to_world(0), np.eye(4))


def test_the_dataset_fingerprints_every_view(exact3, tmp_path):
    folder = _copy(exact3, tmp_path)
    assert is_capture_folder(folder) and [s.object_id for s in Captures(root=str(folder)).load()] == ["blob"]
    before = capture_fingerprint(folder)
    depth = folder / VIEWS_DIR / "view2" / "depth.npy"
    np.save(depth, np.load(depth) * 1.001)
    assert capture_fingerprint(folder) != before
    (folder / "ground_truth.json").write_text("{}")
    assert Captures(root=str(folder)).load()[0].fingerprint == capture_fingerprint(folder)


def test_the_frame_from_several_views_finds_the_object(noisy2):
    """Within the bias of an underside no camera sees (elevations 5-45 degrees: about 0.1 of the
    size upwards); a pose composed the wrong way round misses by more than the object's size."""
    captures, truth = read_capture_set(noisy2), read_ground_truth(noisy2)
    frame = initial_frame(capture_observations.extent_points(captures), captures.up(), front_filled=False)
    offset = np.linalg.norm(frame.translation - truth.object_to_camera[:3, 3]) / truth.info["size_m"]
    assert offset < 0.15 and abs(frame.scale / truth.scale - 1) < 0.2


def test_each_view_becomes_a_conditioning_view_whose_depth_is_the_truth(exact3, tmp_path):
    captures, truth = read_capture_set(exact3), read_ground_truth(exact3)
    frame = initial_frame(capture_observations.extent_points(captures), captures.up(), front_filled=False)
    views = [capture_observations.conditioning_view(v.rgb, v.mask, capture_points(v)[0], v.K,
                                                    frame.seen_from(captures.to_reference(i)))
             for i, v in enumerate(captures.views)]
    capture_observations.write_entry(tmp_path, views, frame, capture_observations.captures_info(captures))
    entry = capture_observations.load(tmp_path)
    assert entry.rgb.shape[0] == 3 and len(entry.cameras) == 3 and entry.info["views"] == list(captures.view_names)
    assert len(entry.info["view_inputs"]) == 3 and views_used(entry, 8) == [0, 1, 2] and views_used(entry, 1) == [0]
    reference = trimesh.load(truth.mesh_path).apply_transform(np.linalg.inv(captures.cam_to_world(0)))
    canonical = trimesh.Trimesh(frame.to_canonical(reference.vertices), reference.faces)
    for splat, rendered in zip(entry.depth, render_depths(canonical, entry.cameras)):
        both = np.isfinite(splat) & (splat > 0) & (rendered > 0)
        assert both.sum() > 100 and np.median(np.abs(splat[both] - rendered[both])) < 0.2 / 32


def test_centre_scale_fit_undoes_a_scale_about_the_centre(exact3):
    captures, truth = read_capture_set(exact3), read_ground_truth(exact3)
    canonical = trimesh.load(truth.mesh_path).apply_transform(np.linalg.inv(truth.object_to_world))
    scaled = truth.object_to_world.copy()
    scaled[:3, :3] *= 1.03
    comparisons, centres = [], []
    for index, view in enumerate(captures.views):
        to_camera = np.linalg.inv(captures.cam_to_world(index)) @ scaled
        mesh = canonical.copy().apply_transform(to_camera)
        comparisons.append(compare_depth(mesh, view.depth, view.mask, view.K, 0.3))
        centres.append(to_camera[:3, 3])
    factor = fitted_centre_scale(comparisons, [v.depth for v in captures.views], [v.K for v in captures.views],
                                 centres, 0.1)
    assert factor == pytest.approx(1 / 1.03, rel=0.01)
    assert fitted_centre_scale(comparisons, [v.depth for v in captures.views], [v.K for v in captures.views],
                               centres, 0.01) == pytest.approx(1 / 1.01)


def test_pooled_metrics_count_every_views_pixels():
    mask = np.zeros((4, 4), bool)
    mask[:2] = True
    residual = np.full((4, 4), np.nan)
    residual[0] = 0.001
    full = DepthComparison(mask.copy(), residual, mask.copy(), 0.002)
    empty = DepthComparison(np.zeros((4, 4), bool), np.full((4, 4), np.nan), mask.copy(), 0.002)
    pooled = pooled_metrics([full, empty], [mask, mask])
    assert pooled["silhouette_iou"] == pytest.approx(0.5) and pooled["coverage"] == pytest.approx(4 / 16)
    assert pooled["measured_pixels"] == 16 and pooled["empty"] == 0
    assert pooled_metrics([full], [mask]) == metrics_of(full, mask)
    picture = stacked([np.zeros((3, 5, 3), np.uint8), np.zeros((2, 7, 3), np.uint8)], ["a", "b"])
    assert picture.shape[1] == 7 and picture.shape[0] > 5


def test_reconstruct_a_two_view_capture_in_the_world_frame(noisy2, tmp_path):
    out, report = reconstruct_debug(noisy2, tmp_path)
    assert [v["view"] for v in report["views"]] == ["view0", "view1"]
    assert report["input"]["views"] == ["view0", "view1"] and len(report["input"]["cam_to_world"]) == 2
    captures, truth = read_capture_set(noisy2), read_ground_truth(noisy2)
    np.testing.assert_allclose(report["object_to_world"],
                               captures.cam_to_world(0) @ np.asarray(report["object_to_camera"]), atol=1e-9)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    centre = truth.object_to_world[:3, 3]
    assert np.linalg.norm(np.median(mesh.vertices, axis=0) - centre) < 0.5 * truth.info["size_m"]
    assert Image.open(out / "overlay.png").height > 2 * 240


def test_fusing_views_needs_the_same_view_count_in_every_object():
    from types import SimpleNamespace

    from stages.methods.base import conditions

    objects = [SimpleNamespace(cameras=[None, None]), SimpleNamespace(cameras=[None])]
    with pytest.raises(ValueError, match=r"have \[1, 2\] views"):
        conditions(None, objects, 2, False)


def test_a_multi_view_method_fuses_every_view_of_a_capture(noisy2, tmp_path):
    proc = run_pipeline([f"capture={noisy2}", *DEBUG_RECONSTRUCT, "method=ours_mv"], tmp_path,
                        module="pipeline.reconstruct")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "reconstruct" / "ellipsoid" / "report.json").read_text())
    assert report["method"] == "ours_mv" and report["settings"]["observability.num_views"] == 8
    used = [json.loads(path.read_text()) for path in (tmp_path / "cache" / "sample").rglob("views_used.json")]
    assert used and set(used) == {2}
