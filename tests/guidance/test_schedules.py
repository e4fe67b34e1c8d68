"""Tests of the guidance-weight schedules."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stages.guidance.schedules import SCHEDULES, Cooldown, Posterior, make_schedule

TIMES = np.linspace(0.0, 1.0, 101)


def test_endpoint_values() -> None:
    assert make_schedule("constant")(0.0) == 1.0 and make_schedule("constant", value=2.5)(1.0) == 2.5
    assert make_schedule("posterior")(0.0) == 10.0 and make_schedule("posterior")(1.0) == 0.0
    assert make_schedule("posterior", max_value=3.0)(0.5) == 1.0
    assert make_schedule("posterior", max_value=3.0)(0.1) == 3.0
    assert make_schedule("linear_decay")(0.0) == 1.0 and make_schedule("linear_decay")(1.0) == 0.0
    assert make_schedule("cosine_decay")(0.0) == 1.0
    assert make_schedule("cosine_decay")(1.0) == pytest.approx(0.0)
    assert make_schedule("cosine_decay")(0.5) == pytest.approx(0.5)


@pytest.mark.parametrize("shape", ["linear", "cosine", "step"])
def test_cooldown_holds_then_decays_monotonically(shape: str) -> None:
    schedule = make_schedule("cooldown", start=0.6, end_value=0.2, shape=shape)
    values = np.array([schedule(t) for t in TIMES])
    assert np.all(values[TIMES <= 0.6] == 1.0)
    assert np.all(np.diff(values) <= 1e-12)
    assert values[-1] == pytest.approx(0.2)
    assert np.all((values >= 0.2 - 1e-12) & (values <= 1.0))


def test_cooldown_defaults_and_shapes() -> None:
    default = Cooldown()
    assert (default.start, default.end_value, default.shape) == (0.7, 0.0, "linear")
    assert default(0.85) == pytest.approx(0.5)
    assert make_schedule("cooldown", shape="cosine")(0.85) == pytest.approx(0.5)
    expected = 0.5 * (1 + math.cos(math.pi / 4))
    assert make_schedule("cooldown", shape="cosine")(0.775) == pytest.approx(expected)
    assert make_schedule("cooldown", shape="step")(0.7001) == 0.0
    assert make_schedule("cooldown", start=1.0)(1.0) == 1.0


def test_all_schedules_in_range() -> None:
    for name in SCHEDULES:
        schedule = make_schedule(name)
        values = [schedule(t) for t in TIMES]
        assert all(0.0 <= v <= 10.0 for v in values), name
    posterior = Posterior()
    assert all(posterior(t) <= posterior.max_value for t in TIMES)


def test_unknown_names_and_invalid_params_raise() -> None:
    valid = "constant, posterior, cooldown, linear_decay, cosine_decay"
    with pytest.raises(ValueError, match=f"'linear'.*{valid}"):
        make_schedule("linear")
    with pytest.raises(ValueError, match="unknown parameters.*accepted"):
        make_schedule("cooldown", begin=0.5)
    with pytest.raises(ValueError, match="start"):
        make_schedule("cooldown", start=1.5)
    with pytest.raises(ValueError, match="end_value"):
        make_schedule("cooldown", end_value=-0.1)
    with pytest.raises(ValueError, match="shape"):
        make_schedule("cooldown", shape="exp")
    with pytest.raises(ValueError, match="max_value"):
        make_schedule("posterior", max_value=-1.0)
    with pytest.raises(ValueError, match="t_min"):
        make_schedule("posterior", t_min=0.0)
    with pytest.raises(ValueError, match="value"):
        make_schedule("constant", value=-2.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        make_schedule("linear_decay")(500.0)
