"""read_capture: valid folders read right, every bad input fails before work naming its file."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from stages.capture.io import CaptureError, MissingCaptureFile, ObjectRule, capture_points, find_object_mask, read_capture
from tests.capture.util import H, K, W, disc, write_capture


def _camera(**changes) -> dict:
    return {"K": K, "up": [0, -1, 0], **changes}


def _write_camera(folder: Path, data: dict | str) -> None:
    (folder / "camera.json").write_text(data if isinstance(data, str) else json.dumps(data))


def _png_depth(folder: Path, units: np.ndarray, camera: dict) -> None:
    (folder / "depth.npy").unlink()
    Image.fromarray(units.astype(np.uint16)).save(folder / "depth.png")
    _write_camera(folder, camera)


def _depth(folder: Path, depth: np.ndarray) -> None:
    np.save(folder / "depth.npy", depth)


def _mask(folder: Path, mask: np.ndarray) -> None:
    Image.fromarray(mask.astype(np.uint8) * 255).save(folder / "mask.png")


OBJECT_DEPTH = np.where(disc(), 0.6, 0.0)

# (case, how to break the valid folder, the file the error must name, words the message must hold)
BAD = [
    ("no rgb", lambda f: (f / "rgb.png").unlink(), "rgb.png", "missing"),
    ("no depth", lambda f: (f / "depth.npy").unlink(), "depth.npy", "missing"),
    ("no camera", lambda f: (f / "camera.json").unlink(), "camera.json", "missing"),
    ("rgb garbage", lambda f: (f / "rgb.png").write_bytes(b"not a png"), "rgb.png", "cannot read image"),
    ("mask garbage", lambda f: (f / "mask.png").write_bytes(b"\x89PNG broken"), "mask.png", "cannot read image"),
    ("depth garbage", lambda f: (f / "depth.npy").write_bytes(b"nope"), "depth.npy", "cannot read"),
    ("depth 3-d", lambda f: _depth(f, np.zeros((H, W, 3))), "depth.npy", "H x W"),
    ("depth complex", lambda f: _depth(f, OBJECT_DEPTH.astype(np.complex64)), "depth.npy", "H x W"),
    ("sizes differ", lambda f: (_depth(f, np.full((H, W + 2), 0.6)), _mask(f, np.ones((H + 1, W), bool))), "",
     "rgb.png is 48x40, depth.npy is 50x40, mask.png is 48x41"),
    ("depth in mm", lambda f: _depth(f, OBJECT_DEPTH * 1000), "depth.npy", "depth_scale is probably missing or wrong"),
    ("depth too small", lambda f: _depth(f, OBJECT_DEPTH / 1000), "depth.npy", "units look wrong"),
    ("png scale wrong", lambda f: _png_depth(f, OBJECT_DEPTH * 1000, _camera(depth_scale=1.0)), "depth.png",
     "depth_scale is probably missing or wrong"),
    ("png no scale", lambda f: _png_depth(f, OBJECT_DEPTH * 1000, _camera()), "camera.json", "needs \"depth_scale\""),
    ("png 8-bit", lambda f: ((f / "depth.npy").unlink(), Image.fromarray(np.zeros((H, W), np.uint8)).save(
        f / "depth.png"), _write_camera(f, _camera(depth_scale=0.001))), "depth.png", "16-bit"),
    ("both depths", lambda f: Image.fromarray(np.zeros((H, W), np.uint16)).save(f / "depth.png"), "", "ambiguous"),
    ("all zero", lambda f: _depth(f, np.zeros((H, W), np.float32)), "depth.npy", "no depth reading"),
    ("all nan", lambda f: _depth(f, np.full((H, W), np.nan)), "depth.npy", "no depth reading"),
    ("empty mask", lambda f: _mask(f, np.zeros((H, W), bool)), "mask.png", "empty mask"),
    ("mask off depth", lambda f: _mask(f, ~disc(12.0)), "mask.png", "has a depth reading"),
    ("K 2x3", lambda f: _write_camera(f, _camera(K=K[:2])), "camera.json", "3x3"),
    ("K ragged", lambda f: _write_camera(f, _camera(K=[[1, 2], [3]])), "camera.json", "must be numbers"),
    ("K zero focal", lambda f: _write_camera(f, _camera(K=[[0, 0, 24], [0, 60, 20], [0, 0, 1]])), "camera.json",
     "positive"),
    ("K negative focal", lambda f: _write_camera(f, _camera(K=[[60, 0, 24], [0, -60, 20], [0, 0, 1]])), "camera.json",
     "positive"),
    ("K nan", lambda f: _write_camera(f, _camera(K=[[float("nan"), 0, 24], [0, 60, 20], [0, 0, 1]])), "camera.json",
     "non-finite"),
    ("K transposed", lambda f: _write_camera(f, _camera(K=np.array(K).T.tolist())), "camera.json", "transposed"),
    ("K skew", lambda f: _write_camera(f, _camera(K=[[60, 1, 24], [0, 60, 20], [0, 0, 1]])), "camera.json", "skew"),
    ("K far principal point", lambda f: _write_camera(f, _camera(K=[[60, 0, 96], [0, 60, 20], [0, 0, 1]])),
     "camera.json", "far outside the 48x40 image"),
    ("no K", lambda f: _write_camera(f, {"up": [0, -1, 0]}), "camera.json", 'no "K"'),
    ("bad json", lambda f: _write_camera(f, "{K: 1"), "camera.json", "not valid JSON"),
    ("json list", lambda f: _write_camera(f, "[1, 2]"), "camera.json", "JSON object"),
    ("up 2-vector", lambda f: _write_camera(f, _camera(up=[0, 1])), "camera.json", "3-vector"),
    ("up zero", lambda f: _write_camera(f, _camera(up=[0, 0, 0])), "camera.json", "not be zero"),
    ("up text", lambda f: _write_camera(f, _camera(up="down")), "camera.json", "must be numbers"),
    ("scale with npy", lambda f: _write_camera(f, _camera(depth_scale=0.001)), "camera.json", "only to depth.png"),
    ("scale negative", lambda f: _png_depth(f, OBJECT_DEPTH * 1000, _camera(depth_scale=-0.001)), "camera.json",
     "positive"),
    ("rgb 16-bit", lambda f: Image.fromarray(np.zeros((H, W), np.uint16)).save(f / "rgb.png"), "rgb.png", "8-bit"),
    ("alpha empty", lambda f: ((f / "mask.png").unlink(), Image.fromarray(np.zeros((H, W, 4), np.uint8)).save(
        f / "rgb.png")), "rgb.png", "alpha"),
]


@pytest.mark.parametrize("case, damage, file, words", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_refused_naming_the_file(tmp_path, case, damage, file, words):
    folder = write_capture(tmp_path / "cap")
    read_capture(folder)
    damage(folder)
    with pytest.raises(CaptureError) as info:
        read_capture(folder)
    expected = folder / file if file else folder
    assert info.value.path == expected
    assert str(info.value).startswith(f"{expected}: ")
    assert words in str(info.value)


def _as_jpeg(folder: Path, name: str = "rgb.jpg") -> None:
    Image.open(folder / "rgb.png").convert("RGB").save(folder / name, quality=95)
    (folder / "rgb.png").unlink()


def test_a_jpeg_photo_reads_as_the_png_would(tmp_path):
    """A camera's own rgb.jpg (or .jpeg) was refused as 'rgb.png: missing'; it is read like the
    PNG (the same mask, depth and camera; the pixels up to JPEG's loss). Two photos are ambiguous."""
    rows, cols = np.indices((H, W))
    rgb = np.stack([rows * 5, cols * 4, np.full((H, W), 90)], axis=-1).astype(np.uint8)
    png = read_capture(write_capture(tmp_path / "png", rgb=rgb))
    for name in ("rgb.jpg", "rgb.jpeg"):
        folder = write_capture(tmp_path / name, rgb=rgb)
        _as_jpeg(folder, name)
        jpeg = read_capture(folder)
        np.testing.assert_array_equal(jpeg.depth, png.depth)
        np.testing.assert_array_equal(jpeg.mask, png.mask)
        assert jpeg.rgb.shape == png.rgb.shape and np.abs(jpeg.rgb.astype(int) - rgb).mean() < 4
    folder = write_capture(tmp_path / "both")
    Image.open(folder / "rgb.png").convert("RGB").save(folder / "rgb.jpg")
    with pytest.raises(CaptureError, match="both rgb.png and rgb.jpg present: ambiguous"):
        read_capture(folder)
    (folder / "rgb.png").unlink()
    (folder / "rgb.jpg").unlink()
    with pytest.raises(MissingCaptureFile, match=r"rgb\.png: missing \(a capture needs rgb\.png \(or rgb\.jpg\)"):
        read_capture(folder)
    sizes = write_capture(tmp_path / "sizes", depth=np.full((H, W + 2), 0.6))
    _as_jpeg(sizes)
    with pytest.raises(CaptureError, match="rgb.jpg is 48x40, depth.npy is 50x40"):
        read_capture(sizes)


def test_a_folder_holding_only_a_jpeg_photo_is_a_capture_of_a_dataset(tmp_path):
    from stages.datasets.captures import capture_fingerprint, capture_folders

    _as_jpeg(write_capture(tmp_path / "root" / "mug"))
    assert capture_folders(tmp_path / "root") == [tmp_path / "root" / "mug"]
    before = capture_fingerprint(tmp_path / "root" / "mug")
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(tmp_path / "root" / "mug" / "rgb.jpg")
    assert capture_fingerprint(tmp_path / "root" / "mug") != before, "the photo's bytes enter the fingerprint"


def test_missing_files_are_file_not_found_errors(tmp_path):
    folder = write_capture(tmp_path / "cap")
    (folder / "depth.npy").unlink()
    with pytest.raises(FileNotFoundError):
        read_capture(folder)
    with pytest.raises(MissingCaptureFile, match="capture folder not found"):
        read_capture(tmp_path / "nowhere")


def test_valid_capture_reads_in_metres_with_drops_counted(tmp_path):
    depth = np.where(disc(), 0.6, 0.0)
    depth[20, 20:23] = [np.nan, np.inf, -0.3]
    folder = write_capture(tmp_path / "cap", depth=depth, camera=_camera(up=[0, -2, 0], note="mine"))
    capture = read_capture(folder)
    assert capture.name == "cap" and capture.folder == folder
    assert capture.rgb.shape == (H, W, 3) and capture.rgb.dtype == np.uint8
    assert capture.depth.dtype == np.float64 and capture.depth[20, 20:23].tolist() == [0.0, 0.0, 0.0]
    assert (capture.dropped_nonfinite_depth, capture.dropped_negative_depth) == (2, 1)
    np.testing.assert_array_equal(capture.K, K)
    np.testing.assert_allclose(capture.up, [0, -1, 0])
    assert capture.mask_source == "mask.png" and capture.mask.sum() == disc().sum()
    assert any("ignored keys ['note']" in n for n in capture.notes)


def test_depth_png_is_scaled_to_metres(tmp_path):
    folder = write_capture(tmp_path / "cap")
    _png_depth(folder, np.where(disc(), 612, 0), _camera(depth_scale=0.001))
    capture = read_capture(folder)
    assert capture.depth_file == "depth.png" and capture.depth_scale == 0.001
    np.testing.assert_allclose(capture.depth[disc()], 0.612)


def test_no_up_reads_as_none(tmp_path):
    assert read_capture(write_capture(tmp_path / "cap", camera={"K": K})).up is None


def test_rgba_alpha_is_the_mask_unless_mask_png_is_given(tmp_path):
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., 3] = np.where(disc(6.0), 255, 0)
    folder = write_capture(tmp_path / "cap", rgb=rgba)
    with_mask = read_capture(folder)
    assert with_mask.mask_source == "mask.png" and any("alpha channel ignored" in n for n in with_mask.notes)
    (folder / "mask.png").unlink()
    from_alpha = read_capture(folder)
    assert from_alpha.mask_source == "rgb.png alpha" and from_alpha.rgb.shape == (H, W, 3)
    np.testing.assert_array_equal(from_alpha.mask, disc(6.0))


def test_opaque_alpha_is_ignored(tmp_path):
    rgba = np.full((H, W, 4), 255, np.uint8)
    folder = write_capture(tmp_path / "cap", rgb=rgba)
    (folder / "mask.png").unlink()
    capture = read_capture(folder)
    assert capture.mask_source == "depth components" and any("fully opaque" in n for n in capture.notes)


def test_capture_points_back_project_pixel_centres(tmp_path):
    depth = np.zeros((H, W))
    depth[3, 5], depth[30, 40], depth[10, 10] = 0.5, 1.0, 0.8
    mask = np.zeros((H, W), bool)
    mask[3, 5] = mask[30, 40] = True
    capture = read_capture(write_capture(tmp_path / "cap", depth=depth, mask=mask))
    points, pixels = capture_points(capture)
    assert pixels.tolist() == [[3, 5], [30, 40]]
    fx, cx, cy = K[0][0], K[0][2], K[1][2]
    np.testing.assert_allclose(points[0], [(5.5 - cx) / fx * 0.5, (3.5 - cy) / fx * 0.5, 0.5])
    np.testing.assert_allclose(points[1], [(40.5 - cx) / fx, (30.5 - cy) / fx, 1.0])


def test_capture_points_without_mask_use_every_reading(tmp_path):
    folder = write_capture(tmp_path / "cap")
    (folder / "mask.png").unlink()
    capture = read_capture(folder, find_object=False)
    assert capture.mask is None and capture.mask_source is None
    assert len(capture_points(capture)[0]) == disc().sum()


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """Object (a disc at 0.4 m, split by a one-pixel gap) in front of a wall, a distractor at
    the object's depth far to the side and a floor running off the image; returns (depth, object)."""
    rows, cols = np.indices((H, W))
    obj = disc(8.0) & (cols != 24)
    distractor = (rows >= 2) & (rows < 8) & (cols >= 41) & (cols < 47)
    depth = np.full((H, W), 1.5)
    depth[rows >= 34] = 1.0 + 0.01 * (H - rows[rows >= 34])
    depth[disc(8.0)] = 0.0
    depth[obj] = 0.4 + 0.001 * cols[obj]
    depth[distractor] = 0.4
    return depth, obj


def test_object_is_found_without_a_mask(tmp_path):
    depth, obj = _scene()
    folder = write_capture(tmp_path / "cap", depth=depth)
    (folder / "mask.png").unlink()
    capture = read_capture(folder)
    assert capture.mask_source == "depth components"
    np.testing.assert_array_equal(capture.mask, obj)
    assert any("1 more of" in n for n in capture.notes)


def test_the_gap_is_bridged_only_within_join_distance():
    depth, obj = _scene()
    mask, _ = find_object_mask(depth, np.array(K), ObjectRule(join_distance=0.005, join_relative=0.0))
    assert 0 < mask.sum() < obj.sum() and not (mask & ~obj).any()


def test_background_seen_through_a_hole_is_not_the_object():
    ring = disc(12.0) & ~disc(6.0)
    depth = np.where(ring, 0.5, 0.6)
    mask, _ = find_object_mask(depth, np.array(K))
    np.testing.assert_array_equal(mask, ring)


def test_no_object_without_a_large_component(tmp_path):
    depth = np.zeros((H, W))
    depth[::2, ::2] = 0.6
    folder = write_capture(tmp_path / "cap", depth=depth)
    (folder / "mask.png").unlink()
    with pytest.raises(CaptureError, match="no object found") as info:
        read_capture(folder)
    assert info.value.path == folder / "depth.npy"
