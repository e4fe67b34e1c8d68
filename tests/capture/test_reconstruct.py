"""Reconstructing a capture: the report's metrics on known answers, the captures dataset, the
capture graph, bad input surfacing as one error line, and `python -m pipeline.reconstruct`
end to end (outputs, MLflow run, a second call recomputing nothing)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.capture_graph import OBSERVE, RESULT, capture_graph
from stages.capture.io import CaptureError, MissingCaptureFile, capture_points, read_capture, read_ground_truth
from stages.capture.report import box_diagonal, compare_depth, fitted_depth_scale, metrics_of, overlay_image
from stages.capture.simulate import SensorModel, simulate_capture
from stages.capture.frame import ObjectFrame
from stages.capture_result import UNCERTAIN_FILE, WRITES, uncertain_centres, write_uncertain
from stages.datasets.captures import Captures, capture_fingerprint, capture_folders
from tests.capture.util import DEBUG_RECONSTRUCT, reconstruct_debug, small_settings, write_capture
from tests.conftest import compose_config, run_pipeline, tracked_runs

BLOB = trimesh.creation.icosphere(3).apply_scale([1.0, 0.8, 0.6])
EXACT = SensorModel(sigma_base=0.0, sigma_quadratic=0.0, quantization="none", holes_mean=0.0)


@pytest.fixture(scope="module")
def exact(tmp_path_factory) -> Path:
    """A capture without noise, holes or quantisation (its depth is the ray-cast truth)."""
    return simulate_capture(BLOB, tmp_path_factory.mktemp("exact") / "blob", small_settings(sensor=EXACT), seed=2)


def _comparison(folder: Path, mesh: trimesh.Trimesh | None):
    capture = read_capture(folder)
    points, _ = capture_points(capture)
    comparison = compare_depth(mesh, capture.depth, capture.mask, capture.K, box_diagonal(points))
    return capture, comparison, metrics_of(comparison, capture.mask)


def test_the_truth_itself_explains_its_capture(exact):
    truth = trimesh.load(read_ground_truth(exact).mesh_path)
    _, _, metrics = _comparison(exact, truth)
    assert metrics["depth_residual_median_m"] < 1e-6 and metrics["depth_residual_mean_m"] < 1e-6
    assert metrics["silhouette_iou"] == pytest.approx(1.0) and metrics["coverage"] == pytest.approx(1.0)
    assert metrics["empty"] == 0


def test_scaling_about_the_camera_gives_a_known_residual(exact):
    truth = trimesh.load(read_ground_truth(exact).mesh_path)
    capture, comparison, metrics = _comparison(exact, truth.copy().apply_scale(1.02))
    measured = capture.depth[comparison.measured]
    assert metrics["silhouette_iou"] > 0.99
    np.testing.assert_allclose(comparison.residual[comparison.measured], 0.02 * measured, rtol=1e-4)
    assert metrics["depth_residual_signed_median_m"] == pytest.approx(0.02 * np.median(measured), rel=1e-4)
    assert metrics["coverage"] == pytest.approx(np.mean(0.02 * measured <= comparison.tolerance_m))


def test_an_empty_reconstruction_explains_nothing(exact):
    capture, comparison, metrics = _comparison(exact, None)
    assert metrics["silhouette_iou"] == 0 and metrics["coverage"] == 0 and metrics["empty"] == 1
    assert "depth_residual_median_m" not in metrics
    image = overlay_image(capture.rgb, capture.mask, comparison)
    assert image.dtype == np.uint8 and image.shape[1] % 3 == 0 and image.shape[2] == 3


def test_depth_fit_undoes_a_scale_about_the_camera(exact):
    truth = trimesh.load(read_ground_truth(exact).mesh_path)
    capture, comparison, _ = _comparison(exact, truth.copy().apply_scale(1.02))
    assert fitted_depth_scale(comparison, capture.depth, 0.1) == pytest.approx(1 / 1.02, rel=1e-5)
    assert fitted_depth_scale(comparison, capture.depth, 0.01) == pytest.approx(1 / 1.01)
    _, empty, _ = _comparison(exact, None)
    assert fitted_depth_scale(empty, capture.depth, 0.1) == 1.0


def test_captures_dataset_lists_folders_and_ignores_ground_truth(exact, tmp_path):
    root = tmp_path / "captures"
    shutil.copytree(exact, root / "b")
    write_capture(root / "a")
    (root / ".hidden").mkdir()
    (root / "notes").mkdir()
    assert [p.name for p in capture_folders(root)] == ["a", "b"]
    assert [p.name for p in capture_folders(root / "b")] == ["b"]
    specs = Captures(root=str(root)).load()
    assert [s.object_id for s in specs] == ["a", "b"]
    assert specs[1].load().reference.mask_source == "mask.png"
    before = capture_fingerprint(root / "b")
    (root / "b" / "ground_truth.json").write_text("{}")
    assert capture_fingerprint(root / "b") == before
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(root / "a" / "rgb.png")
    with pytest.raises(CaptureError, match="image sizes differ"):
        Captures(root=str(root)).load()
    with pytest.raises(MissingCaptureFile, match="capture folder not found"):
        capture_folders(tmp_path / "nowhere")
    with pytest.raises(CaptureError, match="neither a capture folder"):
        capture_folders(root / "notes")


def test_capture_graph_rounds_and_prior_branch(tmp_path):
    base = ["dataset=captures", f"dataset.root={tmp_path}"]
    names = [n.name for n in capture_graph(compose_config(base + ["captures.refine_rounds=0"])).nodes]
    assert names[0] == OBSERVE and "capture_refine1" not in names and names[-1] == RESULT
    graph = capture_graph(compose_config(base + ["captures.refine_rounds=2"]))
    names = [n.name for n in graph.nodes]
    assert names.index("capture_refine2") < names.index("sample") and "decode_round1" in names
    assert graph.results == {"": RESULT, "prior_": f"{RESULT}_prior"}
    assert graph.node(f"{RESULT}_prior").upstream["render_observations"] == "capture_refine2"
    assert all(n.replace["observability.num_views"] == 8 for n in graph.nodes)
    limited = capture_graph(compose_config(base + ["captures.max_views=2"]))
    assert all(n.replace["observability.num_views"] == 2 for n in limited.nodes)
    with pytest.raises(ValueError, match="captures.max_views=0"):
        capture_graph(compose_config(base + ["captures.max_views=0"]))
    with pytest.raises(ValueError, match=r"captures\.depth_fit=-0\.5: must be >= 0"):
        capture_graph(compose_config(base + ["captures.depth_fit=-0.5"]))
    solo = capture_graph(compose_config(base + ["summary.prior_baseline=false"]))
    assert list(solo.results) == [""]


@pytest.mark.parametrize("override, message", [
    ("captures.view.size=100", r"captures\.view\.size=100: must be a positive multiple of 64"),
    ("captures.view.size=320.5", r"captures\.view\.size=320\.5: must be an integer"),
    ("captures.frame.trim=abc", r"captures\.frame\.trim='abc': must be a number"),
    ("captures.view.focal=0", r"captures\.view\.focal=0\.0: must be a positive"),
    ("captures.view.distance=0.5", r"captures\.view\.distance=0\.5: must exceed 0\.866"),
    ("captures.frame.trim=0.6", r"captures\.frame\.trim=0\.6: must be in \[0, 0\.5\)"),
    ("captures.frame.default_up=[0,1]", r"captures\.frame\.default_up=\[0, 1\]: must be 3 finite numbers"),
    ("captures.frame.default_up=[0,0,0]", r"captures\.frame\.default_up=\[0, 0, 0\]: .* not all zero"),
    ("captures.report.coverage_tolerance=-1", r"captures\.report\.coverage_tolerance=-1\.0: must be a positive"),
    ("captures.report.coverage_min_m=-0.1", r"captures\.report\.coverage_min_m=-0\.1: must be"),
    ("captures.refine_round=3", r"captures\.refine_round=3: set per node by the capture graph"),
])
def test_capture_settings_a_stage_would_refuse_are_refused_by_the_graph(tmp_path, override, message):
    """Before, these failed in the stage that reads them (the report's after the sampling), or
    ran (a two-number up, a framing camera inside the cube), or raised a KeyError."""
    with pytest.raises(ValueError, match=message):
        capture_graph(compose_config(["dataset=captures", f"dataset.root={tmp_path}", override]))


def test_experiment_graph_runs_captures_through_the_capture_graph(tmp_path):
    from pipeline.graph import experiment_graph

    cfg = compose_config(["dataset=captures", f"dataset.root={tmp_path}"])
    names = [n.name for n in experiment_graph(cfg).nodes]
    assert names[0] == OBSERVE and names[-1] == RESULT


def test_bad_input_is_one_error_line_and_writes_nothing(tmp_path, capsys):
    from pipeline.reconstruct import run

    capture = write_capture(tmp_path / "broken")
    (capture / "camera.json").unlink()
    outputs = tmp_path / "outputs"
    cfg = compose_config([f"capture={capture}", f"paths.outputs={outputs}"], name="reconstruct")
    assert run(cfg) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {capture / 'camera.json'}: missing")
    assert not outputs.exists()
    write_capture(capture, depth=np.full((40, 48), np.nan, np.float32))
    assert run(cfg) == 2
    assert "depth.npy: no depth reading" in capsys.readouterr().err and not outputs.exists()
    assert run(compose_config([], name="reconstruct")) == 2
    assert capsys.readouterr().err.startswith("error: give the capture folder")


def test_a_folder_of_captures_is_refused_naming_them(tmp_path, capsys):
    """reconstruct publishes one result: given a folder of captures it computed them all and
    published the first alone, without a word."""
    from pipeline.reconstruct import run

    for name in ("mug", "shoe"):
        write_capture(tmp_path / "captures" / name)
    outputs = tmp_path / "outputs"
    assert run(compose_config([f"capture={tmp_path / 'captures'}", f"paths.outputs={outputs}"], name="reconstruct")) == 2
    err = capsys.readouterr().err
    assert f"is a folder of 2 captures (mug, shoe), not one capture: give one (capture={tmp_path / 'captures' / 'mug'})" in err
    assert "python -m pipeline dataset=captures" in err and not outputs.exists()


def test_an_out_that_is_not_a_reconstruction_folder_is_refused_and_kept(tmp_path, capsys):
    """Publishing replaces the whole output folder, so a file, or a folder holding anything a
    reconstruction did not write, is refused before any work and left as it was."""
    from pipeline.reconstruct import check_output_folder, run

    capture = write_capture(tmp_path / "cap")
    outputs = tmp_path / "outputs"
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("mine")
    (mine / "report.json").write_text("{}")
    for out, message in ((notes, "is a file"), (mine, "holds thesis.tex, which a reconstruction did not write")):
        assert run(compose_config([f"capture={capture}", f"out={out}", f"paths.outputs={outputs}"],
                                  name="reconstruct")) == 2
        assert f"error: out={out} {message}" in capsys.readouterr().err
    assert notes.read_text() == "mine" and (mine / "thesis.tex").read_text() == "mine" and not outputs.exists()
    (mine / "thesis.tex").unlink()
    check_output_folder(mine)                 # an earlier reconstruction's files may be replaced
    check_output_folder(tmp_path / "new")     # as may a missing folder


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory) -> Path:
    """A small noisy capture (the default sensor) of an ellipsoid."""
    return simulate_capture(BLOB, tmp_path_factory.mktemp("small") / "ellipsoid", small_settings(), seed=4)


def test_reconstruct_end_to_end_and_cached_rerun(small_capture, tmp_path):
    out, report = reconstruct_debug(small_capture, tmp_path)
    for key in ("depth_residual_median_m", "depth_residual_mean_m", "silhouette_iou", "coverage"):
        assert np.isfinite(report[key]), key
    assert np.asarray(report["object_to_camera"]).shape == (4, 4) and report["up_source"] == "camera.json"
    assert report["method"] == "ours" and report["settings"]["guidance"]["lambda_g"] > 0
    assert report["input"]["dropped_nonfinite_depth"] == 0 and report["input"]["mask_source"] == "mask.png"
    mesh = trimesh.load(out / "mesh.ply", process=False)
    truth = read_ground_truth(small_capture)
    assert abs(np.median(mesh.vertices[:, 2]) - truth.object_to_camera[2, 3]) < 0.5 * truth.info["size_m"]
    assert len(mesh.visual.vertex_colors) == len(mesh.vertices)
    assert trimesh.load(out / "mesh.glb").bounds is not None and Image.open(out / "overlay.png").width > 0
    runs = tracked_runs(tmp_path, "obsguide")
    assert len(runs) == 1 and runs.iloc[0]["status"] == "FINISHED"
    assert runs.iloc[0]["metrics.silhouette_iou"] == pytest.approx(report["silhouette_iou"])
    assert runs.iloc[0]["metrics.computed.capture_result"] == 1
    first = (out / "report.json").read_bytes()
    proc = run_pipeline([f"capture={small_capture}", *DEBUG_RECONSTRUCT], tmp_path, module="pipeline.reconstruct")
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = tracked_runs(tmp_path, "obsguide").sort_values("start_time").iloc[-1]
    computed = [c for c in last.index if c.startswith("metrics.computed.")]
    assert len(computed) >= 7 and all(last[c] == 0 for c in computed)
    assert (out / "report.json").read_bytes() == first


def test_uncertain_centres_are_the_voxels_inside_the_band():
    logits = np.full((4, 4, 4), -8.0)
    logits[0, 1, 2] = 0.5                               # p 0.62: uncertain
    logits[3, 3, 3] = -2.0                              # p 0.12: uncertain
    logits[1, 1, 1] = 3.0                               # p 0.95: settled
    assert np.allclose(uncertain_centres(logits), [[-0.375, -0.125, 0.125], [0.375, 0.375, 0.375]])


def test_samples_that_agree_everywhere_give_a_readable_empty_point_cloud(tmp_path):
    logits = np.full((4, 4, 4), -8.0)
    logits[1:3, 1:3, 1:3] = 8.0                         # occupied or empty, nowhere uncertain
    frame = ObjectFrame(np.diag([2.0, 2.0, 2.0, 1.0]), np.array([0.0, 0.0, 1.0]), "test")
    counts = write_uncertain(logits, 0.0, frame, tmp_path / UNCERTAIN_FILE)
    assert counts["count"] == 0 and counts["of_occupied"] == 0.0
    loaded = trimesh.load(tmp_path / UNCERTAIN_FILE, file_type="ply")
    assert len(getattr(loaded, "vertices", [])) == 0 and len(getattr(loaded, "geometry", {})) == 0


def test_reconstruct_an_ensemble_maps_where_its_samples_disagree(small_capture, tmp_path):
    out, report = reconstruct_debug(small_capture, tmp_path, extra=("sampler.ensemble=2",),
                                    files=WRITES + (UNCERTAIN_FILE,))
    assert report["settings"]["sampler.ensemble"] == 2
    uncertain = report["uncertain_voxels"]
    assert uncertain["count"] > 0 and 0.0 < uncertain["of_occupied"]
    points = np.asarray(trimesh.load(out / UNCERTAIN_FILE).vertices)
    assert len(points) == uncertain["count"]
    mesh = trimesh.load(out / "mesh.ply", process=False)
    margin = 0.25 * np.ptp(mesh.vertices, axis=0).max()
    assert (points > mesh.bounds[0] - margin).all() and (points < mesh.bounds[1] + margin).all(), \
        "the uncertain voxels are placed in the mesh's frame"
