"""Report tables from a frame of runs: row structure, missing rows, output names, captions."""
from __future__ import annotations

import pandas as pd

from pipeline.report import caption, levels, rows_table, write_all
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
