"""MLflow tracking: a child run per job, a parent run per multirun, safe under parallel jobs.

Every call goes through an explicit MlflowClient bound to a URI; the fluent API's global state
(active run, MLFLOW_RUN_ID, the global tracking URI) is never used, because MLFLOW_RUN_ID would
override parent_run_id and a global URI leaks between tests and jobs. `mlflow` is imported inside
functions: importing it costs about a second, which `--help` and config tests should not pay.

How a job finds its parent: the sweep callback (pipeline.callbacks) writes PARENT_RUN_FILE into the
Hydra sweep dir and sets PARENT_RUN_ENV in the launching process before any job starts;
`read_parent_run(sweep_dir)` reads the file, falling back to the environment variable.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import random
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar

from pipeline.cache import atomic_write_json, pid_alive

if TYPE_CHECKING:
    import pandas
    from mlflow import MlflowClient
    from mlflow.entities import Run

PARENT_RUN_FILE = "mlflow_parent_run.json"
PARENT_RUN_ENV = "OBSGUIDE_PARENT_RUN_ID"
TAG_PARENT = "mlflow.parentRunId"
TAG_PID = "obsguide.pid"
TAG_HOST = "obsguide.host"
TAG_NONFINITE = "obsguide.nonfinite_metrics"
TAG_ERROR = "obsguide.error"
TAG_DESCRIPTION = "mlflow.note.content"
TAG_EXPERIMENT_KIND = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
"""MLflow 3's UI opens an experiment of this kind on its runs table (not on the GenAI overview)."""
_SQLITE_PREFIX = "sqlite:///"
_RETRY_BUDGET_S = 10.0
_BATCH = 100
_RUN_COLUMNS = ["run_id", "experiment_id", "run_name", "status", "artifact_uri", "start_time", "end_time"]
_log = logging.getLogger(__name__)
T = TypeVar("T")


def default_tracking_uri(outputs: str | os.PathLike[str], create: bool = True) -> str:
    """`sqlite:///<outputs>/mlflow.db` (the run's paths.outputs), creating the folder if needed
    (unless ``create`` is false: a reader of the store creates nothing)."""
    folder = Path(outputs).absolute()
    if create:
        folder.mkdir(parents=True, exist_ok=True)
    return f"{_SQLITE_PREFIX}{folder / 'mlflow.db'}"


def check_store_exists(uri: str) -> None:
    """Raise FileNotFoundError naming the file when a sqlite store does not exist: reading it
    would create an empty one there (and its folders) and then report that it holds no runs."""
    path = _sqlite_path(uri)
    if path is not None and not path.is_file():
        raise FileNotFoundError(f"no MLflow store at {path}: set tracking.uri, or paths.outputs to the folder the "
                                "sweep wrote to (its mlflow.db)")


def _sqlite_path(uri: str) -> Path | None:
    """The database file of a sqlite URI (absolute), or None for other stores."""
    if not uri.startswith(_SQLITE_PREFIX):
        return None
    return Path(uri[len(_SQLITE_PREFIX) :].split("?", 1)[0]).absolute()


def resolve_tracking_uri(configured: str | None, outputs: str | os.PathLike[str], create: bool = True) -> str:
    """The URI to log to: a non-empty configured value, else $MLFLOW_TRACKING_URI, else the
    SQLite store in the run's outputs folder (paths.outputs).

    A relative sqlite path is made absolute (jobs and the launcher must hit the same file whatever
    their working directory). MLFLOW_ALLOW_FILE_STORE is set only when a file: URI is asked for,
    since mlflow 3 refuses file stores otherwise.
    """
    for candidate in (configured, os.environ.get("MLFLOW_TRACKING_URI")):
        uri = str(candidate).strip() if candidate is not None else ""
        if not uri:
            continue
        if uri.startswith("file:"):
            os.environ["MLFLOW_ALLOW_FILE_STORE"] = "true"
        path = _sqlite_path(uri)
        if path is not None and "?" not in uri:
            uri = f"{_SQLITE_PREFIX}{path}"
        return uri
    return default_tracking_uri(outputs, create)


def check_tracking_uri(uri: str, timeout_s: float = 3.0) -> None:
    """Fail within seconds, naming the URI, when an MLflow server URI has no server behind it
    (MLflow's own client retries for minutes before it gives up)."""
    import urllib.error
    import urllib.request

    if not uri.startswith(("http://", "https://")):
        return
    try:
        with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as answer:
            answer.read()
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"tracking.uri={uri}: no MLflow server answers at {uri}/health ({exc}); start one "
                           f"(mlflow server --host 127.0.0.1 --port ...), fix the URI, or leave tracking.uri unset "
                           f"for the SQLite store in paths.outputs") from exc


def ui_hint(uri: str, experiment_id: str, port: int = 5000) -> str:
    """How to open an experiment's runs table in the MLflow UI (``workflowType=machine_learning``:
    MLflow 3's UI otherwise opens on its GenAI pages)."""
    page = f"#/experiments/{experiment_id}/runs?workflowType=machine_learning"
    if uri.startswith(("http://", "https://")):
        return f"{uri.rstrip('/')}/{page}"
    return f"mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port {port}, then http://127.0.0.1:{port}/{page}"


def _is_lock_error(exc: BaseException) -> bool:
    """Whether an exception is SQLite contention (worth retrying), judged by its text."""
    text = str(exc).lower()
    return "database is locked" in text or "database table is locked" in text


def call_with_retry(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Call `fn`, retrying with jittered exponential backoff (about 10 s in all) on SQLite locks.

    Parallel jobs writing one SQLite store hit 'database is locked'; a locked write did not commit,
    so retrying it is safe.
    """
    delay, waited = 0.05, 0.0
    while True:
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            if not _is_lock_error(exc) or waited >= _RETRY_BUDGET_S:
                raise
            pause = min(delay * random.uniform(0.5, 1.5), _RETRY_BUDGET_S - waited)
            _log.debug("MLflow store busy (%s); retrying in %.2f s", exc, pause)
            time.sleep(pause)
            waited += pause
            delay *= 2


@lru_cache(maxsize=8)
def _client(uri: str) -> MlflowClient:
    """One MlflowClient per URI per process.

    A SQLite store is opened under an exclusive lock on ``<db>.lock``: opening a new store
    creates its tables (alembic migrations), and two processes doing that at once corrupt it.
    A store left half-built by a failed creation (a full disk, a killed process) that holds no
    run is moved aside to ``<db>.broken-<time>`` and created again; one that holds runs is
    refused with what to do.
    """
    from mlflow import MlflowClient

    path = _sqlite_path(uri)
    if path is None:
        return call_with_retry(MlflowClient, tracking_uri=uri)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _store_lock(path):
        try:
            return call_with_retry(MlflowClient, tracking_uri=uri)
        except Exception as exc:
            _recover_half_built_store(path, exc)
            return call_with_retry(MlflowClient, tracking_uri=uri)


@contextlib.contextmanager
def _store_lock(path: Path):
    """Exclusive advisory lock beside a SQLite store (the lock file is never deleted)."""
    fd = os.open(f"{path}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _stored_runs(path: Path) -> int:
    """How many runs a SQLite store holds (0 when it has no runs table or cannot be read)."""
    import sqlite3

    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            return int(db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]) if "runs" in tables else 0
    except sqlite3.Error:
        return 0


def _forget_engines(path: Path) -> None:
    """Close MLflow's cached SQLAlchemy engines of a store file, so that reopening it reads the
    new file (MLflow keeps one engine per URI for the life of the process)."""
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    engines = getattr(SqlAlchemyStore, "_engine_map", {})
    for uri in [u for u in engines if _sqlite_path(u) == path]:
        engines.pop(uri).dispose()


def _recover_half_built_store(path: Path, exc: Exception) -> None:
    """Move aside a store whose creation failed (it holds no run), or raise saying what to do."""
    if not path.exists():
        raise exc
    runs = _stored_runs(path)
    if runs:
        raise RuntimeError(f"MLflow store {path} (holding {runs} runs) cannot be opened: {exc}. If a migration was "
                           f"interrupted (full disk, killed process), free space and run `mlflow db upgrade "
                           f"sqlite:///{path}`, or restore a backup; to start afresh, move the file aside.") from exc
    _forget_engines(path)
    aside = path.with_name(f"{path.name}.broken-{time.strftime('%Y%m%d-%H%M%S')}")
    os.replace(path, aside)
    _log.warning("MLflow store %s could not be opened (%s) and held no run: moved aside to %s, creating it again",
                 path, exc, aside)


def _artifact_location(uri: str, experiment: str) -> str | None:
    """For a sqlite store, `<db folder>/mlartifacts/<experiment slug>`; other stores decide themselves."""
    path = _sqlite_path(uri)
    if path is None:
        return None
    slug = "".join(c if c.isalnum() or c in "._-" else "_" for c in experiment)
    return str(path.parent / "mlartifacts" / slug)


def get_or_create_experiment(name: str, uri: str) -> str:
    """The id of experiment `name`, creating it (or restoring it if deleted); safe against races.

    The experiment is tagged as model development (TAG_EXPERIMENT_KIND), so the MLflow UI opens it
    on its runs table.
    """
    from mlflow.exceptions import MlflowException

    client = _client(uri)
    experiment = call_with_retry(client.get_experiment_by_name, name)
    if experiment is None:
        try:
            return call_with_retry(client.create_experiment, name, artifact_location=_artifact_location(uri, name),
                                   tags={TAG_EXPERIMENT_KIND: EXPERIMENT_KIND})
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
            experiment = call_with_retry(client.get_experiment_by_name, name)
    if experiment.lifecycle_stage == "deleted":
        call_with_retry(client.restore_experiment, experiment.experiment_id)
    if experiment.tags.get(TAG_EXPERIMENT_KIND) != EXPERIMENT_KIND:
        call_with_retry(client.set_experiment_tag, experiment.experiment_id, TAG_EXPERIMENT_KIND, EXPERIMENT_KIND)
    return experiment.experiment_id


def _search_all(client: MlflowClient, experiment_ids: list[str], filter_string: str) -> list[Run]:
    """Every run matching the filter, following pagination, oldest first."""
    runs: list[Run] = []
    token = None
    while True:
        page = call_with_retry(
            client.search_runs,
            experiment_ids,
            filter_string,
            max_results=1000,
            order_by=["attributes.start_time ASC"],
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def _chunks(items: list[T], size: int) -> Iterable[list[T]]:
    """Consecutive slices of at most `size` items (MLflow caps batch sizes)."""
    return (items[i : i + size] for i in range(0, len(items), size))


def _param_value(value: Any) -> str:
    """A param as text: str() for scalars, sorted JSON for containers, cut to MLflow's limit."""
    from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH

    if isinstance(value, (Mapping, list, tuple)):
        text = json.dumps(value, sort_keys=True, default=str)
    else:
        text = str(value)
    return text[:MAX_PARAM_VAL_LENGTH]


def _tag_value(value: Any) -> str:
    """A tag as text, cut to MLflow's limit."""
    from mlflow.utils.validation import MAX_TAG_VAL_LENGTH

    return str(value)[:MAX_TAG_VAL_LENGTH]


class JobRun:
    """One MLflow run opened for the life of a job (or a sweep), as a context manager.

    On start it tags the run with this process's pid and host (so `mark_stale_runs` can close it if
    the process dies), with `mlflow.parentRunId` when a parent is given, and logs `params` (the
    chosen knobs only, never the whole flattened config). It ends FINISHED, FAILED on an exception,
    KILLED on KeyboardInterrupt or other BaseException; the exception always propagates.
    """

    def __init__(
        self,
        uri: str,
        experiment: str,
        run_name: str,
        params: Mapping[str, Any] | None = None,
        tags: Mapping[str, Any] | None = None,
        parent_run_id: str | None = None,
    ) -> None:
        """Describe the run; nothing is sent to MLflow before `start` (or `with`)."""
        self.uri = uri
        self.experiment = experiment
        self.run_name = run_name
        self.params = dict(params or {})
        self.tags = dict(tags or {})
        self.parent_run_id = parent_run_id
        self.nonfinite_metrics: Counter[str] = Counter()
        self.experiment_id: str | None = None
        self._run: Run | None = None

    def start(self) -> JobRun:
        """Create the run (closing this host's dead runs of the experiment first) and log params."""
        if self._run is not None:
            raise RuntimeError(f"run {self.run_name!r} already started")
        client = _client(self.uri)
        experiment_id = self.experiment_id = get_or_create_experiment(self.experiment, self.uri)
        mark_stale_runs(self.uri, experiment_id)
        tags = {key: _tag_value(value) for key, value in self.tags.items()}
        tags.update({TAG_PID: str(os.getpid()), TAG_HOST: socket.gethostname()})
        if self.parent_run_id:
            tags[TAG_PARENT] = self.parent_run_id
        self._run = call_with_retry(client.create_run, experiment_id, tags=tags, run_name=self.run_name)
        try:
            self._log_params()
        except BaseException:
            self.end("FAILED")
            raise
        return self

    def _log_params(self) -> None:
        """Send the params in batches."""
        from mlflow.entities import Param

        params = [Param(str(key), _param_value(value)) for key, value in self.params.items()]
        for chunk in _chunks(params, _BATCH):
            call_with_retry(_client(self.uri).log_batch, self.run_id, params=chunk)

    def end(self, status: str = "FINISHED") -> None:
        """Terminate the run with an MLflow status (FINISHED, FAILED, KILLED)."""
        call_with_retry(_client(self.uri).set_terminated, self.run_id, status)

    def __enter__(self) -> JobRun:
        """Start the run."""
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """End FINISHED, FAILED or KILLED; a failure to record the end never hides the job's error."""
        if exc_type is None:
            self.end("FINISHED")
            return
        status = "FAILED" if issubclass(exc_type, Exception) else "KILLED"
        try:
            self.end(status)
            self.set_tags({TAG_ERROR: f"{exc_type.__name__}: {exc}"})
        except Exception:
            _log.exception("could not mark MLflow run %s as %s", self.run_id, status)

    @property
    def run_id(self) -> str:
        """The MLflow run id (after start)."""
        if self._run is None:
            raise RuntimeError(f"run {self.run_name!r} not started")
        return self._run.info.run_id

    @property
    def artifact_uri(self) -> str:
        """Where this run's artifacts are stored (after start)."""
        if self._run is None:
            raise RuntimeError(f"run {self.run_name!r} not started")
        return self._run.info.artifact_uri

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log finite metrics; non-finite ones are skipped, counted, warned and listed in a tag.

        A NaN in the store reads as a number in tables; listing it under TAG_NONFINITE instead makes
        the failure visible without breaking aggregates.
        """
        from mlflow.entities import Metric

        timestamp = int(time.time() * 1000)
        finite, nonfinite = [], []
        for name, value in metrics.items():
            number = float(value)
            if math.isfinite(number):
                finite.append(Metric(name, number, timestamp, step or 0))
            else:
                nonfinite.append(name)
        for chunk in _chunks(finite, 1000):
            call_with_retry(_client(self.uri).log_batch, self.run_id, metrics=chunk)
        if nonfinite:
            self.nonfinite_metrics.update(nonfinite)
            _log.warning("run %s: non-finite metrics not logged: %s", self.run_name, nonfinite)
            self.set_tags({TAG_NONFINITE: ",".join(sorted(self.nonfinite_metrics))})

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set tags (values stringified and cut to MLflow's limit)."""
        from mlflow.entities import RunTag

        entities = [RunTag(str(key), _tag_value(value)) for key, value in tags.items()]
        for chunk in _chunks(entities, _BATCH):
            call_with_retry(_client(self.uri).log_batch, self.run_id, tags=chunk)

    def log_artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """Copy a file, or a folder's contents, into the run's artifacts (under `artifact_path`)."""
        client = _client(self.uri)
        log = client.log_artifacts if Path(path).is_dir() else client.log_artifact
        log(self.run_id, str(path), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        """Store `text` as the artifact `artifact_file` (a relative path, e.g. 'tables/objects.csv')."""
        _client(self.uri).log_text(self.run_id, text, artifact_file)

    def log_table(self, data: dict[str, list], artifact_file: str) -> None:
        """Store columns as an MLflow table artifact (shown as a table in the run's artifacts)."""
        _client(self.uri).log_table(self.run_id, data, artifact_file)

    def log_dict(self, obj: dict[str, Any], artifact_file: str) -> None:
        """Store `obj` as a JSON (or YAML, by extension) artifact."""
        _client(self.uri).log_dict(self.run_id, obj, artifact_file)


def mark_stale_runs(uri: str, experiment_id: str) -> list[str]:
    """Set KILLED every RUNNING run of the experiment started on this host by a process now gone.

    A SIGKILLed job cannot end its run, which would otherwise stay RUNNING forever. Runs from
    other hosts are left alone (their pids mean nothing here). Returns the ids marked.
    """
    client = _client(uri)
    host = socket.gethostname()
    killed = []
    for run in _search_all(client, [experiment_id], "attributes.status = 'RUNNING'"):
        pid = run.data.tags.get(TAG_PID, "")
        if run.data.tags.get(TAG_HOST) == host and pid.isdigit() and not pid_alive(int(pid)):
            call_with_retry(client.set_terminated, run.info.run_id, "KILLED")
            killed.append(run.info.run_id)
    if killed:
        _log.warning("marked %d stale MLflow run(s) KILLED: %s", len(killed), killed)
    return killed


def runs_frame(runs: Iterable[Run]) -> pandas.DataFrame:
    """Runs as a table in mlflow.search_runs' layout: info columns, then metrics.*, params.*, tags.*."""
    import pandas as pd

    rows = []
    for run in runs:
        info = run.info
        row: dict[str, Any] = {
            "run_id": info.run_id,
            "experiment_id": info.experiment_id,
            "run_name": info.run_name,
            "status": info.status,
            "artifact_uri": info.artifact_uri,
            "start_time": info.start_time,
            "end_time": info.end_time,
        }
        row.update({f"metrics.{k}": v for k, v in run.data.metrics.items()})
        row.update({f"params.{k}": v for k, v in run.data.params.items()})
        row.update({f"tags.{k}": v for k, v in run.data.tags.items()})
        rows.append(row)
    extra = sorted({column for row in rows for column in row} - set(_RUN_COLUMNS))
    frame = pd.DataFrame(rows).reindex(columns=_RUN_COLUMNS + extra)
    for column in ("start_time", "end_time"):
        frame[column] = pd.to_datetime(frame[column], unit="ms", utc=True)
    return frame


def find_runs(uri: str, experiment_name: str, filter_string: str = "", finished_only: bool = True) -> pandas.DataFrame:
    """The runs of an experiment as a DataFrame (see runs_frame), for reports.

    `filter_string` uses MLflow's search syntax (e.g. "params.method = 'ours'"); with
    `finished_only` only FINISHED runs are kept. An unknown experiment gives an empty table.
    """
    client = _client(uri)
    experiment = call_with_retry(client.get_experiment_by_name, experiment_name)
    if experiment is None:
        return runs_frame([])
    clauses = [filter_string.strip(), "attributes.status = 'FINISHED'" if finished_only else ""]
    return runs_frame(_search_all(client, [experiment.experiment_id], " and ".join(c for c in clauses if c)))


def experiment_names(uri: str) -> list[str]:
    """The names of the store's experiments that hold at least one run, sorted (for messages
    that say what a report could read instead)."""
    client = _client(uri)
    experiments = call_with_retry(client.search_experiments)
    return sorted(e.name for e in experiments
                  if call_with_retry(client.search_runs, [e.experiment_id], max_results=1))


def find_child_runs(uri: str, parent_run_id: str) -> list[Run]:
    """The runs whose `mlflow.parentRunId` is `parent_run_id`, in the parent's experiment, oldest first."""
    client = _client(uri)
    parent = call_with_retry(client.get_run, parent_run_id)
    return _search_all(client, [parent.info.experiment_id], f"tags.`{TAG_PARENT}` = '{parent_run_id}'")


def write_parent_run(sweep_dir: str | os.PathLike[str], run_id: str, experiment: str, uri: str,
                     swept: list[str] | None = None) -> Path:
    """Record the sweep's parent run and its swept keys in `<sweep_dir>/PARENT_RUN_FILE` (atomically)."""
    record = {"run_id": run_id, "experiment": experiment, "uri": uri, "swept": list(swept or [])}
    return atomic_write_json(Path(sweep_dir) / PARENT_RUN_FILE, record)


def read_parent_run(sweep_dir: str | os.PathLike[str] | None) -> dict[str, str | None] | None:
    """The parent run of the sweep a job belongs to: {"run_id", "experiment", "uri", "swept"}, or None.

    Reads PARENT_RUN_FILE in the sweep dir; without it, falls back to $OBSGUIDE_PARENT_RUN_ID with
    experiment and uri None (the job then uses its own config's). Call it only in a multirun job:
    a single run may share a sweep dir left by an older multirun.
    """
    if sweep_dir is not None:
        path = Path(sweep_dir) / PARENT_RUN_FILE
        if path.is_file():
            record = json.loads(path.read_text(encoding="utf-8"))
            return {key: record.get(key) for key in ("run_id", "experiment", "uri", "swept")}
    run_id = os.environ.get(PARENT_RUN_ENV)
    return {"run_id": run_id, "experiment": None, "uri": None, "swept": None} if run_id else None
