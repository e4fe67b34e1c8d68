"""Tests of the guidance-weight schedules."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hydra.utils import instantiate

from stages.guidance.schedules import Constant, Cooldown, CosineDecay, LinearDecay, Posterior
from tests.conftest import compose_config

TIMES = np.linspace(0.0, 1.0, 101)


def test_endpoint_values() -> None:
    assert Constant()(0.0) == 1.0 and Constant(2.5)(1.0) == 2.5
    assert Posterior()(0.0) == 10.0 and Posterior()(1.0) == 0.0
    assert Posterior(max_value=3.0)(0.5) == 1.0
    assert Posterior(max_value=3.0)(0.1) == 3.0
    assert LinearDecay()(0.0) == 1.0 and LinearDecay()(1.0) == 0.0
    assert CosineDecay()(0.0) == 1.0
    assert CosineDecay()(1.0) == pytest.approx(0.0)
    assert CosineDecay()(0.5) == pytest.approx(0.5)


@pytest.mark.parametrize("shape", ["linear", "cosine", "step"])
def test_cooldown_holds_then_decays_monotonically(shape: str) -> None:
    schedule = Cooldown(start=0.6, end_value=0.2, shape=shape)
    values = np.array([schedule(t) for t in TIMES])
    assert np.all(values[TIMES <= 0.6] == 1.0)
    assert np.all(np.diff(values) <= 1e-12)
    assert values[-1] == pytest.approx(0.2)
    assert np.all((values >= 0.2 - 1e-12) & (values <= 1.0))


def test_cooldown_defaults_and_shapes() -> None:
    default = Cooldown()
    assert (default.start, default.end_value, default.shape) == (0.7, 0.0, "linear")
    assert default(0.85) == pytest.approx(0.5)
    assert Cooldown(shape="cosine")(0.85) == pytest.approx(0.5)
    expected = 0.5 * (1 + math.cos(math.pi / 4))
    assert Cooldown(shape="cosine")(0.775) == pytest.approx(expected)
    assert Cooldown(shape="step")(0.7001) == 0.0
    assert Cooldown(start=1.0)(1.0) == 1.0


def test_every_configured_schedule_builds_and_stays_in_range() -> None:
    g = compose_config().guidance
    assert set(g.schedules) == {"constant", "posterior", "cooldown", "linear_decay", "cosine_decay"}
    for name in g.schedules:
        schedule = instantiate(g.schedules[name])
        values = [schedule(t) for t in TIMES]
        assert all(0.0 <= v <= 10.0 for v in values), name
    posterior = Posterior()
    assert all(posterior(t) <= posterior.max_value for t in TIMES)


def test_invalid_params_raise() -> None:
    with pytest.raises(TypeError, match="begin"):
        Cooldown(begin=0.5)
    with pytest.raises(ValueError, match="start"):
        Cooldown(start=1.5)
    with pytest.raises(ValueError, match="end_value"):
        Cooldown(end_value=-0.1)
    with pytest.raises(ValueError, match="shape"):
        Cooldown(shape="exp")
    with pytest.raises(ValueError, match="max_value"):
        Posterior(max_value=-1.0)
    with pytest.raises(ValueError, match="t_min"):
        Posterior(t_min=0.0)
    with pytest.raises(ValueError, match="value"):
        Constant(value=-2.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        LinearDecay()(500.0)
