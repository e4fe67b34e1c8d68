"""Hostile input and faults: each case fails before any work with a message naming the key or
file, or is handled correctly, and leaves nothing half-written."""
from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from pipeline.experiment import Experiment
from pipeline.validate import ConfigError
from stages.methods.prior import Prior
from tests.conftest import compose_config

REPO = Path(__file__).resolve().parents[1]


def _cfg(tmp_path: Path, *overrides: str):
    return compose_config(["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false", *overrides])


@dataclass
class NaNMethod(Prior):
    """A broken method for the tests: its samples are NaN."""

    name: str = "nan_method"

    def sample(self, backbone, objects, cfg, progress=True):
        latents, traces = super().sample(backbone, objects, cfg, progress)
        return torch.full_like(latents, float("nan")), traces


@pytest.mark.parametrize("override,key", [("guidance.lambda_g=inf", "guidance.lambda_g"),
                                          ("guidance.lambda_f=nan", "guidance.lambda_f"),
                                          ("render.depth_noise=-inf", "render.depth_noise"),
                                          ("seed=-1", "seed"), ("threads=0", "threads"),
                                          ("dataset.num_objects=0", "dataset.num_objects"),
                                          ("dataset=mesh_folder", "dataset.root")])
def test_bad_knobs_fail_before_any_work_naming_the_key(tmp_path, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        Experiment(_cfg(tmp_path, override))
    assert not (tmp_path / "cache").exists()


def test_a_non_finite_sample_is_an_error_and_never_cached(tmp_path):
    cfg = _cfg(tmp_path, "summary.prior_baseline=false", "sampler.steps=2")
    cfg.method = {"_target_": "tests.test_hostile_input.NaNMethod", "name": "nan_method"}
    with pytest.raises(ValueError, match="non-finite latents"):
        Experiment(cfg, progress=False).run()
    assert not list((tmp_path / "cache").glob("sample/*/*/manifest.json"))
    assert not list((tmp_path / "cache").glob("sample/*/.tmp-*"))


def test_an_overflowing_guidance_step_falls_back_to_the_unguided_velocity():
    from stages.methods.guided import GuidanceSettings, GuidanceTrace, guided_velocity

    def energy(x1):
        e = 1e300 * (x1 ** 2).flatten(1).sum(dim=1)
        return e, {"occupancy": e.detach(), "free": torch.zeros_like(e)}

    trace = GuidanceTrace()
    settings = GuidanceSettings(lambda_g=1e300, lambda_v=1.0, schedule=lambda t: 1.0, through_network=False,
                                normalize_grad=False)
    velocity = guided_velocity(lambda x, t, step: {"shape": torch.ones_like(x["shape"])}, energy, settings, trace)
    out = velocity({"shape": torch.ones(2, 4, 3)}, torch.tensor([0.5]), 0)["shape"]
    assert torch.equal(out, torch.ones(2, 4, 3)) and trace.nonfinite_fallbacks == 2


def _box_folder(root: Path, name: str) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    trimesh.creation.box().export(folder / "model.obj")
    return folder


def test_more_objects_than_a_mesh_folder_holds_is_refused(tmp_path):
    _box_folder(tmp_path / "meshes", "box")
    with pytest.raises(ValueError, match=r"dataset\.num_objects=5: dataset mesh_folder has 1 objects"):
        Experiment(_cfg(tmp_path, "dataset=mesh_folder", f"dataset.root={tmp_path / 'meshes'}", "dataset.num_objects=5"))


def test_any_folder_name_is_an_object_id_with_a_safe_cache_folder(tmp_path):
    _box_folder(tmp_path / "meshes", "my chair ü")
    experiment = Experiment(_cfg(tmp_path, "dataset=mesh_folder", f"dataset.root={tmp_path / 'meshes'}",
                                 "dataset.num_objects=1"), progress=False)
    (spec,) = experiment.objects
    assert spec.object_id == "my chair ü"
    assert spec.entry.isascii() and " " not in spec.entry
    runs = experiment.executor.resolve()
    assert runs["render_observations"].entries[0].name == spec.entry


def test_duplicate_and_degenerate_faces_do_not_skew_the_surface_samples(tmp_path):
    from stages.datasets.loaders import mesh_folder
    from stages.metrics.alignment import sample_surface

    box = trimesh.creation.box()
    faces = np.concatenate([box.faces, np.repeat(box.faces[:1], 2000, axis=0), [[0, 0, 1], [2, 2, 2]]])
    folder = tmp_path / "dirty"
    folder.mkdir()
    trimesh.Trimesh(box.vertices, faces, process=False).export(folder / "model.obj")
    mesh = mesh_folder(tmp_path)[0].load()
    assert len(mesh.faces) == 12
    points = sample_surface(mesh, 30000, seed=0)
    first = mesh.triangles[0]
    normal = np.cross(first[1] - first[0], first[2] - first[0])
    on_face_plane = np.abs((points - first[0]) @ normal) < 1e-9
    assert on_face_plane.mean() < 0.25   # one face of a cube side: 1/12 of the area, 1/6 with its twin


def test_observation_points_and_origins_of_different_lengths_name_both(tmp_path):
    from stages.observations import load_user_observation

    path = tmp_path / "obj.npz"
    np.savez(path, points=np.zeros((10, 3)), origins=np.ones((7, 3)))
    with pytest.raises(ValueError, match=r"obj\.npz.*origins \(7, 3\) and points \(10, 3\)"):
        load_user_observation(path)


def _depth_file(tmp_path: Path, name: str, invalid_fraction: float) -> Path:
    depth = np.full((32, 32), 1.5)
    bad = np.random.default_rng(0).random(depth.shape) < invalid_fraction
    depth[bad] = np.where(np.arange(bad.sum()) % 2, -1.0, np.inf)
    np.save(tmp_path / f"{name}.npy", depth)
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -1.5]
    view = {"depth": f"{name}.npy", "K": [[30, 0, 16], [0, 30, 16], [0, 0, 1]], "cam_to_world": pose.tolist()}
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({"views": [view]}))
    return path, int(bad.sum())


def test_invalid_depth_pixels_are_counted_and_a_mostly_invalid_view_is_refused(tmp_path):
    from pipeline.summary import observation_line, observation_totals
    from stages.observations import load_user_observation

    path, bad = _depth_file(tmp_path, "some_bad", 0.3)
    rays = load_user_observation(path)
    assert bad > 0 and rays.dropped_invalid_depth == bad and len(rays) == 32 * 32 - bad
    counts = {"obj": {"file": path.name, **rays.counts()}}
    assert observation_totals(counts)["observations.dropped_invalid_depth"] == bad
    assert f"{bad} negative or non-finite depth pixels (most in some_bad.json; " in observation_line(counts)
    clean = {"a": {"file": "a.npz", **load_user_observation(_depth_file(tmp_path, "a", 0.0)[0]).counts()}}
    assert observation_line(clean).endswith("0 negative or non-finite depth pixels (per file: observations.csv)"), \
        "with nothing dropped no file is named as the worst"
    worse, _ = _depth_file(tmp_path, "mostly_bad", 0.6)
    with pytest.raises(ValueError, match=r"mostly_bad\.json.*negative or non-finite"):
        load_user_observation(worse)


def _sphere_points(count: int) -> np.ndarray:
    """Points on a sphere of radius 0.3 at the cube's centre: an object's observed surface."""
    directions = np.random.default_rng(1).normal(size=(count, 3))
    return 0.3 * directions / np.linalg.norm(directions, axis=1, keepdims=True)


def test_origins_among_the_objects_points_are_refused_or_counted(tmp_path):
    """A file whose origin is the object's centre (zeros, or a camera-frame origin) made every ray
    claim the object's inside free: IoU 0.16 against 0.81 with the camera centres, silently. Most
    rays starting among the points is refused; a few are counted and named in the summary line;
    zero-length rays and points outside the cube (a room's walls) do not count."""
    from pipeline.summary import observation_line
    from stages.observations import load_user_observation

    points = _sphere_points(1000)
    np.savez(tmp_path / "centre.npz", points=points, origin=np.zeros(3))
    with pytest.raises(ValueError, match=r"centre\.npz: 1000 of its 1000 rays start inside the bounding box"):
        load_user_observation(tmp_path / "centre.npz")
    origins = np.tile([0.0, 0.0, 2.0], (1000, 1))
    origins[:300] = 0.0
    origins[300:400] = points[300:400]
    walls = np.array([[3.0, 0, 0], [-3.0, 0, 0], [0, 3.0, 0], [0, -3.0, 0], [0, 0, 3.0], [0, 0, -3.0]])
    np.savez(tmp_path / "some.npz", points=np.concatenate([points, walls]),
             origins=np.concatenate([origins, np.tile([0.0, 0.0, 2.0], (6, 1))]))
    rays = load_user_observation(tmp_path / "some.npz")
    assert rays.origins_among_points == 300 and len(rays) == 1006
    line = observation_line({"obj": {"file": "some.npz", **rays.counts()}})
    assert "300 rays start inside the bounding box" in line
    np.savez(tmp_path / "good.npz", points=points, origin=[0.0, 0.0, 2.0])
    good = load_user_observation(tmp_path / "good.npz")
    assert good.origins_among_points == 0
    assert "bounding box" not in observation_line({"obj": {"file": "good.npz", **good.counts()}})


def test_depth_views_of_different_sizes_are_read_each_with_its_camera(tmp_path):
    """Two sensors of one object need not share an image size; before, such a file was refused
    ("depth views have different sizes")."""
    from stages.observations import load_user_observation

    views = []
    for name, (h, w), pose_z in (("small", (24, 32), -1.5), ("large", (48, 64), 1.5)):
        np.save(tmp_path / f"{name}.npy", np.full((h, w), 1.5))
        pose = np.eye(4)
        pose[:3, 3] = [0, 0, pose_z]
        if pose_z > 0:
            pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # facing back towards the origin
        views.append({"depth": f"{name}.npy", "K": [[30, 0, w / 2], [0, 30, h / 2], [0, 0, 1]],
                      "cam_to_world": pose.tolist()})
        (tmp_path / f"{name}.json").write_text(json.dumps({"views": views[-1:]}))
    (tmp_path / "both.json").write_text(json.dumps({"views": views}))
    small, large, both = (load_user_observation(tmp_path / f"{n}.json") for n in ("small", "large", "both"))
    assert len(small) == 24 * 32 and len(large) == 48 * 64 and len(both) == len(small) + len(large)
    assert np.array_equal(both.points, np.concatenate([small.points, large.points]))
    assert np.array_equal(both.origins[-1], [0, 0, 1.5])


def _view(**changes: object) -> dict:
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -1.5]
    return {"depth": "d.npy", "K": [[30, 0, 16], [0, 30, 16], [0, 0, 1]], "cam_to_world": pose.tolist(), **changes}


MALFORMED_OBSERVATIONS = [
    ("not json", "{views: ", "not valid JSON"),
    ("a list", [1, 2], "non-empty list of views"),
    ("no views", {"views": []}, "non-empty list of views"),
    ("views a dict", {"views": _view()}, "non-empty list of views"),
    ("a view without K", {"views": [{"depth": "d.npy", "cam_to_world": np.eye(4).tolist()}]}, r"view 0 lacks \['K'\]"),
    ("depth not a name", {"views": [_view(depth=3)]}, "must be the name of a .npy or 16-bit .png file"),
    ("missing depth file", {"views": [_view(depth="gone.npy")]}, "view 0: depth file .*gone.npy not found"),
    ("zero focal", {"views": [_view(K=[[0, 0, 16], [0, 0, 16], [0, 0, 1]])]}, "focal lengths must be positive"),
    ("negative focal", {"views": [_view(K=[[-30, 0, 16], [0, -30, 16], [0, 0, 1]])]}, "must be positive"),
    ("K 3x4", {"views": [_view(K=[[30, 0, 16, 0], [0, 30, 16, 0], [0, 0, 1, 0]])]}, "must be 3x3"),
    ("K transposed", {"views": [_view(K=[[30, 0, 0], [0, 30, 0], [16, 16, 1]])]}, "transposed"),
    ("K for another size", {"views": [_view(K=[[30, 0, 160], [0, 30, 160], [0, 0, 1]])]},
     "principal point .* far outside the 32x32 image"),
    ("a scaled pose", {"views": [_view(cam_to_world=(2 * np.eye(4)).tolist())]}, "view 0: .*not a rigid transform"),
    ("no reading", {"views": [_view(depth="zero.npy")]}, "none of its 1 depth views has a reading"),
    ("depth not npy", {"views": [_view(depth="text.npy")]}, "cannot read text.npy as a .npy array"),
    ("depth booleans", {"views": [_view(depth="flags.npy")]}, "flags.npy must hold one numeric"),
]


@pytest.mark.parametrize("case, spec, message", MALFORMED_OBSERVATIONS, ids=[c[0] for c in MALFORMED_OBSERVATIONS])
def test_a_malformed_depth_view_file_is_refused_naming_the_file_and_the_fault(tmp_path, case, spec, message):
    """The loader refuses it with a message naming the file and what is wrong, never a bare
    KeyError or TypeError; the cache key's digest, which reads the file first, either passes
    it on to the loader or refuses it with the same message."""
    from stages.observations import files_digest, load_user_observation

    np.save(tmp_path / "d.npy", np.full((32, 32), 1.5))
    np.save(tmp_path / "zero.npy", np.zeros((32, 32)))
    np.save(tmp_path / "flags.npy", np.ones((32, 32), bool))
    (tmp_path / "text.npy").write_text("1.5 1.5")
    path = tmp_path / "obj.json"
    path.write_text(spec if isinstance(spec, str) else json.dumps(spec))
    pattern = rf"obj\.json: .*{message}"
    with pytest.raises(ValueError, match=pattern):
        load_user_observation(path)
    try:
        files_digest([path])
    except (ValueError, FileNotFoundError) as err:
        assert re.search(pattern, str(err)), str(err)


@pytest.mark.parametrize("arrays, message", [
    ({"points": np.zeros((4, 3))}, r"the rays. origins are missing: add `origins` \(N, 3\).*found \['points'\]"),
    ({"points": np.zeros((4, 3)), "origin": np.zeros(2)}, r"origin must hold 3 numbers.*\(2,\)"),
    ({"pts": np.zeros((4, 3)), "origin": np.zeros(3)}, r"no `points` array \(N, 3\) among \['origin', 'pts'\]"),
], ids=["no origin", "a 2-vector origin", "no points"])
def test_a_malformed_point_file_is_refused_naming_what_is_missing(tmp_path, arrays, message):
    from stages.observations import load_user_observation

    path = tmp_path / "obj.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=rf"obj\.npz: {message}"):
        load_user_observation(path)


def test_a_truncated_weights_file_is_refused_before_any_work(tmp_path):
    from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS

    truncated = tmp_path / "cut.safetensors"
    truncated.write_bytes(DEFAULT_WEIGHTS.read_bytes()[:100_000])
    with pytest.raises(ValueError, match=r"backbone\.weights: .*cut\.safetensors"):
        Experiment(_cfg(tmp_path, f"backbone.weights={truncated}"))
    assert not (tmp_path / "cache").exists()


def _race(db: Path, start: float) -> subprocess.Popen:
    code = (f"import time, sys; sys.path.insert(0, {str(REPO)!r})\n"
            f"while time.time() < {start}: time.sleep(0.001)\n"
            "from pipeline.tracking import get_or_create_experiment\n"
            f"get_or_create_experiment('e', 'sqlite:///{db}')\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_processes_creating_one_store_at_once_all_succeed(tmp_path):
    """Without the store lock, 7 of 9 such processes failed in three trials (tables created twice)."""
    start = time.time() + 4
    procs = [_race(tmp_path / "mlflow.db", start) for _ in range(3)]
    errors = [p.communicate(timeout=120)[1].decode()[-500:] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], errors


def _half_built_store(db: Path) -> None:
    """Create a store while writes beyond 200 kB fail (a full disk; SQLite reports it as a full
    database or as a disk I/O error, depending on the file system)."""
    code = ("import resource, signal\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))\n"
            "from mlflow import MlflowClient\n"
            f"MlflowClient(tracking_uri='sqlite:///{db}').search_experiments(max_results=1)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    failure = done.stderr.lower()
    assert done.returncode != 0 and ("full" in failure or "disk i/o error" in failure), done.stderr[-500:]


def test_a_store_left_half_built_by_a_full_disk_is_moved_aside_and_recreated(tmp_path):
    from pipeline.tracking import get_or_create_experiment

    db = tmp_path / "mlflow.db"
    _half_built_store(db)
    assert db.exists()
    check = [sys.executable, "-c", f"from mlflow import MlflowClient; MlflowClient(tracking_uri='sqlite:///{db}')"]
    unreadable = subprocess.run(check, capture_output=True, timeout=120).returncode != 0
    assert get_or_create_experiment("after", f"sqlite:///{db}")
    assert len(list(tmp_path.glob("mlflow.db.broken-*"))) == int(unreadable)


def test_a_store_whose_migration_stopped_midway_is_moved_aside_and_recreated(tmp_path):
    """A store stamped with an older schema than its tables (a migration killed midway) is
    refused by MLflow; holding no run, it is moved aside and created again."""
    import sqlite3

    from pipeline.tracking import get_or_create_experiment

    db = tmp_path / "mlflow.db"
    build = [sys.executable, "-c", f"from mlflow import MlflowClient; MlflowClient(tracking_uri='sqlite:///{db}')"
             ".search_experiments(max_results=1)"]
    assert subprocess.run(build, capture_output=True, timeout=120).returncode == 0
    with sqlite3.connect(db) as store:
        store.execute("UPDATE alembic_version SET version_num = '451aebb31d03'")
    assert subprocess.run(build, capture_output=True, timeout=120).returncode != 0
    assert get_or_create_experiment("after", f"sqlite:///{db}")
    assert len(list(tmp_path.glob("mlflow.db.broken-*"))) == 1


def _pipeline(args: list[str], tmp: Path, **popen) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", "pipeline", f"paths.outputs={tmp}", "debug=default", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600, **popen)


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_tracking_server_that_does_not_answer_fails_at_once_naming_the_uri(tmp_path):
    uri = f"http://127.0.0.1:{_closed_port()}"
    done = _pipeline([f"tracking.uri={uri}"], tmp_path)
    assert done.returncode != 0 and f"tracking.uri={uri}" in done.stderr
    assert not (tmp_path / "cache" / "render_observations").exists()


def test_a_small_address_space_limit_gives_a_message_not_an_abort(tmp_path):
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, resource.RLIM_INFINITY))

    done = _pipeline([], tmp_path, preexec_fn=limit)
    assert done.returncode == 2 and "ulimit -v" in done.stderr and done.returncode != -signal.SIGABRT


@pytest.mark.parametrize("entry, override", [("pipeline", "guidance.lambda_g=-1"),
                                             ("pipeline.quality", "score.chamfer.reduction=avg"),
                                             ("pipeline.figure", "guidance.through_network=flase"),
                                             ("pipeline.bench", "bench.table2.enabled=flase"),
                                             ("pipeline.capture_bench", "guidance.lambda_g=-1")])
def test_the_measuring_entry_points_refuse_bad_input_in_one_line(entry, override, tmp_path):
    """Before, these ended in Hydra's trace (`python -m pipeline` after its error line,
    bench.table2.enabled=flase ran the sweep, and the capture benchmark simulated its captures
    before checking the run's config)."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl"}
    figure_out = [f"figure.out={tmp_path / 'figure.png'}"] if entry == "pipeline.figure" else []
    done = subprocess.run([sys.executable, "-m", entry, f"paths.outputs={tmp_path}", "debug=default", *figure_out,
                           override], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    key = override.split("=")[0]
    assert done.returncode == 2, done.stderr[-2000:]
    assert done.stderr.strip().splitlines()[-1].startswith(f"error: {key}=") and "Traceback" not in done.stderr
    assert not (tmp_path / "cache").exists() and not (tmp_path / "capture_bench").exists()


@pytest.mark.parametrize("entry", ["pipeline.quality", "pipeline.figure"])
def test_the_ground_truth_entry_points_refuse_a_folder_of_captures(entry, tmp_path):
    """Captures have no ground-truth mesh: quality and the figure failed with a KeyError trace
    after running every capture; now one error line before any work, naming the dataset."""
    from tests.capture.util import write_capture

    write_capture(tmp_path / "captures" / "mug")
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl"}
    done = subprocess.run([sys.executable, "-m", entry, f"paths.outputs={tmp_path / 'out'}", "debug=default",
                           "dataset=captures", f"dataset.root={tmp_path / 'captures'}", "dataset.num_objects=null"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert done.stderr.strip().splitlines()[-1].startswith(f"error: dataset=captures: python -m {entry} compares")
    assert not (tmp_path / "out" / "cache").exists()


def test_a_depth_view_may_be_a_16_bit_png_with_its_scale(tmp_path):
    """Scanning datasets ship depth as 16-bit PNGs in millimetres; such a view (with its
    "depth_scale") gives the rays its metric .npy gives, and a scale that is missing, misplaced or
    not a positive number is refused naming the view."""
    from PIL import Image

    from stages.observations import load_user_observation

    millimetres = np.where(np.random.default_rng(0).random((32, 32)) < 0.2, 0, 1500).astype(np.uint16)
    np.save(tmp_path / "d.npy", millimetres / 1000.0)
    Image.fromarray(millimetres).save(tmp_path / "d.png")
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -1.5]
    view = {"K": [[30, 0, 16], [0, 30, 16], [0, 0, 1]], "cam_to_world": pose.tolist()}

    def rays(name: str, **extra):
        (tmp_path / f"{name}.json").write_text(json.dumps({"views": [view | extra]}))
        return load_user_observation(tmp_path / f"{name}.json")

    metric, png = rays("npy", depth="d.npy"), rays("png", depth="d.png", depth_scale=0.001)
    assert len(png) == int((millimetres > 0).sum())
    np.testing.assert_allclose(png.points, metric.points, atol=1e-12)
    for name, extra, match in [("unscaled", {"depth": "d.png"}, r'view 0: the 16-bit PNG depth d\.png needs "depth_scale"'),
                               ("misplaced", {"depth": "d.npy", "depth_scale": 0.001}, "applies only to a .png depth"),
                               ("negative", {"depth": "d.png", "depth_scale": -1}, "must be a positive number"),
                               ("text", {"depth": "d.png", "depth_scale": "mm"}, "must be a positive number")]:
        with pytest.raises(ValueError, match=match):
            rays(name, **extra)
    Image.fromarray((millimetres // 10).astype(np.uint8)).save(tmp_path / "d8.png")
    with pytest.raises(ValueError, match="must be a 16-bit single-channel PNG"):
        rays("eight_bit", depth="d8.png", depth_scale=0.01)


def test_a_depth_views_mask_keeps_only_the_objects_readings(tmp_path):
    """A scene's depth sees the table and other objects too, and every reading inside the cube
    became the object's surface; a view's "mask" keeps the object's pixels only: the rays equal
    those of the object's depth alone, the rest counted, and the mask enters the files' digest."""
    from PIL import Image

    from pipeline.summary import observation_line
    from stages.observations import files_digest, load_user_observation

    rows, cols = np.indices((32, 32))
    on_object = (rows - 16) ** 2 + (cols - 16) ** 2 < 64
    np.save(tmp_path / "scene.npy", np.where(on_object, 1.5, 1.8))
    np.save(tmp_path / "object.npy", np.where(on_object, 1.5, 0.0))
    Image.fromarray(on_object.astype(np.uint8) * 255).save(tmp_path / "m.png")
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, -1.9]
    view = {"K": [[30, 0, 16], [0, 30, 16], [0, 0, 1]], "cam_to_world": pose.tolist()}

    def write(name: str, **extra) -> Path:
        (tmp_path / f"{name}.json").write_text(json.dumps({"views": [view | extra]}))
        return tmp_path / f"{name}.json"

    masked = load_user_observation(write("masked", depth="scene.npy", mask="m.png"))
    alone = load_user_observation(write("alone", depth="object.npy"))
    np.testing.assert_array_equal(masked.points, alone.points)
    assert masked.dropped_outside_mask == 32 * 32 - on_object.sum() and alone.dropped_outside_mask == 0
    assert f"; {masked.dropped_outside_mask} depth readings outside their views' masks left out" in \
        observation_line({"masked": {"file": "masked.json", **masked.counts()}})
    before = files_digest([tmp_path / "masked.json"])
    Image.fromarray(np.pad(on_object[1:], ((0, 1), (0, 0))).astype(np.uint8) * 255).save(tmp_path / "m.png")
    assert files_digest([tmp_path / "masked.json"]) != before, "the mask's content enters the key"
    Image.fromarray(np.ones((16, 32), np.uint8)).save(tmp_path / "small.png")
    with pytest.raises(ValueError, match=r"view 0: mask small\.png is 32x16, its depth 32x32"):
        load_user_observation(write("small", depth="scene.npy", mask="small.png"))
    with pytest.raises(FileNotFoundError, match=r"view 0: mask file .*gone\.png not found"):
        files_digest([write("gone", depth="scene.npy", mask="gone.png")])
    with pytest.raises(ValueError, match='"mask" must be the name of an image file'):
        load_user_observation(write("number", depth="scene.npy", mask=3))


@pytest.mark.parametrize("misread, mend", [
    (lambda pose: pose @ np.diag([1.0, -1.0, -1.0, 1.0]), "with the poses read in OpenGL / Blender camera axes (y up, "
                                                         "z backward), 100% of them would: negate the second and third "
                                                         "columns of cam_to_world"),
    (np.linalg.inv, "with the poses read as world-to-camera, 100% of them would: invert cam_to_world"),
    (lambda pose: np.linalg.inv(pose @ np.diag([1.0, -1.0, -1.0, 1.0])),
     "read as world-to-camera in OpenGL / Blender camera axes, 100% of them would: invert cam_to_world, then negate"),
], ids=["opengl", "world_to_camera", "both"])
def test_a_depth_view_whose_pose_is_given_the_common_wrong_way_is_refused_with_the_mend(tmp_path, misread, mend):
    """Poses in OpenGL axes (Blender, NeRF) or world-to-camera matrices put every point outside the
    cube, and the message only asked about the frame; it now names the misreading that would fit."""
    from stages.observations import load_user_observation
    from stages.rendering.cameras import orbit_camera

    camera = orbit_camera(40.0, 25.0, 1.5, 32, 32, 60.0)
    np.save(tmp_path / "d.npy", np.full((32, 32), 1.5))
    view = {"depth": "d.npy", "K": camera.K.tolist()}
    (tmp_path / "right.json").write_text(json.dumps({"views": [view | {"cam_to_world": camera.cam_to_world.tolist()}]}))
    assert len(load_user_observation(tmp_path / "right.json")) == 32 * 32
    (tmp_path / "wrong.json").write_text(json.dumps({"views": [view | {"cam_to_world": misread(camera.cam_to_world).tolist()}]}))
    with pytest.raises(ValueError, match="none of its 1024 points lies inside") as info:
        load_user_observation(tmp_path / "wrong.json")
    assert mend in str(info.value)
    far = camera.cam_to_world.copy()
    far[:3, 3] += 10.0
    (tmp_path / "far.json").write_text(json.dumps({"views": [view | {"cam_to_world": far.tolist()}]}))
    with pytest.raises(ValueError, match=r"observations\.frame=mesh\)$"):
        load_user_observation(tmp_path / "far.json")


OWN_SCHEDULES = '''
class Negative:
    def __call__(self, t):
        return 1.0 - 2.0 * t


class NotANumber:
    def __call__(self, t):
        return float("nan") if t > 0.3 else 1.0


class Raising:
    def __call__(self, t):
        return 1.0 / (0.5 - t)
'''


@pytest.mark.parametrize("name,message", [("Negative", r"\(t=0\.5\d*\)=-0\.\d+: a schedule must give a finite"),
                                          ("NotANumber", r"\(t=0\.3\d*\)=nan: a schedule must give a finite"),
                                          ("Raising", "calling it at t=0.5 raised ZeroDivisionError")])
def test_own_schedules_that_give_no_usable_weight_are_refused(name, message, tmp_path, monkeypatch):
    """Before, a schedule of one's own returning a negative weight guided away from the
    observations, and a NaN fell back to the unguided velocity at every step, both silently."""
    (tmp_path / "own_schedules.py").write_text(OWN_SCHEDULES)
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = compose_config(["debug=default", "sampler.steps=20", f"paths.outputs={tmp_path}",
                          f"+guidance.schedules.own={{_target_: own_schedules.{name}}}", "guidance.schedule=own"])
    with pytest.raises(ConfigError, match=rf"guidance\.schedules\.own.*{message}"):
        Experiment(cfg, progress=False)
    monkeypatch.delitem(sys.modules, "own_schedules", raising=False)


def test_an_own_likelihood_without_the_protocol_is_refused_naming_what_it_lacks(tmp_path, monkeypatch):
    """Before, a likelihood of one's own without ``violations`` or ``grid_logits`` failed after the
    renders, in the observations stage or at the end of pipeline.quality."""
    (tmp_path / "own_likelihoods.py").write_text("class CountsOnly:\n    def observe(self, rays, resolution):\n"
                                                 "        return None\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = compose_config(["debug=default", f"paths.outputs={tmp_path}",
                          "+guidance.likelihoods.own={_target_: own_likelihoods.CountsOnly}", "guidance.likelihood=own"])
    with pytest.raises(ConfigError, match=r"guidance\.likelihoods\.own='CountsOnly': has no lattice_factor, "
                                          r"grid_logits, violations: a likelihood needs"):
        Experiment(cfg, progress=False)
    assert not (tmp_path / "cache").exists()
    monkeypatch.delitem(sys.modules, "own_likelihoods", raising=False)
