"""The guard budget psi and the shortest covering prefix (paper Sec. III-B)."""

import math

import pytest

from livevln.core.budget import DurationEstimate, LatencyBudget, shortest_covering_prefix
from livevln.core.config import BudgetConfig, DurationPrior, Estimator
from livevln.core.errors import ConfigError
from livevln.core.units import FORWARD, LEFT, STOP, ActionUnit, Kind


def test_ema_follows_the_paper() -> None:
    budget = LatencyBudget(BudgetConfig(alpha=0.3, delta_s=0.2))
    assert budget.psi() == pytest.approx(1.0 + 0.2)  # initial estimate before any sample
    for sample in (0.5, 1.0, 0.4):
        budget.update(sample)
    expected = 0.5
    for sample in (1.0, 0.4):
        expected = 0.7 * expected + 0.3 * sample
    assert budget.estimate() == pytest.approx(expected)
    assert budget.psi() == pytest.approx(expected + 0.2)


def test_srtt_uses_mean_and_spread() -> None:
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.SRTT, spread_k=4.0, delta_s=0.0))
    budget.update(1.0)  # RFC 6298: SRTT = R, RTTVAR = R / 2
    assert budget.psi() == pytest.approx(1.0 + 4 * 0.5)
    budget.update(2.0)
    rttvar = 0.75 * 0.5 + 0.25 * 1.0
    srtt = 0.875 * 1.0 + 0.125 * 2.0
    assert budget.psi() == pytest.approx(srtt + 4 * rttvar)


def test_max_and_quantile_windows() -> None:
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.MAX, window=3, delta_s=0.0))
    for sample in (5.0, 1.0, 2.0, 3.0):
        budget.update(sample)
    assert budget.psi() == 3.0  # 5.0 left the window
    q = LatencyBudget(BudgetConfig(estimator=Estimator.QUANTILE, quantile=0.5, delta_s=0.0))
    for sample in (1.0, 2.0, 3.0, 4.0):
        q.update(sample)
    assert q.psi() == 2.0
    q.update(math.nan)  # a broken measurement is ignored
    assert q.n_samples == 4


def test_shortest_covering_prefix() -> None:
    tau = DurationEstimate(DurationPrior(forward_per_step_s=1.0, turn_per_step_s=0.5))
    units = [LEFT, LEFT, FORWARD, FORWARD]
    assert shortest_covering_prefix(units, tau, 0.4) == 1
    assert shortest_covering_prefix(units, tau, 1.0) == 2
    assert shortest_covering_prefix(units, tau, 1.01) == 3
    assert shortest_covering_prefix(units, tau, 99.0) == 4  # nothing covers: take all
    assert shortest_covering_prefix([LEFT, STOP, FORWARD], tau, 99.0) == 2  # STOP ends it


def test_durations_are_refined_online_per_kind_and_steps() -> None:
    tau = DurationEstimate(DurationPrior(forward_per_step_s=1.0, forward_overhead_s=0.2, alpha=0.5))
    three = ActionUnit(Kind.FORWARD, 3)
    assert tau.tau(three) == pytest.approx(3.2)
    tau.observe(three, 2.2)
    assert tau.tau(three) == pytest.approx(2.7)
    assert tau.tau(FORWARD) == pytest.approx(1.2)  # other step counts untouched
    assert tau.tau(STOP) == 0.0


def test_bad_budget_config_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"budget\.alpha"):
        BudgetConfig(alpha=0.0)
    with pytest.raises(ConfigError, match=r"budget\.delta_s"):
        BudgetConfig(delta_s=-1.0)
