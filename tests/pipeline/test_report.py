"""Report tables from a frame of runs: row structure, missing rows, output names, captions, seeds."""
from __future__ import annotations

import csv
import io

import pandas as pd
import pytest
from omegaconf import OmegaConf

from pipeline.config import CONF_DIR
from pipeline.report import (ablations, caption, levels, rows_table, seeds_sentence, sweep_table, table_experiment,
                             to_csv, write_all)
from tests.conftest import compose_config


def _frame(rows: list[str]) -> pd.DataFrame:
    return pd.DataFrame({"params.ablation_row": rows, "metrics.cd": [10.0 + i for i in range(len(rows))],
                         "metrics.sd": [20.0] * len(rows), "metrics.iou": [0.5] * len(rows),
                         "metrics.stlpips_alex": [0.2] * len(rows), "params.score.num_points": ["3000"] * len(rows)})


def test_table2_keeps_the_paper_rows_and_says_missing(tmp_path):
    cfg = compose_config(name="report")
    table = rows_table(_frame(["1_baseline", "2_lambda_g4"]), "metrics.stlpips_alex", cfg.tables.table2)
    table["caption"] = caption(cfg.caption, _frame(["1_baseline"]), "stlpips_alex")
    assert [r["found"] for r in table["rows"]] == [True, True, False, False, False]
    md = write_all("table2", table, "stlpips_alex", tmp_path, stem="table2_margin1")
    assert "missing" in md and "| 10 | 20 |" in md
    assert "3000 surface samples" in md and "unrecorded novel views" in md
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"table2_margin1.{e}" for e in ("csv", "md", "png", "tex")]


def test_levels_come_from_the_observability_group_in_order_of_views():
    assert levels() == ["low", "medium", "high"]


def test_table1_leaves_the_single_view_prior_out_at_several_views_and_says_missing():
    from pipeline.report import table1

    cfg = compose_config(name="report")
    frame = pd.DataFrame({"params.method.name": ["prior", "prior", "ours"],
                          "params.observability.name": ["low", "high", "high"],
                          "metrics.cd": [21.0, 21.0, 4.0], "metrics.sd": [50.0, 50.0, 27.0],
                          "metrics.iou": [0.6, 0.6, 0.85], "metrics.stlpips_alex": [0.17, 0.17, 0.15]})
    rows = {r["label"]: r["cells"] for r in table1(frame, "metrics.stlpips_alex", cfg.tables.table1)["rows"]}
    prior, ours = rows["Prior (SAM 3D role)"], rows["Ours"]
    assert prior["low.cd"].fmt() == "21" and prior["high.cd"].fmt() == "—" and prior["medium.sd"].fmt() == "—"
    assert ours["high.cd"].fmt() == "4" and ours["low.cd"].fmt() == "missing"


def _seeded_frame() -> pd.DataFrame:
    """Newest run first: three seeds of row 1 (and an older rerun of its seed 0), one of row 2."""
    return pd.DataFrame({"params.ablation_row": ["1_baseline"] * 4 + ["2_lambda_g4"],
                         "params.seed": ["0", "1", "2", "0", "0"], "metrics.cd": [10.0, 12.0, 14.0, 99.0, 5.0],
                         "metrics.sd": [20.0] * 5, "metrics.iou": [0.5] * 5, "metrics.stlpips_alex": [0.2] * 5})


def test_a_row_of_several_seeds_shows_the_mean_and_spread_of_their_newest_runs(tmp_path):
    cfg = compose_config(name="report")
    frame = _seeded_frame()
    table = rows_table(frame, "metrics.stlpips_alex", cfg.tables.table2)
    table["caption"] = seeds_sentence(table, frame)
    baseline, stronger = table["rows"][0]["cells"]["cd"], table["rows"][1]["cells"]["cd"]
    assert (baseline.value, baseline.spread, baseline.seeds) == (12.0, 2.0, 3)
    assert baseline.fmt() == "12 ± 2" and stronger.fmt() == "5" and table["rows"][0]["cells"]["sd"].fmt() == "20 ± 0"
    md = write_all("table2", table, "stlpips_alex", tmp_path)
    assert "| 12 ± 2 |" in md and "each row's benchmark seeds" in md and "seed = 0, 1, 2" in md
    assert "12 $\\pm$ 2" in (tmp_path / "table2.tex").read_text()
    rows = list(csv.DictReader(io.StringIO((tmp_path / "table2.csv").read_text())))
    assert (rows[0]["cd"], rows[0]["cd_std"], rows[0]["seeds"]) == ("12.0", "2.0", "3")
    assert (rows[1]["cd"], rows[1]["cd_std"], rows[1]["seeds"]) == ("5.0", "", "1")


def test_one_seed_per_row_keeps_plain_values_and_no_spread_columns():
    cfg = compose_config(name="report")
    frame = _seeded_frame().iloc[[0, 4]]
    table = rows_table(frame, "metrics.stlpips_alex", cfg.tables.table2)
    assert table["rows"][0]["cells"]["cd"].fmt() == "10" and seeds_sentence(table, frame) == ""
    assert to_csv(table).splitlines()[0] == "row,cd,sd,perceptual,iou"


def test_a_sweep_table_groups_seeds_instead_of_making_rows_of_them():
    frame = pd.DataFrame({"params.guidance.lambda_g": ["64", "64", "512", "512"], "params.seed": ["0", "1", "0", "1"],
                          "metrics.cd": [4.0, 6.0, 3.0, 3.0], "metrics.sd": [1.0] * 4, "metrics.iou": [0.8] * 4,
                          "metrics.stlpips_alex": [0.1] * 4})
    table = sweep_table(frame, "metrics.stlpips_alex")
    assert [r["label"] for r in table["rows"]] == ["guidance.lambda_g=64", "guidance.lambda_g=512"]
    assert [r["cells"]["cd"].fmt() for r in table["rows"]] == ["5 ± 1.4", "3 ± 0"]
    assert table["knobs"] == ["guidance.lambda_g"]
    only_seeds = sweep_table(frame[frame["params.guidance.lambda_g"] == "64"], "metrics.stlpips_alex")
    assert [r["label"] for r in only_seeds["rows"]] == ["seeds 0, 1"] and only_seeds["knobs"] == []


def test_every_job_logs_the_seed_the_report_groups_by():
    from pipeline.__main__ import knob_params
    from pipeline.report import SEED

    params = knob_params(compose_config(["seed=3"]), {})
    assert params[SEED.removeprefix("params.")] == 3


def test_the_caption_says_when_shapes_are_ensembles():
    from pipeline.report import ENSEMBLE, ensemble_sentence

    assert ensemble_sentence([{"params.seed": "0"}]) == "", "runs before ensembles were single samples"
    assert ensemble_sentence([{ENSEMBLE: "1"}, {ENSEMBLE: "1"}]) == ""
    assert "ensemble of 4 samples" in ensemble_sentence([{ENSEMBLE: "4"}, {ENSEMBLE: "4"}])
    mixed = ensemble_sentence([{ENSEMBLE: "4"}, {ENSEMBLE: float("nan")}])
    assert "mix ensemble sizes (1, 4" in mixed and "not comparable" in mixed


def test_the_caption_reads_the_runs_the_table_shows():
    import pandas as pd
    from omegaconf import OmegaConf

    from pipeline.report import ENSEMBLE, ensemble_sentence, rows_table

    newest_first = pd.DataFrame({"params.ablation_row": ["r1", "r1"], ENSEMBLE: ["4", None], "params.seed": ["0", "0"],
                                 "metrics.cd": [2.0, 3.0], "metrics.sd": [1.0, 1.0], "metrics.iou": [0.9, 0.8],
                                 "metrics.stlpips_alex": [0.1, 0.1]})
    spec = OmegaConf.create({"rows": [{"id": "r1", "md": "row", "tex": "row"}]})
    table = rows_table(newest_first, "metrics.stlpips_alex", spec)
    assert table["rows"][0]["cells"]["cd"].value == 2.0
    assert "ensemble of 4 samples" in ensemble_sentence(table["runs"]), "the older single-sample run is not shown"


def test_a_table_reads_the_experiment_its_ablation_writes_to():
    for name in ablations():
        written = OmegaConf.load(CONF_DIR / "ablation" / f"{name}.yaml").tracking.experiment
        assert table_experiment(compose_config([f"table={name}"], name="report")) == written
    assert table_experiment(compose_config(["table=steps"], name="report")) == "ablation_steps"
    assert table_experiment(compose_config(["table=table2", "experiment=mine"], name="report")) == "mine"
    assert table_experiment(compose_config(["table=seeds", "experiment=obsguide"], name="report")) == "obsguide"


def test_an_experiment_named_without_a_table_gets_its_own_sweep_table():
    """`python -m pipeline.report experiment=obsguide` built Table 2's rows from an own sweep's
    runs (every cell missing); the table is now the experiment's, grouped by what it varies."""
    from pipeline.report import table_name

    own = compose_config(["experiment=obsguide"], name="report")
    assert table_name(own) == "obsguide" and own.tables.get(table_name(own)) is None
    assert table_name(compose_config([], name="report")) == "table2"
    assert table_experiment(compose_config([], name="report")) == "table2"
    assert table_name(compose_config(["table=table1", "experiment=mine"], name="report")) == "table1"


def test_an_unknown_table_is_refused_listing_the_ablations():
    with pytest.raises(ValueError, match=r"unknown table 'nope': choose one of cooldown, .*table2_subvoxel.*experiment=<name>"):
        table_experiment(compose_config(["table=nope"], name="report"))


def test_the_subvoxel_table2_has_table2s_rows():
    cfg = compose_config(name="report")
    assert [r.id for r in cfg.tables.table2_subvoxel.rows] == [r.id for r in cfg.tables.table2.rows]


def test_a_missing_store_is_refused_and_nothing_is_created(tmp_path):
    import os
    import subprocess
    import sys

    from pipeline.config import REPO_ROOT

    missing = tmp_path / "typo"
    for override in (f"paths.outputs={missing}", f"tracking.uri=sqlite:///{missing / 'x.db'}"):
        run = subprocess.run([sys.executable, "-m", "pipeline.report", "table=steps", override], cwd=REPO_ROOT,
                             env=dict(os.environ), capture_output=True, text=True, timeout=120)
        assert run.returncode == 2 and run.stderr.startswith("error: no MLflow store at"), run.stderr
        assert not missing.exists()
