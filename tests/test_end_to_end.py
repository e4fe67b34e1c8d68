"""End-to-end smoke runs of the real pipeline (subprocess, debug config, shipped weights)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.report import no_runs_message
from tests.conftest import REPO, mlflow_api, run_pipeline, tracked_runs as _runs


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("e2e")


def test_single_run_prints_summary_and_tracks(store):
    proc = run_pipeline(["debug=default"], store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "CD x1e3" in proc.stdout and "prior (same objects" in proc.stdout and "MLflow run" in proc.stdout
    assert "computed in: " in proc.stdout and "align_score" in proc.stdout.split("computed in: ")[1].splitlines()[0]
    runs = _runs(store, "obsguide")
    assert len(runs) == 1 and runs.iloc[0]["status"] == "FINISHED"
    row = runs.iloc[0]
    assert row["params.method.name"] == "ours" and row["params.sampler.steps"] == "4"
    assert row["metrics.cd"] > 0 and row["metrics.prior_cd"] > 0
    assert row["metrics.peak_memory_mib"] > 200 and "peak memory: " in proc.stdout, "torch alone is resident above 200 MiB"
    assert row["tags.stage_key.sample"] and row["tags.stage_key.sample_prior"]
    artifacts = Path(row["artifact_uri"].replace("file://", ""))
    assert (artifacts / "per_object.csv").is_file() and (artifacts / "config.yaml").is_file()
    assert len((artifacts / "per_object.csv").read_text().strip().splitlines()) == 3
    assert (artifacts / "figures" / "align_score" / "novel_views.png").is_file()
    assert (artifacts / "figures" / "align_score_prior" / "novel_views.png").is_file()
    assert (artifacts / "figures" / "render_observations" / "contact_sheet.png").is_file()
    assert "figures logged: figures/" in proc.stdout


def test_rerun_recomputes_nothing_and_prior_is_free(store):
    drawn = sorted((store / "cache" / "_figures").iterdir())
    proc = run_pipeline(["debug=default"], store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = _runs(store, "obsguide").sort_values("start_time")
    last = runs.iloc[-1]
    computed = [c for c in runs.columns if c.startswith("metrics.computed.")]
    assert computed and all(last[c] == 0 for c in computed) and "computed in: " not in proc.stdout
    first = runs.iloc[0]
    assert first["metrics.seconds.sample"] > 0 and first["metrics.seconds.align_score"] > 0, "a run logs where its time went"
    assert all(last[c.replace(".computed.", ".seconds.")] == 0 for c in computed)
    assert sorted((store / "cache" / "_figures").iterdir()) == drawn and drawn and "figures logged: figures/" in proc.stdout, "a cached run logs the pages drawn before"
    where = next(line for line in proc.stdout.splitlines() if line.startswith("shapes: "))
    pattern = Path(where.split()[1])
    assert pattern.name == "pred.ply" and len(list(pattern.parent.parent.glob("*/pred.ply"))) == 2, "where the shapes are"
    proc = run_pipeline(["debug=default", "method=prior"], store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    prior = _runs(store, "obsguide").sort_values("start_time").iloc[-1]
    logged = [c for c in computed if prior[c] == prior[c]]
    assert "metrics.computed.sample_prior" in logged and all(prior[c] == 0 for c in logged)
    assert prior["metrics.computed.observations"] != prior["metrics.computed.observations"], "prior scores no rays"


def test_a_run_logs_its_shapes_on_request(store):
    """With tracking.log_meshes=true each branch's decoded shapes are logged to the run
    (meshes/<node>/<object>.ply), a cached run's too."""
    proc = run_pipeline(["debug=default", "tracking.log_meshes=true"], store)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "meshes logged: meshes/decode_prior/, meshes/decode/ (" in proc.stdout
    artifacts = Path(_runs(store, "obsguide").sort_values("start_time").iloc[-1]["artifact_uri"].replace("file://", ""))
    import trimesh
    for node in ("decode", "decode_prior"):
        shapes = sorted((artifacts / "meshes" / node).iterdir())
        assert [p.name for p in shapes] == ["00_alarm_clock.ply", "01_backpack.ply"]
        assert all(len(trimesh.load(p, force="mesh").faces) > 100 for p in shapes)
    assert not (artifacts / "meshes" / "to_file_frame.json").exists(), "generated objects have no file frame"


def test_bad_override_fails_before_work(store, tmp_path):
    proc = run_pipeline(["debug=default", "sampler.steps=-2"], tmp_path)
    assert proc.returncode != 0 and "sampler.steps" in proc.stderr
    assert not (tmp_path / "cache").exists()


def test_table2_sweep_and_report(table2_store):
    store = table2_store
    runs = _runs(store, "table2")
    parents = runs[runs["tags.obsguide.kind"] == "sweep"]
    children = runs[runs["tags.obsguide.kind"] == "job"]
    assert len(parents) == 1 and len(children) == 5
    assert set(children["tags.mlflow.parentRunId"]) == {parents.iloc[0]["run_id"]}
    assert sorted(children["params.ablation_row"]) == ["1_baseline", "2_lambda_g4", "3_lambda_f2", "4_steps200", "5_cooldown"]
    logged = children.dropna(axis=1, how="all").columns
    assert "metrics.cd" in logged and not any(c.startswith("metrics.prior_") or c.endswith("_prior") for c in logged), \
        "Table 2's rows compute no prior branch"
    # at 4 steps the cooldown (from t = 0.7) weighs every step as row 4 does: row 5 takes row 4's loop
    assert "ours: 1 objects resume at step 4 of 4" in (store / "sweep.log").read_text()
    rows = children.set_index("params.ablation_row")
    assert rows.loc["5_cooldown", "metrics.cd"] == rows.loc["4_steps200", "metrics.cd"]
    report = run_pipeline(["table=table2"], store, module="pipeline.report")
    assert report.returncode == 0, report.stderr[-3000:]
    md = (store / "tables" / "table2.md").read_text()
    for label in ("Baseline", "λg = 4", "λf = 2", "200", "cooldown"):
        assert label in md
    assert "missing" not in md
    assert (store / "tables" / "table2.tex").read_text().count("\\\\") >= 6
    assert (store / "tables" / "table2.png").is_file()
    assert no_runs_message(f"sqlite:///{store}/mlflow.db", "table1", "table1").endswith(
        "run python -m pipeline +ablation=table1 -m first (experiments with runs there: table2)")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_interrupted_sweep_resumes_without_recomputing_finished_entries(tmp_path, sig):
    """Kill a 2-job multirun once the first job's samples exist, run the same command again:
    it finishes, reuses every complete entry, and no run is left RUNNING. A SIGKILLed writer
    cannot clean up its temp folder; it is never read as an entry (and is swept after an hour)."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"} | {"PYOPENGL_PLATFORM": "egl"}
    sweep = ["debug=default", "sampler.steps=30", "guidance.lambda_g=1,2", "-m"]
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", f"paths.outputs={tmp_path}", *sweep], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sampled = tmp_path / "cache" / "sample"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(sampled.glob("*/*/manifest.json"))) < 2 and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(sig)
    assert proc.wait(timeout=120) != 0
    complete = {p.parent for p in tmp_path.glob("cache/*/*/*/manifest.json")}
    before = set(_runs(tmp_path, "obsguide")["run_id"])
    done = run_pipeline(sweep, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = _runs(tmp_path, "obsguide")
    resumed = runs[~runs["run_id"].isin(before) & (runs["tags.obsguide.kind"] == "job")]
    assert sorted(resumed["params.guidance.lambda_g"].astype(float)) == [1.0, 2.0]
    assert (resumed["status"] == "FINISHED").all()
    assert (resumed["metrics.computed.render_observations"] == 0).all()
    sampled_before = sum(1 for p in complete if p.parent.parent.name == "sample")
    assert (resumed["metrics.computed.sample"] + resumed["metrics.computed.sample_prior"]).sum() == 6 - sampled_before
    assert set(runs["status"]) <= {"FINISHED", "KILLED"}
    assert all((p / "manifest.json").is_file() for p in complete)
    entries = [p for p in tmp_path.glob("cache/*/*/*") if p.is_dir() and not p.name.startswith(".")]
    assert entries and all((p / "manifest.json").is_file() for p in entries)
    if sig == signal.SIGINT:
        assert not list(tmp_path.glob("cache/*/*/.tmp-*"))


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_launchers_run_a_two_job_sweep_into_one_parent_run(tmp_path, launcher):
    """The launchers the README names: two jobs under one parent, named by their swept value,
    sharing the prior's entries, and the parent's comparison of them."""
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else []
    proc = run_pipeline(["debug=default", "dataset.num_objects=1", "sampler.steps=2", "guidance.final_steps=2",
                         "guidance.lambda_g=64,2048", f"hydra/launcher={launcher}", *extra, "-m"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = _runs(tmp_path, "obsguide")
    parents, children = runs[runs["tags.obsguide.kind"] == "sweep"], runs[runs["tags.obsguide.kind"] == "job"]
    assert len(parents) == 1 and (children["status"] == "FINISHED").sum() == 2
    assert set(children["tags.mlflow.parentRunId"]) == {parents.iloc[0]["run_id"]}
    assert sorted(children["tags.mlflow.runName"]) == ["lambda_g=2048", "lambda_g=64"]
    assert parents.iloc[0]["tags.mlflow.runName"] == "guidance.lambda_g"
    assert len(list((tmp_path / "cache" / "sample").glob("*/*/manifest.json"))) == 1 + 2
    comparison = Path(parents.iloc[0]["artifact_uri"].replace("file://", "")) / "comparison"
    assert {"comparison.csv", "comparison.md", "comparison_cd.png", "comparison_table.json"} <= {
        p.name for p in comparison.iterdir()}


def test_mlflow_server_serves_parent_and_child_runs(mlflow_server):
    """`mlflow server` on loopback over the Table 2 sweep's store: its REST API lists one parent
    and its five children."""
    exp = mlflow_api(mlflow_server, "experiments/get-by-name?experiment_name=table2")["experiment"]
    runs = mlflow_api(mlflow_server, "runs/search", {"experiment_ids": [exp["experiment_id"]], "max_results": 100})["runs"]
    tags = [{t["key"]: t["value"] for t in r["data"].get("tags", [])} for r in runs]
    parents = [r["info"]["run_id"] for r, tg in zip(runs, tags) if tg.get("obsguide.kind") == "sweep"]
    children = [tg for tg in tags if tg.get("obsguide.kind") == "job"]
    assert len(parents) == 1 and len(children) == 5
    assert all(tg["mlflow.parentRunId"] == parents[0] for tg in children)


def test_bench_writes_every_measured_key(tmp_path):
    import json

    result = run_pipeline(["debug=default", "bench.batches=[1,2]", "bench.repeats=1", "bench.objects=2",
                           "bench.method_steps=2", "bench.table2.enabled=true",
                           'bench.table2.overrides=["debug=default","dataset.num_objects=1","table2.short_steps=2",'
                           '"table2.long_steps=2"]', "bench.default_run.enabled=true",
                           'bench.default_run.overrides=["debug=default","dataset.num_objects=1"]'],
                          tmp_path, module="pipeline.bench")
    assert result.returncode == 0, result.stderr[-3000:]
    bench = json.loads((tmp_path / "bench" / "bench.json").read_text())
    for batch in ("1", "2"):
        step = bench["step"][batch]
        assert step["ratio"] == pytest.approx(step["guided_s"] / step["unguided_s"])
        assert step["overhead_vs_floor"] == pytest.approx(step["guided_s"] / step["floor_s"])
        assert step["guided_gflop"] > 0 and step["guided_gflop_per_s"] > 0
        assert sum(step["guided_op_shares"].values()) == pytest.approx(1.0) and step["guided_op_shares"]["matmul_conv"] > 0
    assert bench["step"]["2"]["guided_gflop"] == pytest.approx(2 * bench["step"]["1"]["guided_gflop"], rel=0.05)
    assert 0 < bench["energy_share"] < 1 and bench["rays"]["build_s"] > 0 and bench["score"]["per_object_s"] > 0
    largest = bench["step"]["2"]
    assert bench["energy_share"] == pytest.approx(largest["energy_s"] / largest["guided_s"])
    assert bench["energy_share_one_pass"] == pytest.approx(largest["energy_one_pass_s"] / largest["guided_s"])
    assert f"in chunks of {bench['energy_chunk']} objects" in (tmp_path / "bench" / "bench.md").read_text()
    assert bench["score"]["perceptual_floor_s"] == pytest.approx(
        bench["score"]["perceptual_gflop"] / bench["batching_bound"]["matmul_peak_gflop_per_s"])
    assert bench["score"]["perceptual_gflop"] > 0 and "GFLOP, at least" in (tmp_path / "bench" / "bench.md").read_text()
    assert bench["score"]["kept_reference_per_object_s"] > bench["score"]["kept_reference_perceptual_s"] > 0
    assert "with the GT's perceptual features kept" in (tmp_path / "bench" / "bench.md").read_text()
    assert 0 < bench["batching_bound"]["best_possible_gain"] and bench["batching_bound"]["matmul_peak_gflop_per_s"] > 0
    rates = bench["matmul_gflop_per_s"]
    assert rates["blas"] > 0
    assert bench["batching_bound"]["matmul_peak_gflop_per_s"] == max(r for r in rates.values() if r)
    assert "2048^2 fp32 matmul: torch's BLAS" in (tmp_path / "bench" / "bench.md").read_text()
    assert set(bench["methods"]) == {"prior", "spacecontrol", "mv", "tto", "ours", "ours_mv"}
    assert bench["peak_rss_mb"] > 0 and "guided GFLOP/s" in (tmp_path / "bench" / "bench.md").read_text()
    assert bench["cpu"]["model"] and "CPU: " in (tmp_path / "bench" / "bench.md").read_text()
    assert bench["table2"]["cold_s"] > bench["table2"]["cached_s"] > 0, "the cached sweep reuses the cold one's entries"
    stages = bench["table2"]["cold_stages_s"]
    assert stages["sample"] > 0 and stages["align_score"] > 0 and sum(stages.values()) < bench["table2"]["cold_s"]
    default = bench["default_run"]
    assert default["cold_s"] > 0 and 300 < default["peak_rss_mb"] < 100_000, "torch alone is resident above 300 MiB"
    assert f"default run from an empty store (renders included): {default['cold_s']:.0f} s, peak RSS of its process" in (
        tmp_path / "bench" / "bench.md").read_text()
    from stages.backbones.base import bf16_supported

    if bf16_supported("cpu"):
        bf = bench["bfloat16"]
        assert bf["guided_s"] > 0 and bf["speedup_guided"] == pytest.approx(bench["step"]["2"]["guided_s"] / bf["guided_s"])
    else:
        assert bench["bfloat16"] is None and "bfloat16 autocast: not measured" in (tmp_path / "bench" / "bench.md").read_text()
