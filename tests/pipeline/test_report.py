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
