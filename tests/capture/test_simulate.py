"""simulate_capture: what it writes reads back consistently, matches the ground truth, is
deterministic, atomic, and refuses what it should."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from pipeline.config import REPO_ROOT
from stages.capture import simulate as simulate_module
from stages.capture.io import capture_points, read_capture, read_ground_truth
from stages.capture.simulate import (CaptureExistsError, CaptureSettings, PlacementError, SensorModel,
                                     ray_cast_depth, settings_from_config, simulate_capture)
from stages.datasets.meshing import normalize_to_canonical
from stages.rendering.render import render_mesh
from tests.capture.util import box_distance, small_settings
from tests.conftest import compose_config

BOX = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
HALF = np.array([1.0, 0.6, 0.4]) * 0.9 / 2  # the box's half sizes after normalize_to_canonical(extent 0.9)
TORUS = trimesh.creation.torus(0.3, 0.12)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory) -> Path:
    """One capture of a torus with the default sensor."""
    return simulate_capture(TORUS, tmp_path_factory.mktemp("noisy") / "torus", small_settings(), seed=1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_round_trip_sizes_intrinsics_and_up(noisy):
    settings = small_settings()
    capture = read_capture(noisy)
    truth = read_ground_truth(noisy)
    assert capture.rgb.shape == (settings.height, settings.width, 3) and capture.depth.shape == capture.mask.shape
    np.testing.assert_array_equal(capture.K, settings.K)
    assert capture.mask_source == "mask.png" and capture.mask.sum() >= settings.min_pixels
    assert not (capture.depth > 0)[~capture.mask].any()
    np.testing.assert_allclose(capture.up, truth.info["pose"]["up"])
    assert np.linalg.norm(capture.up) == pytest.approx(1.0)
    object_z = truth.object_to_camera[:3, 2]
    assert _angle_deg(capture.up, object_z) <= settings.max_tilt_deg + 1e-6
    assert 0.05 <= truth.info["size_m"] <= 0.40 and 0.4 <= truth.object_to_camera[2, 3] <= 1.5
    assert (capture.rgb[capture.mask] < 250).any()
    assert (capture.rgb[~ndimage.binary_dilation(capture.mask, iterations=2)] == 255).all()


def test_ground_truth_mesh_is_the_canonical_mesh_placed(noisy):
    truth = read_ground_truth(noisy)
    placed = trimesh.load(truth.mesh_path, process=False)
    canonical = normalize_to_canonical(TORUS, 0.9)
    expected = canonical.vertices @ truth.object_to_camera[:3, :3].T + truth.object_to_camera[:3, 3]
    np.testing.assert_allclose(placed.vertices, expected, atol=1e-9)
    assert truth.scale == pytest.approx(truth.info["size_m"] / 0.9)
    assert np.linalg.det(truth.object_to_camera[:3, :3]) == pytest.approx(truth.scale ** 3)


def test_a_gltf_file_stands_on_its_y_axis(tmp_path):
    """glTF is y up: the box written as Blender writes it is placed as the z-up box is."""
    path = tmp_path / "box.glb"
    BOX.copy().apply_transform(np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)).export(path)
    truth = read_ground_truth(simulate_capture(path, tmp_path / "capture", small_settings(), seed=3))
    placed = trimesh.load(truth.mesh_path, process=False)
    expected = normalize_to_canonical(BOX, 0.9).vertices @ truth.object_to_camera[:3, :3].T + truth.object_to_camera[:3, 3]
    assert truth.info["mesh_up"] == "+y"
    np.testing.assert_allclose(np.sort(placed.vertices, axis=0), np.sort(expected, axis=0), atol=1e-6)
    with pytest.raises(ValueError, match=r"up='y': must be one of"):
        simulate_capture(path, tmp_path / "refused", small_settings(), up="y")
    assert not (tmp_path / "refused").exists()


@pytest.mark.parametrize("quantization, bound", [("none", 2e-4), ("metric", 0.5e-3 * 1.05 + 2e-4)])
def test_noiseless_points_lie_on_the_ground_truth_mesh(tmp_path, quantization, bound):
    sensor = SensorModel(sigma_base=0.0, sigma_quadratic=0.0, quantization=quantization, holes_mean=0.0)
    folder = simulate_capture(BOX, tmp_path / "box", small_settings(sensor=sensor), seed=2)
    points, _ = capture_points(read_capture(folder))
    distance = box_distance(points, read_ground_truth(folder).object_to_camera, HALF)
    assert len(points) > 100 and distance.max() < bound


def test_noisy_depth_stays_within_the_noise_model(noisy):
    capture, truth = read_capture(noisy), read_ground_truth(noisy)
    mesh = trimesh.load(truth.mesh_path, process=False)
    clean, _ = ray_cast_depth(mesh, capture.K, capture.width, capture.height)
    kept = capture.depth > 0
    sensor = small_settings().sensor
    sigma = sensor.sigma(clean[kept])
    residual = capture.depth[kept] - clean[kept]
    assert np.mean(np.abs(residual) <= 4 * sigma + sensor.depth_step / 2) > 0.995
    assert np.std(residual / sigma) == pytest.approx(1.0, abs=0.15)


def test_the_sensor_dropped_grazing_and_edge_pixels(noisy):
    capture, truth = read_capture(noisy), read_ground_truth(noisy)
    _, incidence = ray_cast_depth(trimesh.load(truth.mesh_path, process=False), capture.K, capture.width,
                                  capture.height)
    reading = capture.depth > 0
    grazing = incidence > small_settings().sensor.max_incidence_deg
    silhouette = capture.mask & ~ndimage.binary_erosion(capture.mask)
    assert grazing.any() and silhouette.any()
    assert not reading[grazing].any() and not reading[silhouette].any()
    assert truth.info["sensor_dropped"]["edges"] >= silhouette.sum()


def test_photo_and_mask_agree(noisy):
    capture = read_capture(noisy)
    rendered = render_mesh(trimesh.load(read_ground_truth(noisy).mesh_path, process=False), capture.camera()).mask
    assert (rendered & capture.mask).sum() / (rendered | capture.mask).sum() > 0.9


def test_the_photo_has_the_mesh_colours(tmp_path):
    red = TORUS.copy()
    red.visual.vertex_colors = [220, 30, 30, 255]
    capture = read_capture(simulate_capture(red, tmp_path / "red", small_settings()))
    r, g, b = capture.rgb[capture.mask].astype(float).mean(axis=0)
    assert r > g + 60 and r > b + 60


def test_maskless_simulated_capture_finds_the_whole_object(noisy, tmp_path):
    folder = Path(shutil.copytree(noisy, tmp_path / "copy"))
    (folder / "mask.png").unlink()
    capture = read_capture(folder)
    assert capture.mask_source == "depth components"
    np.testing.assert_array_equal(capture.mask, capture.depth > 0)


def test_the_reader_never_opens_the_ground_truth(noisy, tmp_path):
    folder = Path(shutil.copytree(noisy, tmp_path / "copy"))
    (folder / "ground_truth.json").write_text("{broken")
    (folder / "ground_truth.ply").unlink()
    np.testing.assert_array_equal(read_capture(folder).depth, read_capture(noisy).depth)


def test_same_seed_same_capture_other_seed_other_pose(tmp_path):
    a = simulate_capture(BOX, tmp_path / "a", small_settings(), seed=5)
    b = simulate_capture(BOX, tmp_path / "b", small_settings(), seed=5)
    c = simulate_capture(BOX, tmp_path / "c", small_settings(), seed=6)
    for name in ("depth.npy", "rgb.png", "mask.png", "camera.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert not np.allclose(read_ground_truth(a).object_to_camera, read_ground_truth(c).object_to_camera)


def test_depth_png_holds_the_same_reading(tmp_path):
    npy = simulate_capture(BOX, tmp_path / "npy", small_settings(), seed=4)
    png = simulate_capture(BOX, tmp_path / "png", small_settings(depth_format="png"), seed=4)
    assert json.loads((png / "camera.json").read_text())["depth_scale"] == 0.001
    assert not (png / "depth.npy").exists()
    np.testing.assert_allclose(read_capture(png).depth, read_capture(npy).depth, atol=1e-6)


def test_disparity_sensor_and_source_file_are_recorded(tmp_path):
    mesh_file = tmp_path / "torus.ply"
    trimesh.creation.torus(0.3, 0.1).export(mesh_file)
    folder = simulate_capture(mesh_file, tmp_path / "torus", small_settings(sensor=SensorModel(quantization="disparity")))
    truth = read_ground_truth(folder)
    assert truth.info["mesh"] == str(mesh_file.resolve()) and truth.info["settings"]["sensor"]["quantization"] == "disparity"
    assert (read_capture(folder).depth > 0).sum() > 75


def test_impossible_framing_raises_after_max_tries(tmp_path):
    settings = small_settings(size_range=(0.4, 0.4), distance_range=(0.4, 0.5), max_tries=3)
    with pytest.raises(PlacementError, match="in 3 tries"):
        simulate_capture(BOX, tmp_path / "box", settings)
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_write_leaves_nothing(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(simulate_module, "_write_depth", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        simulate_capture(BOX, tmp_path / "box", small_settings())
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_overwrite_keeps_the_old_capture(tmp_path, monkeypatch):
    old = simulate_capture(BOX, tmp_path / "box", small_settings(), seed=1)
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    monkeypatch.setattr(simulate_module, "_write_depth", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom")))
    with pytest.raises(RuntimeError):
        simulate_capture(BOX, old, small_settings(), seed=2, overwrite=True)
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before and os.listdir(tmp_path) == ["box"]


def test_a_non_empty_folder_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "box"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(CaptureExistsError, match="not empty"):
        simulate_capture(BOX, out, small_settings())
    assert os.listdir(out) == ["keep.txt"]
    with pytest.raises(CaptureExistsError, match=r"holds keep\.txt, so it is not a simulated capture"):
        simulate_capture(BOX, out, small_settings(), overwrite=True)
    assert os.listdir(out) == ["keep.txt"] and os.listdir(tmp_path) == ["box"], "overwrite must not delete a user's folder"


def test_overwrite_replaces_an_earlier_capture_and_nothing_else(tmp_path):
    out = simulate_capture(BOX, tmp_path / "box", small_settings(), seed=1)
    simulate_capture(BOX, out, small_settings(), seed=2, overwrite=True)
    assert read_ground_truth(out).info["seed"] == 2 and os.listdir(tmp_path) == ["box"]
    (out / "notes.txt").write_text("mine")
    with pytest.raises(CaptureExistsError, match=r"holds notes\.txt"):
        simulate_capture(BOX, out, small_settings(), seed=3, overwrite=True)
    (out / "notes.txt").unlink()
    (out / "ground_truth.json").unlink()
    with pytest.raises(CaptureExistsError, match=r"holds no ground_truth\.json"):
        simulate_capture(BOX, out, small_settings(), seed=3, overwrite=True)


def test_an_empty_folder_is_filled(tmp_path):
    (tmp_path / "box").mkdir()
    assert read_capture(simulate_capture(BOX, tmp_path / "box", small_settings())).depth.size > 0


@pytest.mark.parametrize("change, message", [
    (dict(max_tilt_deg=200.0), r"max_tilt_deg must be in \[0.0, 90.0\], got 200"),
    (dict(max_roll_deg=-3.0), r"max_roll_deg must be in \[0.0, 180.0\]"),
    (dict(center_jitter=-1.0), r"center_jitter must be in \[0.0, 1.0\]"),
    (dict(margin_px=-5), r"margin_px must be in \[0, 31\]"),
    (dict(min_pixels=0), r"min_pixels must be in \[1, 5120\]"),
    (dict(extent=1.5), r"extent must be in \(0.0, 1.0\]"),
    (dict(principal_point=(1000.0, 10.0)), r"principal_point\[0\] must be in \[0.0, 80.0\]"),
    (dict(principal_point=(10.0,)), r"principal_point must be \[cx, cy\]"),
    (dict(background=(2.0, 0.0, 0.0)), r"background must be in \[0.0, 1.0\], got 2"),
    (dict(background=(1.0, 1.0)), r"background must be 3 numbers"),
    (dict(sensor=dict(max_incidence_deg=0.0)), r"sensor\.max_incidence_deg must be in \(0.0, 90.0\]"),
    (dict(sensor=dict(drop_silhouette="off")), r"sensor\.drop_silhouette must be true or false, got 'off'"),
])
def test_settings_that_cannot_be_drawn_are_refused_naming_the_field(change, message):
    with pytest.raises(ValueError, match=message):
        small_settings(**{k: SensorModel(**v) if k == "sensor" else v for k, v in change.items()})


def test_unknown_settings_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['sensor\.noise'\]"):
        settings_from_config({"width": 80, "sensor": {"noise": 1.0}})
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['colour'\]"):
        settings_from_config({"colour": 1})


@pytest.mark.parametrize("change, message", [
    ({"views": "abc"}, "views must be an integer, got 'abc'"),
    ({"views": 2.5}, "views must be an integer, got 2.5"),
    ({"width": True}, "width must be an integer, got True"),
    ({"focal": "wide"}, "focal must be a finite number, got 'wide'"),
    ({"focal": float("nan")}, "focal must be a finite number, got nan"),
    ({"size_range": [0.1]}, r"size_range must be 2 finite numbers, got \(0.1,\)"),
    ({"background": [1, 1, "x"]}, "background must be 3 finite numbers"),
    ({"principal_point": 5}, "principal_point must be 2 finite numbers, got 5"),
    ({"depth_format": 7}, "depth_format must be a string, got 7"),
    ({"sensor": {"quantization": 3}}, "sensor.quantization must be a string, got 3"),
    ({"sensor": {"hole_radius_px": [2.0, "x"]}}, "sensor.hole_radius_px must be 2 finite numbers"),
])
def test_settings_of_the_wrong_kind_are_refused_naming_them(change, message):
    """Before, these raised Python's own TypeError inside the checks (or for a fractional view
    count, part way through drawing the capture)."""
    with pytest.raises(ValueError, match=message):
        settings_from_config(change)


def test_settings_of_the_right_kind_are_taken_as_given():
    settings = settings_from_config({"focal": 300, "principal_point": [160, 120], "sensor": {"depth_step": 1}})
    assert settings.focal == 300 and settings.principal_point == (160, 120) and settings.sensor.depth_step == 1
    assert settings_from_config({"principal_point": None}).principal_point is None


def test_config_defaults_equal_the_dataclass_defaults():
    from omegaconf import OmegaConf

    cfg = compose_config(["mesh=x.ply", "out=y"], name="simulate_capture")
    assert settings_from_config(OmegaConf.to_container(cfg.capture, resolve=True)) == CaptureSettings()


def test_entry_point_writes_a_capture_and_refuses_to_overwrite(tmp_path):
    mesh_file = tmp_path / "box.ply"
    BOX.export(mesh_file)
    command = [sys.executable, "-m", "pipeline.simulate_capture", f"mesh={mesh_file}", f"out={tmp_path / 'cap'}",
               "capture.width=80", "capture.height=64", "capture.focal=80", "capture.min_pixels=150",
               f"paths.outputs={tmp_path / 'outputs'}"]
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    first = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    assert read_capture(tmp_path / "cap").rgb.shape == (64, 80, 3)
    again = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "not empty" in again.stderr
    typo = subprocess.run([*command, "overwrite=flase"], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                          timeout=120)
    assert typo.returncode == 2 and "overwrite='flase': must be true or false" in typo.stderr, typo.stderr
    assert read_capture(tmp_path / "cap").rgb.shape == (64, 80, 3), "a typo in overwrite must not overwrite"
