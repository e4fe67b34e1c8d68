"""Tests of MLflow tracking: job runs, statuses, non-finite metrics, parent/child runs, the sweep callback."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline.config import REPO_ROOT
from pipeline.tracking import (
    PARENT_RUN_ENV,
    PARENT_RUN_FILE,
    TAG_HOST,
    TAG_NONFINITE,
    TAG_PARENT,
    TAG_PID,
    JobRun,
    default_tracking_uri,
    find_child_runs,
    find_runs,
    get_or_create_experiment,
    mark_stale_runs,
    read_parent_run,
    resolve_tracking_uri,
    write_parent_run,
)


@pytest.fixture(scope="module")
def uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One sqlite store for the module: creating its tables costs seconds."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


@pytest.fixture(scope="module")
def client(uri: str):
    """A client on the module's store, for checking what the code under test wrote."""
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def test_job_run_logs_params_metrics_artifacts_and_finishes(uri: str, client, tmp_path: Path) -> None:
    table = tmp_path / "objects.csv"
    table.write_text("object,chamfer\na,0.1\n")
    params = {"guidance.lambda_g": 4, "views": [0, 1]}
    with JobRun(uri, "t-basic", "lambda_g=4", params=params, tags={"obsguide.key.render": "ab"}) as run:
        run.log_metrics({"chamfer": 0.25, "steps": 12})
        run.log_metrics({"chamfer": 0.2}, step=1)
        run.log_artifact(table, "tables")
        run.log_text("hello", "notes/a.txt")
        run.log_dict({"a": 1}, "config.json")
        run.set_tags({"obsguide.kind": "job"})
    logged = client.get_run(run.run_id)
    assert logged.info.status == "FINISHED" and logged.info.run_name == "lambda_g=4"
    assert logged.data.params == {"guidance.lambda_g": "4", "views": "[0, 1]"}
    assert logged.data.metrics == {"chamfer": 0.2, "steps": 12.0}
    assert [m.step for m in client.get_metric_history(run.run_id, "chamfer")] == [0, 1]
    tags = logged.data.tags
    assert (tags[TAG_PID], tags[TAG_HOST]) == (str(os.getpid()), socket.gethostname())
    assert (tags["obsguide.key.render"], tags["obsguide.kind"]) == ("ab", "job")
    assert TAG_PARENT not in tags
    artifacts = Path(run.artifact_uri)
    assert (artifacts / "tables" / "objects.csv").read_text() == table.read_text()
    assert (artifacts / "notes" / "a.txt").read_text() == "hello"
    assert json.loads((artifacts / "config.json").read_text()) == {"a": 1}
    assert Path(uri.removeprefix("sqlite:///")).parent / "mlartifacts" in artifacts.parents


def test_long_param_values_are_truncated(uri: str, client) -> None:
    with JobRun(uri, "t-basic", "long", params={"text": "x" * 7000}) as run:
        pass
    assert len(client.get_run(run.run_id).data.params["text"]) == 6000


@pytest.mark.parametrize("error,status", [(RuntimeError("boom"), "FAILED"), (KeyboardInterrupt(), "KILLED")])
def test_exceptions_end_the_run_and_propagate(uri: str, client, error: BaseException, status: str) -> None:
    with pytest.raises(type(error)):
        with JobRun(uri, "t-fail", "failing") as run:
            raise error
    logged = client.get_run(run.run_id)
    assert logged.info.status == status
    assert logged.data.tags["obsguide.error"].startswith(type(error).__name__)


def test_non_finite_metrics_are_tagged_not_logged(uri: str, client) -> None:
    with JobRun(uri, "t-nan", "nan") as run:
        run.log_metrics({"ok": 1.0, "bad": math.nan})
        run.log_metrics({"worse": -math.inf, "bad": math.inf})
    logged = client.get_run(run.run_id)
    assert logged.data.metrics == {"ok": 1.0}
    assert logged.data.tags[TAG_NONFINITE] == "bad,worse"
    assert run.nonfinite_metrics == {"bad": 2, "worse": 1}


def test_children_point_at_their_parent(uri: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import mlflow

    parent = JobRun(uri, "t-sweep", "sweep", tags={"obsguide.kind": "sweep"}).start()
    for lam in (1, 2):
        with JobRun(uri, "t-sweep", f"lambda_g={lam}", {"lambda_g": lam}, parent_run_id=parent.run_id) as child:
            child.log_metrics({"score": lam})
    parent.end()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    query = f"tags.mlflow.parentRunId = '{parent.run_id}'"
    children = mlflow.search_runs(experiment_names=["t-sweep"], filter_string=query)
    assert sorted(children["tags.mlflow.runName"]) == ["lambda_g=1", "lambda_g=2"]
    assert [run.info.run_name for run in find_child_runs(uri, parent.run_id)] == ["lambda_g=1", "lambda_g=2"]
    table = find_runs(uri, "t-sweep", filter_string="params.lambda_g = '2'")
    assert list(table["run_name"]) == ["lambda_g=2"] and list(table["metrics.score"]) == [2.0]
    assert len(find_runs(uri, "t-sweep")) == 3 and find_runs(uri, "no-such-experiment").empty


def test_mark_stale_runs_kills_only_dead_local_runs(uri: str, client) -> None:
    experiment_id = get_or_create_experiment("t-stale", uri)
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid, host = child.stdout.strip(), socket.gethostname()
    owners = {"dead": (host, dead_pid), "alive": (host, str(os.getpid())), "remote": ("elsewhere", dead_pid)}
    runs = {
        name: client.create_run(experiment_id, tags={TAG_HOST: h, TAG_PID: p}, run_name=name)
        for name, (h, p) in owners.items()
    }
    assert mark_stale_runs(uri, experiment_id) == [runs["dead"].info.run_id]
    status = {name: client.get_run(run.info.run_id).info.status for name, run in runs.items()}
    assert status == {"dead": "KILLED", "alive": "RUNNING", "remote": "RUNNING"}


def test_tracking_uri_precedence(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    outputs = tmp_path / "elsewhere"
    assert resolve_tracking_uri("sqlite:////abs/x.db", outputs) == "sqlite:////abs/x.db"
    assert resolve_tracking_uri("", outputs) == "http://127.0.0.1:5000"
    assert resolve_tracking_uri(None, outputs) == "http://127.0.0.1:5000"
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert resolve_tracking_uri(None, outputs) == default_tracking_uri(outputs) == f"sqlite:///{outputs / 'mlflow.db'}"
    assert outputs.is_dir()
    monkeypatch.chdir(tmp_path)
    assert resolve_tracking_uri("sqlite:///rel/x.db", outputs) == f"sqlite:///{tmp_path / 'rel' / 'x.db'}"
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "false")
    assert resolve_tracking_uri("http://h:1", outputs) == "http://h:1" and os.environ["MLFLOW_ALLOW_FILE_STORE"] == "false"
    assert resolve_tracking_uri(f"file://{tmp_path}", outputs) == f"file://{tmp_path}"
    assert os.environ["MLFLOW_ALLOW_FILE_STORE"] == "true"


def test_parent_run_hand_off(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PARENT_RUN_ENV, raising=False)
    assert read_parent_run(tmp_path) is None
    monkeypatch.setenv(PARENT_RUN_ENV, "from-env")
    assert read_parent_run(tmp_path) == {"run_id": "from-env", "experiment": None, "uri": None, "swept": None}
    write_parent_run(tmp_path, "from-file", "exp", "sqlite:////x.db", ["guidance.lambda_g"])
    assert read_parent_run(tmp_path) == {"run_id": "from-file", "experiment": "exp", "uri": "sqlite:////x.db",
                                         "swept": ["guidance.lambda_g"]}


APP = '''
import hydra
from pipeline.callbacks import job_parent_run
from pipeline.tracking import JobRun


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg):
    parent = job_parent_run()
    with JobRun(parent["uri"], parent["experiment"], f"x={cfg.x}", {"x": cfg.x}, parent_run_id=parent["run_id"]) as run:
        run.log_metrics({"y": 10 * cfg.x})


if __name__ == "__main__":
    main()
'''

CONFIG = """
x: 0
tracking: {{enabled: true, uri: "{uri}", experiment: t-hydra, sweep_name: tiny-sweep}}
hydra:
  callbacks:
    mlflow: {{_target_: pipeline.callbacks.MlflowSweepCallback}}
  run: {{dir: "{root}/run"}}
  sweep: {{dir: "{root}/multirun", subdir: "${{hydra.job.num}}"}}
"""


def test_sweep_callback_opens_and_summarises_a_parent_run(uri: str, client, tmp_path: Path) -> None:
    (tmp_path / "app.py").write_text(APP)
    (tmp_path / "config.yaml").write_text(textwrap.dedent(CONFIG.format(uri=uri, root=tmp_path)))
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    env.pop(PARENT_RUN_ENV, None)
    command = [sys.executable, "app.py", "-m", "x=1,2"]
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "multirun" / PARENT_RUN_FILE).is_file()
    record = read_parent_run(tmp_path / "multirun")
    assert (record["experiment"], record["uri"]) == ("t-hydra", uri)
    parent = client.get_run(record["run_id"])
    assert parent.info.status == "FINISHED" and parent.info.run_name == "tiny-sweep"
    assert parent.data.tags["obsguide.kind"] == "sweep" and parent.data.tags["obsguide.overrides"] == "x=1,2"
    assert parent.data.metrics == {"children_finished": 2.0, "children_failed": 0.0, "children_total": 2.0}
    rows = list(csv.DictReader(io.StringIO((Path(parent.info.artifact_uri) / "summary.csv").read_text())))
    summary = [(row["run_name"], row["status"], row["y"]) for row in rows]
    assert summary == [("x=1", "FINISHED", "10.0"), ("x=2", "FINISHED", "20.0")]


class _RecordingRun:
    """Stands in for a JobRun: records what log_shapes hands to MLflow."""

    def __init__(self) -> None:
        self.folders: dict[str, list[str]] = {}
        self.dicts: dict[str, dict] = {}

    def log_artifact(self, path, artifact_path=None) -> None:
        self.folders[artifact_path] = sorted(p.name for p in Path(path).iterdir())

    def log_dict(self, obj, artifact_file) -> None:
        self.dicts[artifact_file] = obj


def test_logged_shapes_come_with_each_mesh_files_frame(tmp_path: Path) -> None:
    """tracking.log_meshes on a mesh folder: each branch's shapes under meshes/<node>/, named by
    object, and to_file_frame.json, whose similarity takes the canonical mesh onto the file's."""
    import numpy as np
    import trimesh

    from pipeline.experiment import Experiment
    from pipeline.run_logging import log_shapes
    from tests.conftest import compose_config

    box = trimesh.creation.box([0.4, 0.2, 0.1])
    box.apply_translation([5.0, -3.0, 2.0])
    (tmp_path / "meshes" / "my box").mkdir(parents=True)
    box.export(tmp_path / "meshes" / "my box" / "box.obj")
    cfg = compose_config(["debug=default", f"paths.outputs={tmp_path / 'out'}", "dataset=mesh_folder",
                          f"dataset.root={tmp_path / 'meshes'}", "dataset.num_objects=1", "tracking.log_meshes=true"])
    experiment = Experiment(cfg, progress=False)
    ex = experiment.executor
    ex.runs = ex.resolve()
    for node in ("decode", "decode_prior"):
        ex.runs[node].entries[0].mkdir(parents=True)
        (ex.runs[node].entries[0] / "pred.ply").write_bytes(b"ply")
    run = _RecordingRun()
    logged = log_shapes(run, experiment)
    entry = ex.runs["decode"].entries[0].name
    assert run.folders == {"meshes/decode_prior": [f"{entry}.ply"], "meshes/decode": [f"{entry}.ply"]}, "an unsafe id: its entry"
    assert logged == ["meshes/decode_prior/", "meshes/decode/", "meshes/to_file_frame.json"]
    back = np.array(run.dicts["meshes/to_file_frame.json"]["to_file_frame"]["my box"])
    moved_back = experiment.objects[0].load().vertices @ back[:3, :3].T + back[:3, 3]
    np.testing.assert_allclose([moved_back.min(axis=0), moved_back.max(axis=0)], box.bounds, atol=1e-9)


@pytest.mark.parametrize("tracked", [True, False])
def test_the_shapes_line_says_how_to_log_the_shapes_only_where_a_run_is_tracked(tmp_path: Path, tracked: bool) -> None:
    """Without a logged mesh the line names the cache folder of the method's shapes; it points to
    tracking.log_meshes only when tracking is on (with tracking off that key logs nothing)."""
    from pipeline.experiment import Experiment
    from pipeline.run_logging import shapes_line
    from tests.conftest import compose_config

    cfg = compose_config(["debug=default", f"paths.outputs={tmp_path}", f"tracking.enabled={str(tracked).lower()}"])
    experiment = Experiment(cfg, progress=False)
    experiment.executor.runs = experiment.executor.resolve()
    line = shapes_line(experiment, [])
    folder = experiment.executor.runs["decode"].entries[0].parent
    assert line.startswith(f"shapes: {folder}/*/pred.ply (the canonical frame")
    assert ("tracking.log_meshes=true logs them to the run as meshes/decode/" in line) == tracked
    assert ("tracking.enabled=false" in line) != tracked


def test_a_capture_runs_shapes_line_points_to_its_reconstruction_in_its_own_frame(tmp_path: Path) -> None:
    """A capture's result is its reconstruction in the camera (or world) frame; the line pointed to
    the canonical decoded shapes instead."""
    from pipeline.experiment import Experiment
    from pipeline.run_logging import shapes_line
    from tests.capture.util import write_capture
    from tests.conftest import compose_config

    write_capture(tmp_path / "captures" / "mug")
    cfg = compose_config(["debug=default", f"paths.outputs={tmp_path / 'out'}", "dataset=captures",
                          f"dataset.root={tmp_path / 'captures'}", "dataset.num_objects=null"])
    experiment = Experiment(cfg, progress=False)
    experiment.executor.runs = experiment.executor.resolve()
    folder = experiment.executor.runs["capture_result"].entries[0].parent
    assert shapes_line(experiment, []).startswith(f"shapes: {folder}/*/mesh.ply (each capture's camera frame (with "
                                                  "views, its poses' world frame), in metres, one cache entry per object")
    assert shapes_line(experiment, ["meshes/decode/", "meshes/capture_result/"]) == (
        "meshes logged: meshes/decode/, meshes/capture_result/ (meshes/decode/ in the canonical frame; "
        "meshes/capture_result/ in each capture's camera frame (with views, its poses' world frame), in metres)")
