"""Determinism on CPU: the same config and seed give identical metrics from empty caches."""
from __future__ import annotations

import pytest

from pipeline.experiment import Experiment
from tests.conftest import compose_config

ICP_DIAGNOSTICS = ("icp_rmse", "icp_fitness")
"""open3d reduces ICP residuals over threads, so these two diagnostics can differ in the last
bits; every reported metric must match exactly."""


def _metrics(outputs) -> list[dict]:
    cfg = compose_config(["debug=default", f"paths.outputs={outputs}", "tracking.enabled=false"])
    outcome = Experiment(cfg, progress=False).run()
    return [{k: v for k, v in row.items() if not k.startswith("time_")} for row in outcome.rows + outcome.prior_rows]


def test_same_config_and_seed_give_identical_metrics_twice(tmp_path):
    first, second = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert first and all(row["cd"] > 0 for row in first)
    for a, b in zip(first, second, strict=True):
        assert {k: v for k, v in a.items() if k not in ICP_DIAGNOSTICS} == \
               {k: v for k, v in b.items() if k not in ICP_DIAGNOSTICS}
        assert [a[k] for k in ICP_DIAGNOSTICS] == pytest.approx([b[k] for k in ICP_DIAGNOSTICS], rel=1e-12)
