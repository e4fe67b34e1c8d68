"""Shared fixtures: composing configs with Hydra's compose API on tiny debug settings."""
from __future__ import annotations

import os

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from pipeline.config import CONF_DIR

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def compose_config(overrides: list[str] | None = None, name: str = "config") -> DictConfig:
    """The composed config as `python -m pipeline <overrides>` would see it (no Hydra runtime)."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(name, overrides=list(overrides or []))


@pytest.fixture
def debug_cfg(tmp_path) -> DictConfig:
    """Debug config writing into a temporary outputs folder, tracking off."""
    return compose_config(["debug=default", f"paths.outputs={tmp_path}", "tracking.enabled=false"])


def observed_inputs(cfg: DictConfig, num_views: int = 1, with_rays: bool = True):
    """Render the config's objects (observation stages only) and build every object's method
    inputs; returns (experiment, inputs)."""
    from pipeline.experiment import Experiment
    from pipeline.graph import RENDER, observation_graph
    from stages.inputs import object_inputs

    experiment = Experiment(cfg, progress=False, graph=observation_graph())
    experiment.executor.run()
    backbone = experiment.context.backbone
    inputs = [object_inputs(cfg, o.object_id, experiment.executor.artifact(RENDER, i), backbone, num_views, with_rays)
              for i, o in enumerate(experiment.objects)]
    return experiment, inputs


REPO = CONF_DIR.parent


def run_pipeline(args: list[str], tmp, module: str = "pipeline"):
    """Run `python -m <module> <args>` in a subprocess with outputs under ``tmp``; with
    tracking.uri unset its MLflow store is ``tmp/mlflow.db`` (the default store is in paths.outputs)."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", module, f"paths.outputs={tmp}", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)


def tracked_runs(store, experiment: str):
    """The runs of an experiment of the store ``store/mlflow.db`` as a DataFrame (the process's
    tracking URI is restored afterwards: a test relying on $MLFLOW_TRACKING_URI sees its own)."""
    import mlflow
    from mlflow.tracking._tracking_service.utils import _use_tracking_uri

    with _use_tracking_uri(f"sqlite:///{store}/mlflow.db"):
        return mlflow.search_runs(experiment_names=[experiment])


@pytest.fixture(scope="session")
def table2_store(tmp_path_factory):
    """A debug Table 2 sweep (1 object, 2 / 4 steps), run once per test session; its store folder
    (its console output in ``sweep.log`` there)."""
    store = tmp_path_factory.mktemp("table2")
    proc = run_pipeline(["+ablation=table2", "debug=default", "dataset.num_objects=1", "table2.short_steps=2",
                         "table2.long_steps=4", "-m"], store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (store / "sweep.log").write_text(proc.stdout + proc.stderr)
    return store


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mlflow_api(base: str, path: str, body: dict | None = None) -> dict:
    """A call of the MLflow REST API of the server at ``base`` (POST when ``body`` is given)."""
    import json
    import urllib.request

    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(f"{base}/api/2.0/mlflow/{path}", data=data, headers={"Content-Type": "application/json"})
    return json.load(urllib.request.urlopen(request, timeout=10))


@pytest.fixture
def mlflow_server(table2_store):
    """`mlflow server` on 127.0.0.1 over the Table 2 sweep's store; yields its base URL."""
    import subprocess
    import sys
    import time
    import urllib.request
    from pathlib import Path

    port = _free_port()
    server = subprocess.Popen([str(Path(sys.executable).parent / "mlflow"), "server", "--backend-store-uri",
                               f"sqlite:///{table2_store}/mlflow.db", "--host", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 90
        while time.time() < deadline:
            try:
                urllib.request.urlopen(f"{base}/health", timeout=2)
                break
            except OSError:
                time.sleep(0.5)
        yield base
    finally:
        server.terminate()
        server.wait(timeout=30)
