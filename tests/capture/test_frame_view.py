"""The object frame of a capture and its conditioning view: estimated against the simulated
truth, up handling, the virtual camera's homography, the splatted depth the guidance reads."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from stages.capture.frame import (UP_DEFAULT_NOTE, UP_FROM_CAPTURE, FrameSettings, ObjectFrame, gravity_rotation,
                                  initial_frame, refined_frame, silhouette_points)
from stages.capture.io import capture_points, read_capture, read_ground_truth
from stages.capture.simulate import SensorModel, simulate_capture
from stages.capture.view import ViewSettings, conditioning_view, homography, map_pixels, virtual_camera, warp
from stages.datasets.meshing import occupancy_grid, voxel_centers
from stages.observations import from_views
from tests.capture.util import small_settings

CYLINDER = trimesh.creation.cylinder(radius=0.35, height=1.0, sections=48)
"""Upright and round: its bounding box is the same in every horizontal axes, so the simulated
object_to_camera is the frame the estimate aims at, whatever yaw either picks."""
TRANSLATION_TOL = 0.08
"""Initial estimate: centre error at most this fraction of the object's largest side."""
SCALE_TOL = 0.12
"""Initial estimate: scale within this relative error."""
REFINED_TOL = 0.03
"""Re-fit to the true shape: centre and relative scale within this (about one voxel of 32)."""


@pytest.fixture(scope="module")
def upright(tmp_path_factory):
    """An upright cylinder (no tilt) captured in 160 x 128 px with the default sensor."""
    settings = small_settings(width=160, height=128, focal=160.0, max_tilt_deg=0.0, min_pixels=600)
    return simulate_capture(CYLINDER, tmp_path_factory.mktemp("frame") / "cylinder", settings, seed=3)


def _object_points(capture) -> np.ndarray:
    """The measured points and the silhouette's (what the capture stage gives the frame)."""
    points, _ = capture_points(capture)
    return np.concatenate([points, silhouette_points(capture.depth, capture.mask, capture.K)])


def _errors(frame: ObjectFrame, truth) -> tuple[float, float]:
    """Centre error over the largest side, and relative scale error."""
    size = truth.info["size_m"]
    return (float(np.linalg.norm(frame.translation - truth.object_to_camera[:3, 3])) / size,
            abs(frame.scale / truth.scale - 1))


def test_initial_frame_is_close_to_the_simulated_pose(upright):
    capture, truth = read_capture(upright), read_ground_truth(upright)
    frame = initial_frame(_object_points(capture), capture.up)
    offset, scale = _errors(frame, truth)
    assert offset <= TRANSLATION_TOL and scale <= SCALE_TOL, (offset, scale)
    np.testing.assert_allclose(frame.rotation[:, 2], capture.up, atol=1e-9)
    assert frame.up_source == UP_FROM_CAPTURE


def test_refit_to_the_true_shape_recovers_the_pose(upright):
    capture, truth = read_capture(upright), read_ground_truth(upright)
    points = _object_points(capture)
    frames = [initial_frame(points, capture.up)]
    for _ in range(2):
        gt_canonical = trimesh.load(truth.mesh_path).apply_transform(np.linalg.inv(frames[-1].object_to_camera))
        frames.append(refined_frame(frames[-1], points, voxel_centers(32)[occupancy_grid(gt_canonical, 32)]))
    errors = [_errors(f, truth) for f in frames]
    print(errors)
    assert max(errors[-1]) <= REFINED_TOL and errors[-1][0] < errors[0][0], errors


def test_without_up_the_camera_y_axis_is_up_and_the_report_says_so(upright):
    capture = read_capture(upright)
    frame = initial_frame(_object_points(capture), None)
    np.testing.assert_allclose(frame.up, [0.0, -1.0, 0.0])
    np.testing.assert_allclose(frame.rotation[:, 2], [0.0, -1.0, 0.0], atol=1e-9)
    assert frame.up_source == UP_DEFAULT_NOTE and "[0, -1, 0]" in frame.up_source
    other = initial_frame(_object_points(capture), None, FrameSettings(default_up=(0.0, 0.0, -2.0)))
    np.testing.assert_allclose(other.up, [0.0, 0.0, -1.0])


def test_rotation_is_right_handed_up_and_faces_the_camera():
    up, centre = np.array([0.1, -0.9, -0.3]), np.array([0.05, 0.02, 0.8])
    R = gravity_rotation(up / np.linalg.norm(up), centre)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], up / np.linalg.norm(up))
    assert R[:, 0] @ -centre > 0 and abs(R[:, 1] @ -centre) < 1e-12
    straight_down = gravity_rotation(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(straight_down.T @ straight_down, np.eye(3), atol=1e-12)


def test_frame_maps_canonical_to_camera_and_back():
    frame = initial_frame(np.random.default_rng(0).normal([0.1, 0, 1.0], 0.05, (200, 3)), np.array([0, -1.0, 0]))
    points = np.random.default_rng(1).uniform(-0.5, 0.5, (10, 3))
    np.testing.assert_allclose(frame.to_canonical(frame.to_camera(points)), points, atol=1e-12)
    same = ObjectFrame.from_dict(frame.to_dict())
    np.testing.assert_array_equal(same.object_to_camera, frame.object_to_camera)
    camera = frame.capture_camera(np.diag([100.0, 100.0, 1.0]), 64, 48)
    np.testing.assert_allclose(camera.world_to_cam[:3, :3] @ points[0] + camera.world_to_cam[:3, 3],
                               frame.to_camera(points[:1])[0] / frame.scale, atol=1e-12)


def test_silhouette_points_fill_the_mask_at_the_nearest_depth():
    depth = np.zeros((5, 6))
    depth[1:4, 1:3] = 0.5
    mask = np.zeros((5, 6), bool)
    mask[1:4, 1:5] = True
    points = silhouette_points(depth, mask, np.array([[10.0, 0, 3], [0, 10.0, 2.5], [0, 0, 1]]))
    assert len(points) == 6 and np.allclose(points[:, 2], 0.5)


def test_homography_maps_virtual_pixels_onto_the_same_rays():
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    K_v = np.array([[700.0, 0, 128], [0, 700.0, 128], [0, 0, 1]])
    angle = np.radians(20)
    to_capture = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    H = homography(K, to_capture, K_v)
    point = np.array([0.13, -0.04, 0.9])
    in_virtual = K_v @ (to_capture.T @ point)
    in_capture = K @ point
    mapped = H @ in_virtual
    np.testing.assert_allclose(mapped[:2] / mapped[2], in_capture[:2] / in_capture[2], atol=1e-9)
    x, y, forward = map_pixels(np.eye(3), 4)
    np.testing.assert_allclose(x[0], [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(y[:, 0], x[0])
    assert forward.all()


def test_identity_warp_returns_the_image_and_outside_is_flagged():
    image = np.random.default_rng(0).integers(0, 255, (8, 8, 3)).astype(np.float64)
    warped, inside = warp(image, np.eye(3), 8)
    np.testing.assert_allclose(warped, image, atol=1e-9)
    assert inside.all()
    shifted, inside = warp(image, np.array([[1.0, 0, 4], [0, 1, 0], [0, 0, 1]]), 8)
    np.testing.assert_allclose(shifted[:, :4], image[:, 4:], atol=1e-9)
    assert inside[:, :4].all() and not inside[:, 5:].any()


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A capture without sensor noise, holes or quantisation (exact depth of every object pixel
    but the silhouette and grazing ones)."""
    sensor = SensorModel(sigma_base=0.0, sigma_quadratic=0.0, quantization="none", holes_mean=0.0)
    return simulate_capture(CYLINDER, tmp_path_factory.mktemp("clean") / "cylinder",
                            small_settings(width=160, height=128, focal=160.0, sensor=sensor), seed=5)


def test_conditioning_view_frames_the_object_like_the_training_views(clean):
    capture = read_capture(clean)
    points, _ = capture_points(capture)
    frame = initial_frame(points, capture.up)
    settings = ViewSettings()
    view = conditioning_view(capture.rgb, capture.mask, points, capture.K, frame, settings)
    camera, _ = virtual_camera(frame, settings)
    distance = float(np.linalg.norm(camera.center))
    assert camera.K[0, 0] == pytest.approx(settings.focal * distance / settings.distance)
    np.testing.assert_allclose(camera.world_to_cam[:3, :3] @ np.zeros(3) + camera.world_to_cam[:3, 3],
                               [0, 0, distance], atol=1e-9)
    assert abs(camera.cam_to_world[2, 0]) < 1e-9
    rows, cols = np.nonzero(view.mask)
    assert abs(rows.mean() - 128) < 20 and abs(cols.mean() - 128) < 20
    assert (view.rgb[~view.mask] >= 250).mean() > 0.95


def test_splatted_depth_gives_the_measured_points_and_only_true_free_rays(clean):
    capture = read_capture(clean)
    points, _ = capture_points(capture)
    frame = initial_frame(points, capture.up)
    view = conditioning_view(capture.rgb, capture.mask, points, capture.K, frame)
    rays = from_views(view.depth[None], [view.camera], [0], background=True)
    measured = frame.to_canonical(points)
    nearest, _ = cKDTree(measured).query(rays.points)
    depth = (rays.points - view.camera.center) @ view.camera.cam_to_world[:3, 2]
    assert (nearest <= 0.75 * depth / view.camera.K[0, 0] + 1e-9).all()
    assert len(rays) > 0.5 * min(len(points), int(view.mask.sum()))
    assert np.isnan(view.depth[view.mask]).any()
    assert not (view.mask & (view.depth == 0)).any()
    assert len(rays.background_dirs) == int((view.depth == 0).sum())
