"""Report tables from a frame of runs: row structure, missing rows, output names."""
from __future__ import annotations

import pandas as pd

from pipeline.report import table2, write_all


def _frame(rows: list[str]) -> pd.DataFrame:
    return pd.DataFrame({"params.ablation_row": rows, "metrics.cd": [10.0 + i for i in range(len(rows))],
                         "metrics.sd": [20.0] * len(rows), "metrics.iou": [0.5] * len(rows),
                         "metrics.stlpips_alex": [0.2] * len(rows)})


def test_table2_keeps_the_paper_rows_and_says_missing(tmp_path):
    table = table2(_frame(["1_baseline", "2_lambda_g4"]), "metrics.stlpips_alex")
    assert [r["found"] for r in table["rows"]] == [True, True, False, False, False]
    md = write_all("table2", table, "stlpips_alex", tmp_path, stem="table2_margin1")
    assert "missing" in md and "| 10 | 20 |" in md
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"table2_margin1.{e}" for e in ("csv", "md", "png", "tex")]
