"""Sweep naming and the parent's comparison, from Hydra's own override syntax."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
from omegaconf import OmegaConf

from pipeline.sweeps import (comparison_plot, comparison_rows, job_name, param_key, rows_markdown, seed_means, swept_keys,
                             sweep_description, sweep_jobs, sweep_name)


def _launch(task: list[str], params: dict | None = None, sweep_name: str | None = None):
    return OmegaConf.create({"hydra": {"overrides": {"task": task}, "sweeper": {"params": params or {}}},
                             "tracking": {"sweep_name": sweep_name}})


def test_swept_keys_come_from_sweep_overrides_and_sweeper_params_but_never_paths_or_debug():
    cfg = _launch(["debug=default", "paths.outputs=/x", "guidance.lambda_g=64,2048", "guidance.through_network=true,false",
                   "tracking.uri=sqlite:////y.db", "seed=1"], {"+table2_row": "a,b"})
    assert swept_keys(cfg) == ["guidance.lambda_g", "guidance.through_network", "+table2_row"]
    assert sweep_name(cfg) == "guidance.lambda_g x guidance.through_network x +table2_row"
    assert sweep_name(_launch(["x=1,2"], sweep_name="table2")) == "table2"
    text = sweep_description(cfg)
    assert "| `guidance.lambda_g` | 64,2048 |" in text and "paths.outputs=/x" in text and "`paths.outputs`" not in text


def test_sweep_jobs_are_the_grid_the_basic_sweeper_launches():
    cfg = _launch(["debug=default", "guidance.lambda_g=64,2048", "seed=0,1"], {"+table2_row": "a,b"})
    jobs = sweep_jobs(cfg)
    assert len(jobs) == 8 and jobs[0] == ["+table2_row=a", "debug=default", "guidance.lambda_g=64", "seed=0"]
    assert jobs[-1] == ["+table2_row=b", "debug=default", "guidance.lambda_g=2048", "seed=1"]
    assert sweep_jobs(_launch(["seed=3"])) == [["seed=3"]]


def test_a_sweep_with_one_bad_job_is_refused_before_any_job_runs(tmp_path):
    import os
    import subprocess
    import sys

    from pipeline.config import REPO_ROOT

    command = [sys.executable, "-m", "pipeline", "debug=default", "guidance.lambda_g=1,-1",
               f"paths.outputs={tmp_path / 'out'}", "-m"]
    run = subprocess.run(command, cwd=REPO_ROOT, env=dict(os.environ, PYOPENGL_PLATFORM="egl"), capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 2, run.stderr
    assert "error: sweep job `debug=default guidance.lambda_g=-1" in run.stderr and "guidance.lambda_g=-1: must be >= 0" in run.stderr
    assert not (tmp_path / "out").exists()  # not even the first job's renders, nor an MLflow store


def test_children_are_named_by_their_swept_values_only():
    task = ["debug=default", "paths.outputs=/some/folder", "tracking.uri=sqlite:////y.db", "guidance.lambda_g=64",
            "guidance.through_network=false", "+table2_row=1_baseline"]
    keys = ["guidance.lambda_g", "guidance.through_network"]
    assert job_name(task, keys) == "lambda_g=64, through_network=false"
    assert job_name(task, ["+table2_row"]) == "table2_row=1_baseline"
    assert job_name(["a.lr=1", "b.lr=2"], ["a.lr", "b.lr"]) == "a.lr=1, b.lr=2"
    assert job_name(task, None) == "guidance.lambda_g=64, guidance.through_network=false, +table2_row=1_baseline"
    assert job_name(["debug=default", "paths.outputs=/x"], None) == "default"
    assert param_key("+table2_row") == "sweep.table2_row"


def _child(name: str, lam: str, cd: float):
    return SimpleNamespace(info=SimpleNamespace(run_name=name, status="FINISHED"),
                           data=SimpleNamespace(params={param_key("guidance.lambda_g"): lam}, metrics={"cd": cd, "iou": 0.5}))


def test_the_comparison_has_a_row_per_child_the_best_cd_in_bold_and_a_plot(tmp_path):
    children = [_child("lambda_g=64", "64", 9.0), _child("lambda_g=2048", "2048", 4.5)]
    rows = comparison_rows(children, ["guidance.lambda_g"])
    assert [r["guidance.lambda_g"] for r in rows] == ["64", "2048"] and rows[1]["cd"] == 4.5
    md = rows_markdown(rows, "t")
    assert "**4.5**" in md and md.count("\n| lambda_g=") == 2
    assert comparison_plot(rows, ["guidance.lambda_g"], tmp_path / "cd.png").is_file()


def _seeded(lam: str, seed: str, cd: float, status: str = "FINISHED"):
    return SimpleNamespace(info=SimpleNamespace(run_name=f"lambda_g={lam}, seed={seed}", status=status),
                           data=SimpleNamespace(params={param_key("guidance.lambda_g"): lam, param_key("seed"): seed},
                                                metrics={"cd": cd}))


def test_a_sweep_over_seeds_is_compared_by_setting_mean_and_spread_over_its_seeds(tmp_path):
    """Benchmark seeds are noise, not settings: the per-run table bolds the luckiest seed, so a
    seed sweep also gets one row per setting, the mean over its finished seeds and their spread."""
    keys = ["guidance.lambda_g", "seed"]
    children = [_seeded("64", "0", 9.0), _seeded("64", "1", 5.0), _seeded("2048", "0", 6.0), _seeded("2048", "1", 7.0),
                _seeded("2048", "2", 1.0, status="FAILED")]
    means = seed_means(comparison_rows(children, keys), keys)
    assert [(m["setting"], m["seeds"], m["cd"]) for m in means] == [("guidance.lambda_g=64", 2, 7.0),
                                                                  ("guidance.lambda_g=2048", 2, 6.5)]
    assert means[0]["cd_std"] == pytest.approx(2 ** 1.5) and means[1]["cd_std"] == pytest.approx(0.5 ** 0.5)
    md = rows_markdown(means, "t")
    assert "| **6.5 ± 0.71** |" in md and "| 7 ± 2.8 |" in md and "cd_std" not in md
    assert md.splitlines()[2] == "| setting | guidance.lambda_g | seeds | cd |", "the seed is no column of a setting's row"
    assert comparison_plot(means, ["guidance.lambda_g"], tmp_path / "cd.png").is_file()
    assert seed_means(comparison_rows([_seeded("64", "0", 9.0)], keys), keys)[0].get("cd_std") is None
