"""The ADAPTIVE budget and livevln-adaptive: the latency model's fit, quantile and ACI level,
its calibration, refreshes and late rounds in the core (fed by hand), carrying, and RTC's
frozen budget after a cold start."""

from __future__ import annotations

import math
import random

import pytest
from helpers import kinds

from livevln.adapters.timemodel import load_profile
from livevln.core import (
    Execute,
    Phase,
    ReplyFailed,
    ReplyReceived,
    RequestSent,
    Runtime,
    RuntimeConfig,
    Sense,
    Start,
    UnitDone,
    make_config,
)
from livevln.core.budget import LatencyBudget
from livevln.core.config import BudgetConfig, DurationPrior, Estimator
from livevln.core.errors import ConfigError
from livevln.core.events import Role
from livevln.core.latency_model import (
    LatencyModel,
    Sample,
    _fit_line,
    student_t,
    upper_quantile,
)
from livevln.core.records import RoundRecord
from livevln.core.units import FORWARD, LEFT, RIGHT, ActionUnit
from livevln.core.variants import PRESETS
from livevln.deploy.motion import runtime_config
from livevln.eval.routes import generate_route
from livevln.eval.runner import run_episode
from livevln.motion.chain import MotionMode

# Every unit takes exactly 1 s per step and is never refined: times below are by hand.
ONE_S = DurationPrior(forward_per_step_s=1.0, turn_per_step_s=1.0, alpha=0.0)


def _samples(rows: list[tuple[float, int, float]]) -> list[Sample]:
    return [Sample(latency, frames, t, False) for latency, frames, t in rows]


def _weighted_mean(values: list[float], forget: float) -> float:
    n = len(values)
    weights = [forget ** (n - 1 - i) for i in range(n)]
    return sum(w * v for w, v in zip(weights, values, strict=True)) / sum(weights)


# ---- 1. the fitted line ----------------------------------------------------------------------


def test_an_exact_line_in_frames_and_time_is_recovered() -> None:
    rows = [(0.3 + 0.2 * f + 0.01 * t, f, t)
            for f, t in ((1 + i % 5, 1.7 * i) for i in range(30))]
    a, b, c = _fit_line(_samples(rows), 0.98).coef
    assert a == pytest.approx(0.3, abs=1e-6)
    assert b == pytest.approx(0.2, abs=1e-6)
    assert c == pytest.approx(0.01, abs=1e-6)


def test_a_time_that_never_varies_is_left_out() -> None:
    rows = [(0.3 + 0.2 * f, f, 4.0) for f in (1, 2, 3, 4, 5, 1, 3)]
    fit = _fit_line(_samples(rows), 0.98)
    a, b, c = fit.coef
    assert c == 0.0
    assert a == pytest.approx(0.3, abs=1e-6) and b == pytest.approx(0.2, abs=1e-6)
    assert fit.slope and fit.most_frames == 5


def test_frames_that_never_vary_are_left_out() -> None:
    latencies = [0.6, 0.7, 0.8, 0.9, 1.0]
    fit = _fit_line(_samples([(x, 2, 0.0) for x in latencies]), 0.98)
    a, b, c = fit.coef
    assert b == 0.0 and c == 0.0
    assert a == pytest.approx(_weighted_mean(latencies, 0.98))
    assert not fit.slope and fit.most_frames == 2


def test_a_negative_slope_on_frames_is_dropped() -> None:
    latencies = [1.0 - 0.1 * f for f in (1, 2, 3, 4, 5)]
    fit = _fit_line(_samples([(x, f, 0.0) for x, f in zip(latencies, (1, 2, 3, 4, 5),
                                                          strict=True)]), 0.98)
    a, b, _ = fit.coef
    assert b == 0.0
    assert a == pytest.approx(_weighted_mean(latencies, 0.98))


def test_without_a_slope_the_budget_grows_in_proportion_to_more_frames_than_seen() -> None:
    """All samples of 2 frames: a request of more frames is budgeted as if all of the latency
    grew with them (x frames / 2); never scaled down for fewer."""
    unsure = LatencyModel(BudgetConfig(min_samples=10))
    sure = LatencyModel(BudgetConfig(min_samples=4))
    for model in (unsure, sure):
        for latency in (0.6, 0.7, 0.8, 0.9, 1.0):  # the first is the bootstrap: left out
            model.add(latency, 2, 0.0)
    assert not unsure.confident and sure.confident
    # Not confident: the line plus its largest residual, i.e. the largest latency (1.0).
    assert unsure.budget(2, 0.0) == pytest.approx(1.0)
    assert unsure.budget(1, 0.0) == pytest.approx(1.0)
    assert unsure.budget(3, 0.0) == pytest.approx(1.5)
    assert unsure.budget(4, 0.0) == pytest.approx(2.0)
    # Confident: the conformal rank ceil(5 * 0.98) = 5 is past n = 4, so at least the largest.
    base = sure.budget(2, 0.0)
    assert base >= 1.0 - 1e-9
    assert sure.budget(1, 0.0) == pytest.approx(base)
    assert sure.budget(6, 0.0) == pytest.approx(3.0 * base)


def test_a_budget_without_a_known_slope_grows_past_the_frames_seen() -> None:
    model = LatencyModel(BudgetConfig(min_samples=10))
    for f in (1, 2, 2, 2, 3):  # latency = 0.3 + 0.2 frames; the first (bootstrap) left out
        model.add(0.3 + 0.2 * f, f, 0.0)
    assert not model.confident
    assert model.budget(9, 0.0) > model.budget(3, 0.0)


# ---- 2. the episode's first sample ------------------------------------------------------------


def test_the_first_sample_of_an_episode_is_left_out_once_another_is_there() -> None:
    # Only a first sample: it is all the model has, so it is used.
    fresh = LatencyModel(BudgetConfig())
    assert fresh.add(10.0, 1, 0.0).first
    assert fresh.budget(1, 0.0) == pytest.approx(10.0)
    assert not fresh.add(0.5, 1, 0.1).first
    assert fresh.n_model == 1
    assert fresh.budget(1, 0.1) == pytest.approx(0.5)  # the 10 s bootstrap no longer counts

    rows = [(0.45, 1), (0.5, 2), (0.62, 3), (0.68, 4), (0.41, 1), (0.57, 2)]
    carried, twin = LatencyModel(BudgetConfig()), LatencyModel(BudgetConfig())
    for model in (carried, twin):
        for latency, frames in rows:
            model.add(latency, frames, 0.0)
    before, n_before = carried.budget(2, 0.0), carried.n_model
    carried.new_episode()
    assert carried.add(10.0, 1, 0.0).first  # a cold server's bootstrap
    assert carried.n_model == n_before
    assert carried.budget(2, 0.0) == pytest.approx(before)
    carried.add(0.55, 2, 0.0)
    twin.add(0.55, 2, 0.0)  # the same samples without the huge one
    assert carried.n_model == twin.n_model == n_before + 1
    assert carried.budget(2, 0.0) == pytest.approx(twin.budget(2, 0.0))
    assert carried.budget(2, 0.0) < 2.0


# ---- 3. the quantile --------------------------------------------------------------------------


def test_the_conformal_rank_on_a_uniform_set() -> None:
    values = tuple(float(i) for i in range(1, 100))
    # ceil((99 + 1) 0.9) = 90: the 90th smallest. The normal bound, by hand: mean 50,
    # s = sqrt(2 * sum_{k<=49} k^2 / 97) = sqrt(80850 / 97) = 28.87, t(0.9, 97) ~ 1.2903,
    # 50 + 1.2903 * 28.87 * sqrt(1 + 1/99) = 87.44 < 90.
    t_bound = 50.0 + 1.2903 * math.sqrt(80850 / 97) * math.sqrt(1 + 1 / 99)
    assert t_bound == pytest.approx(87.44, abs=0.01)
    assert upper_quantile(values, 0.9) == max(90.0, t_bound) == 90.0


def test_with_few_samples_the_student_bound_dominates() -> None:
    values = (1.0, 2.0, 3.0, 4.0, 5.0)
    # Conformal: ceil(6 * 0.9) = 6 > 5, so the largest (5). Normal: mean 3, s = sqrt(10 / 3),
    # t(0.9, 3) = 1.638 (tables): 3 + 1.638 * 1.826 * sqrt(1.2) = 6.276.
    by_hand = 3.0 + 1.638 * math.sqrt(10 / 3) * math.sqrt(1 + 1 / 5)
    q = upper_quantile(values, 0.9)
    assert q > 5.0
    assert q == pytest.approx(by_hand, rel=0.01)


def test_fewer_than_four_samples_give_the_conformal_rank_alone() -> None:
    assert upper_quantile((1.0, 2.0, 3.0), 0.5) == 2.0  # ceil(4 * 0.5) = 2
    assert upper_quantile((1.0, 2.0, 3.0), 0.9) == 3.0  # ceil(3.6) = 4 > 3: the largest


@pytest.mark.parametrize(("level", "dof", "table"), [(0.975, 10, 2.228), (0.98, 5, 2.757),
                                                     (0.975, 3, 3.182), (0.98, 3, 3.482)])
def test_student_t_against_tables(level: float, dof: int, table: float) -> None:
    assert student_t(level, dof) == pytest.approx(table, rel=0.01)


@pytest.mark.parametrize(("level", "dof", "exact", "tolerance"), [
    # dof 2 has a closed form: t = (2p - 1) sqrt(2 / (4 p (1 - p))).
    (0.99, 2, (2 * 0.99 - 1) * math.sqrt(2 / (4 * 0.99 * 0.01)), 0.04),
    (0.99, 3, 4.541, 0.01),  # tables
])
def test_student_t_accuracy_as_documented_at_higher_levels(level: float, dof: int,
                                                           exact: float,
                                                           tolerance: float) -> None:
    assert student_t(level, dof) == pytest.approx(exact, rel=tolerance)


# ---- 4. adaptive conformal inference ----------------------------------------------------------


def test_feedback_moves_the_miss_level_by_the_aci_rule() -> None:
    model = LatencyModel(BudgetConfig(target_miss=0.02, aci_gain=0.01))
    assert model.miss_level == pytest.approx(0.02)
    model.feedback(True)  # -= gain * (1 - target)
    assert model.miss_level == pytest.approx(0.02 - 0.01 * 0.98)
    model.feedback(False)  # += gain * target
    assert model.miss_level == pytest.approx(0.02 - 0.01 * 0.98 + 0.01 * 0.02)


def test_the_miss_level_is_clamped() -> None:
    model = LatencyModel(BudgetConfig(target_miss=0.02, aci_gain=1.0))
    model.feedback(True)  # 0.02 - 0.98 = -0.96
    assert model.miss_level == pytest.approx(-0.5)
    model.feedback(False)
    assert model.miss_level == pytest.approx(-0.48)
    for _ in range(60):  # +0.02 each: past 0.5 after 49
        model.feedback(False)
    assert model.miss_level == pytest.approx(0.5)


def _noisy_rows(n: int, seed: int) -> list[tuple[float, int, float]]:
    rng = random.Random(seed)
    rows = []
    for i in range(n):
        f = rng.randint(1, 5)
        rows.append((0.2 + 0.15 * f + rng.lognormvariate(math.log(0.1), 0.5), f, 0.3 * i))
    return rows


def test_a_lower_miss_level_gives_a_larger_budget() -> None:
    ok, late = LatencyModel(BudgetConfig()), LatencyModel(BudgetConfig())
    for model in (ok, late):
        for latency, frames, t in _noisy_rows(12, 1):
            model.add(latency, frames, t)
    assert ok.confident
    for _ in range(3):
        late.feedback(True)
    assert late.miss_level < ok.miss_level
    for frames in (1, 3, 5):
        assert late.budget(frames, 4.0) > ok.budget(frames, 4.0)
    levels = [0.5, 0.8, 0.9, 0.98, 0.999]
    budgets = [ok.budget(3, 4.0, level) for level in levels]
    assert budgets == sorted(budgets)


def test_the_budget_delegates_to_the_model() -> None:
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.ADAPTIVE, delta_s=0.2))
    assert budget.model is not None
    budget.update(0.5, 1, 0.0)
    assert not budget.confident
    assert budget.psi(1, 0.0) == pytest.approx(budget.estimate(1, 0.0) + 0.2)
    for latency, frames, t in _noisy_rows(8, 2):
        budget.update(latency, frames, t)
    assert budget.confident
    assert budget.psi(3, 1.0) == pytest.approx(budget.estimate(3, 1.0))  # no delta
    before = budget.model.miss_level
    budget.feedback(True)
    assert budget.model.miss_level < before
    # The other estimators have no model: feedback changes nothing, always confident.
    ema = LatencyBudget(BudgetConfig())
    ema.update(0.5)
    ema.feedback(True)
    assert ema.model is None and ema.confident and ema.psi() == pytest.approx(0.7)


# ---- 5. calibration ---------------------------------------------------------------------------


def test_the_late_share_follows_the_target() -> None:
    """3000 lognormal latencies growing with the frames: the share of samples over the psi
    asked just before each one converges to the default 2% target."""
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.ADAPTIVE))
    cfg = budget.config
    assert budget.model is not None and cfg.target_miss == 0.02
    late: list[bool] = []
    alphas: list[float] = []
    for latency, frames, t in _noisy_rows(3000, 0):
        miss = latency > budget.psi(frames, t)
        alphas.append(budget.model.miss_level)
        budget.feedback(miss)
        late.append(miss)
        budget.update(latency, frames, t)
    share = sum(late[-2000:]) / 2000
    assert 0.01 <= share <= 0.03
    # ACI's identity, unclamped: the level moved by gain * (n target - misses).
    assert min(alphas) > -0.5 and max(alphas) < 0.5
    moved = budget.model.miss_level - alphas[-2000]
    assert sum(late[-2000:]) == pytest.approx(2000 * cfg.target_miss - moved / cfg.aci_gain,
                                              abs=1e-6)


# ---- 6. the core: refreshes and late rounds ---------------------------------------------------


def _adaptive(budget: LatencyBudget | None = None, **overrides: object) -> Runtime:
    """livevln-adaptive without hedges unless asked (the hedge tests below ask): these
    tests follow one request at a time."""
    overrides.setdefault("hedge", False)
    return Runtime(make_config("livevln-adaptive", "navida", ONE_S, **overrides),
                   budget=budget)


def _bootstrap(rt: Runtime, units: tuple[ActionUnit, ...], t: float) -> list[object]:
    rt.handle(Start(), 0.0)
    assert rt.poll(0.0) == [Sense(0, (), 0.0)]
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, units), t)
    return list(rt.poll(t))


def _held_and_refreshing(rt: Runtime) -> None:
    """A fresh (not confident) model: the bootstrap answers in 0.5 s, so psi = 0.5 + delta
    0.2 = 0.7 and the guard is one 1 s unit; just-in-time sensing senses at once until the
    model is confident. Round 1 answers in 0.1 s: held, with 0.9 s of the guard left, more
    than the 0.1 s the model expects (the bootstrap is left out): a refresh is sensed."""
    cmds = _bootstrap(rt, (FORWARD, LEFT, FORWARD), 0.5)
    assert cmds == [Execute(0, FORWARD, 0, Role.GUARD), Sense(1, (FORWARD,), 0.0)]
    assert rt.record.rounds[0].psi == pytest.approx(0.7)
    assert rt.tail == (LEFT, FORWARD)
    rt.handle(RequestSent(1), 0.5)
    rt.handle(ReplyReceived(1, (FORWARD, RIGHT, FORWARD)), 0.6)
    # Round 1's guard is held, but not committed: a refresh may replace it.
    assert rt.held is not None and rt.committed == ()
    (refresh,) = rt.poll(0.6)
    assert isinstance(refresh, Sense) and refresh.round == 2
    assert refresh.pending == (FORWARD,)  # the same slot as round 1: after the running unit
    assert refresh.progress == pytest.approx(0.1)
    rt.handle(RequestSent(2), 0.6)


def test_a_refresh_replaces_the_held_reply() -> None:
    rt = _adaptive()
    _held_and_refreshing(rt)
    # Its reply lands before the handoff: 0.15 s of the guard left, under the 0.75 s the
    # model now expects, so no second refresh.
    rt.handle(ReplyReceived(2, (LEFT, FORWARD, FORWARD)), 1.35)
    assert rt.poll(1.35) == []
    assert rt.held is not None and rt.held[0] == LEFT  # the refresh's guard waits for the handoff
    rt.handle(UnitDone(0), 1.5)
    cmds = rt.poll(1.5)
    assert kinds(cmds) == ["Execute", "Sense"]
    assert cmds[0] == Execute(1, LEFT, 2, Role.GUARD)
    assert (*rt.queue, *rt.tail) == (FORWARD, FORWARD)  # the rest of the refresh's reply
    r0, r1, r2 = rt.record.rounds[:3]
    assert r1.applied is False and r1.failed is None
    assert r2.applied is True
    assert r0.late is None  # the bootstrap: no guard hid it
    assert r1.late is False  # covered, in time
    assert r2.late is None  # a refresh: the held reply stood in for it
    assert rt.record.n_miss == 0


def test_a_failed_refresh_leaves_the_held_reply() -> None:
    # One counted failure would end the episode: a failed refresh must not count.
    rt = _adaptive(max_failed_rounds=1)
    _held_and_refreshing(rt)
    rt.handle(ReplyFailed(2, "server error"), 0.9)
    assert rt.poll(0.9) == []  # no halt, no new request: the held reply still hands off
    assert rt.phase is Phase.RUNNING
    assert rt.record.rounds[2].failed is not None
    assert "server error" in rt.record.rounds[2].failed
    rt.handle(UnitDone(0), 1.5)
    cmds = rt.poll(1.5)
    assert cmds[0] == Execute(1, FORWARD, 1, Role.GUARD)  # round 1's guard
    assert rt.tail == (RIGHT, FORWARD)
    assert rt.record.rounds[1].applied is True
    assert rt.record.n_halt == 0 and rt.phase is Phase.RUNNING


def _trained(config: BudgetConfig) -> LatencyBudget:
    """A confident carried budget whose latencies lie exactly on 0.3 + 0.1 frames."""
    budget = LatencyBudget(config)
    for f in (1, 2, 3, 4, 1, 2):
        budget.update(0.3 + 0.1 * f, f, 0.0)
    assert budget.confident
    return budget


def _covered_round(budget: LatencyBudget, **overrides: object) -> Runtime:
    """A confident model: psi for the next 1-frame request is 0.3 + 0.1 = 0.4 (no delta), the
    guard is one 1 s unit ending at 1.5, so just-in-time sensing senses at 1.5 - 0.4 = 1.1,
    under the guard (a covered round)."""
    rt = _adaptive(budget, **overrides)
    assert rt.budget is budget
    assert _bootstrap(rt, (FORWARD, LEFT, FORWARD), 0.5) == [Execute(0, FORWARD, 0, Role.GUARD)]
    assert rt.record.rounds[0].psi == pytest.approx(0.4)
    at = rt.next_deadline()
    assert at == pytest.approx(1.1)
    assert at is not None
    (sense,) = rt.poll(at)
    assert isinstance(sense, Sense) and sense.round == 1 and sense.pending == (FORWARD,)
    assert sense.progress == pytest.approx(0.6)
    rt.handle(RequestSent(1), at)
    return rt


def test_a_covered_round_after_its_guard_ran_out_is_late() -> None:
    cfg = make_config("livevln-adaptive", "navida", ONE_S).budget
    budget = _trained(cfg)
    rt = _covered_round(budget)
    rt.handle(UnitDone(0), 1.5)  # the guard ends as predicted, with no reply: a miss
    assert rt.poll(1.5) == [Execute(1, LEFT, 0, Role.BACKUP)]
    rt.handle(ReplyReceived(1, (LEFT, RIGHT)), 1.8)
    rt.poll(1.8)
    assert rt.record.rounds[1].late is True
    assert budget.model is not None
    assert budget.model.miss_level == pytest.approx(
        cfg.target_miss + cfg.aci_gain * (cfg.target_miss - 1.0))


def test_a_covered_round_in_time_is_not_late() -> None:
    cfg = make_config("livevln-adaptive", "navida", ONE_S).budget
    budget = _trained(cfg)
    rt = _covered_round(budget)
    rt.handle(ReplyReceived(1, (FORWARD, RIGHT)), 1.4)
    assert rt.poll(1.4) == []
    rt.handle(UnitDone(0), 1.5)
    assert rt.poll(1.5)[0] == Execute(1, FORWARD, 1, Role.GUARD)
    assert rt.record.rounds[1].late is False
    assert budget.model is not None
    assert budget.model.miss_level == pytest.approx(cfg.target_miss * (1.0 + cfg.aci_gain))


def test_a_guard_that_ends_early_scores_its_late_round_longer() -> None:
    """The guard ends 0.2 s before its predicted end: a reply 0.7 s after sensing is scored
    0.9 s, the latency that the guard's predicted end would have had to cover."""
    budget = _trained(make_config("livevln-adaptive", "navida", ONE_S).budget)
    rt = _covered_round(budget)
    rt.handle(UnitDone(0), 1.3)
    rt.handle(ReplyReceived(1, (LEFT, RIGHT)), 1.8)
    assert rt.record.rounds[1].late is True
    assert budget.model is not None
    assert budget.model.largest() == pytest.approx(0.9)  # the trained ones are <= 0.7


def test_a_guard_that_ends_early_scores_its_round_in_time_longer() -> None:
    cfg = make_config("livevln-adaptive", "navida", ONE_S).budget
    budget = _trained(cfg)
    rt = _covered_round(budget)
    rt.handle(ReplyReceived(1, (FORWARD, RIGHT)), 1.25)  # 0.15 s
    rt.handle(UnitDone(0), 1.3)  # 0.2 s early: scored 0.35 s
    assert rt.record.rounds[1].late is False
    t1 = rt.record.rounds[1].t_sense
    twins = {}
    for scored in (0.35, 0.15):
        twin = LatencyModel(cfg)
        for f in (1, 2, 3, 4, 1, 2):
            twin.add(0.3 + 0.1 * f, f, 0.0)
        twin.new_episode()
        twin.add(0.5, 1, 0.0)  # the bootstrap
        twin.feedback(False)  # round 1 came in time
        twin.add(scored, 1, t1)
        twins[scored] = twin.budget(2, 1.5)
    assert budget.model is not None
    assert budget.model.budget(2, 1.5) == pytest.approx(twins[0.35])
    assert twins[0.35] != pytest.approx(twins[0.15])


def _hedged() -> tuple[Runtime, LatencyBudget]:
    """Round 1 (sensed at 1.1) is unanswered at its 85% quantile, 1.5, when the guard runs
    out (the trained latencies lie on a line: every quantile is 0.4 s). The robot still has
    2 s of backups in the tail (LEFT, FORWARD), more than a fresh reply takes (0.4 s): the
    hedge waits until 0.4 s of them are left, at 3.1, and then asks from where the robot is."""
    budget = _trained(make_config("livevln-adaptive", "navida", ONE_S).budget)
    rt = _covered_round(budget, hedge=True)
    assert rt.next_deadline() == pytest.approx(1.5)  # the hedge is armed
    rt.handle(UnitDone(0), 1.5)
    assert rt.poll(1.5) == [Execute(1, LEFT, 0, Role.BACKUP)]
    assert rt.next_deadline() == pytest.approx(3.0)  # 2.0 s of units left, 0.5 s for a reply
    rt.handle(UnitDone(1), 2.5)
    assert rt.poll(2.5) == [Execute(2, FORWARD, 0, Role.BACKUP)]
    (hedge,) = rt.poll(3.0)
    assert hedge == Sense(2, (FORWARD,), pytest.approx(0.5))
    assert rt.in_flight == 2 and rt.awaited == {1, 2}
    assert rt.record.rounds[2].hedge_of == 1
    rt.handle(RequestSent(2), 3.0)
    return rt, budget


def test_a_hedge_that_answers_first_is_used_and_the_round_still_measured() -> None:
    rt, budget = _hedged()
    rt.handle(ReplyReceived(2, (RIGHT, FORWARD)), 3.3)  # replaces what runs after the backup
    rt.poll(3.3)
    assert not {1, 2} & rt.awaited and rt.record.rounds[1].late is True  # a miss found it
    rt.handle(UnitDone(2), 3.5)
    assert rt.poll(3.5)[0] == Execute(3, RIGHT, 2, Role.GUARD)
    n = budget.n_samples
    rt.handle(ReplyReceived(1, (LEFT, RIGHT)), 3.6)  # the round's own reply, later
    assert rt.poll(3.6) == []
    assert rt.executing == 3 and rt.record.n_stale == 0
    assert rt.record.rounds[1].t_recv == 3.6 and not rt.record.rounds[1].applied
    assert budget.n_samples == n + 1  # the latency that made it hedge is in the model


def test_a_round_that_answers_before_its_hedge_is_used_and_the_hedge_only_measured() -> None:
    rt, budget = _hedged()
    rt.handle(ReplyReceived(1, (LEFT, FORWARD, RIGHT)), 3.2)  # LEFT, FORWARD ran as backups
    rt.poll(3.2)
    assert not {1, 2} & rt.awaited and rt.held == (RIGHT,)
    n = budget.n_samples
    rt.handle(ReplyReceived(2, (FORWARD, FORWARD)), 3.4)
    assert rt.poll(3.4) == [] and rt.held == (RIGHT,)  # replaces nothing
    assert budget.n_samples == n + 1 and rt.record.n_stale == 0
    rt.handle(UnitDone(2), 3.5)
    assert rt.poll(3.5)[0] == Execute(3, RIGHT, 1, Role.GUARD)
    assert [r.round for r in rt.record.rounds if r.hedge_of is not None] == [2]


def test_a_failed_hedge_leaves_its_round_awaited_and_counts_no_failure() -> None:
    rt, _ = _hedged()
    rt.handle(ReplyFailed(2, "server error"), 3.2)
    assert rt.poll(3.2) == [] and rt.in_flight == 1 and rt.awaited == {1}
    rt.handle(ReplyReceived(1, (LEFT, FORWARD, RIGHT)), 3.3)
    rt.poll(3.3)
    assert rt.held == (RIGHT,) and "a hedge" in (rt.record.rounds[2].failed or "")


def test_a_hedged_round_that_fails_leaves_the_hedge_to_answer() -> None:
    rt, _ = _hedged()
    rt.handle(ReplyFailed(1, "server error"), 3.2)
    assert rt.poll(3.2) == [] and rt.awaited == {2}
    rt.handle(ReplyReceived(2, (RIGHT, FORWARD)), 3.3)
    rt.poll(3.3)
    rt.handle(UnitDone(2), 3.5)
    assert rt.poll(3.5)[0] == Execute(3, RIGHT, 2, Role.GUARD)
    assert rt.phase is Phase.RUNNING


def test_a_hedge_stands_in_when_its_rounds_own_reply_comes_first_but_cannot_be_used() -> None:
    rt, _ = _hedged()
    # LEFT and FORWARD ran as backups in its place: a reply that starts otherwise disagrees.
    rt.handle(ReplyReceived(1, (RIGHT, RIGHT, RIGHT)), 3.2)
    # The hedge, sensed later, is awaited again; with 0.3 s of the backup left, less than a
    # fresh reply takes, it is hedged at once in turn.
    (sense,) = rt.poll(3.2)
    assert isinstance(sense, Sense) and rt.record.rounds[sense.round].hedge_of == 2
    assert rt.awaited == {2, sense.round} and rt.record.n_disagree == 1
    rt.handle(RequestSent(sense.round), 3.2)
    rt.handle(ReplyReceived(2, (RIGHT, FORWARD)), 3.3)
    rt.poll(3.3)
    rt.handle(UnitDone(2), 3.5)
    assert rt.poll(3.5)[0] == Execute(3, RIGHT, 2, Role.GUARD)


def test_no_hedge_while_the_server_reports_queueing() -> None:
    """The same round as in ``_hedged``; the bootstrap's reply reports the server's queueing:
    0.5 s (loaded: a hedge would wait too, and load the others) or none."""
    for queue_s, hedged in ((0.5, False), (0.0, True)):
        budget = _trained(make_config("livevln-adaptive", "navida", ONE_S).budget)
        rt = _adaptive(budget, hedge=True)
        rt.handle(Start(), 0.0)
        rt.poll(0.0)
        rt.handle(RequestSent(0), 0.0)
        rt.handle(ReplyReceived(0, (FORWARD, LEFT, FORWARD), queue_s=queue_s), 0.5)
        rt.poll(0.5)
        (sense,) = rt.poll(1.1)
        rt.handle(RequestSent(sense.round), 1.1)
        for t, seq in ((1.5, 0), (2.5, 1)):
            rt.handle(UnitDone(seq), t)
            rt.poll(t)
        assert (kinds(rt.poll(3.0)) == ["Sense"]) is hedged


def test_the_bootstrap_round_is_never_hedged() -> None:
    rt = _adaptive(_trained(make_config("livevln-adaptive", "navida", ONE_S).budget),
                   hedge=True)
    rt.handle(Start(), 0.0)
    assert rt.poll(0.0) == [Sense(0, (), 0.0)]
    rt.handle(RequestSent(0), 0.0)
    assert rt.next_deadline() == rt.config.time_limit_s  # however long it takes


def test_a_runtime_without_hedges_arms_none() -> None:
    budget = _trained(make_config("livevln-adaptive", "navida", ONE_S).budget)
    rt = _covered_round(budget)  # hedge=False
    assert rt.next_deadline() == rt.config.time_limit_s  # nothing but the episode's limit
    rt.handle(UnitDone(0), 1.5)
    assert rt.poll(1.5) == [Execute(1, LEFT, 0, Role.BACKUP)]


def test_a_refresh_that_rolls_over_into_the_next_guard_and_misses_it_is_late() -> None:
    rt = _adaptive()
    _held_and_refreshing(rt)
    rt.handle(UnitDone(0), 1.5)  # handoff of round 1; the refresh (round 2) still in flight
    assert rt.poll(1.5) == [Execute(1, FORWARD, 1, Role.GUARD)]
    assert rt.in_flight == 2
    rt.handle(UnitDone(1), 2.5)  # round 1's guard ran out: a miss
    assert rt.poll(2.5) == [Execute(2, RIGHT, 1, Role.BACKUP)]
    rt.handle(ReplyReceived(2, (FORWARD, RIGHT, FORWARD, FORWARD)), 3.0)
    rt.poll(3.0)
    assert rt.record.n_miss == 1
    assert rt.record.rounds[2].late is True


# ---- 7. carrying the model across episodes ----------------------------------------------------


def _received(rounds: list[RoundRecord]) -> int:
    return sum(r.t_recv is not None for r in rounds)


def test_livevln_adaptive_carries_its_model_through_a_session() -> None:
    profile = load_profile("navida-g1")
    preset = PRESETS[profile.navigator]
    first, second = generate_route(0, 0, preset), generate_route(0, 1, preset)
    carried: dict[str, LatencyBudget] = {}
    r1 = run_episode("livevln-adaptive", profile, first, 0, carried=carried)
    assert list(carried) == ["livevln-adaptive"]
    budget = carried["livevln-adaptive"]
    assert budget.model is not None
    n1 = budget.model.n_model
    # Every reply is a sample; each episode's bootstrap is left out.
    assert n1 == _received(r1.record.rounds) - 1 > 0
    r2 = run_episode("livevln-adaptive", profile, second, 0, carried=carried)
    assert carried["livevln-adaptive"] is budget
    assert _received(r1.record.rounds) + _received(r2.record.rounds) <= budget.config.window
    assert budget.model.n_model == n1 + _received(r2.record.rounds) - 1 > n1
    # A runtime that does not carry its budget adds nothing, and leaves the others alone.
    run_episode("livevln", profile, first, 0, carried=carried)
    assert list(carried) == ["livevln-adaptive"]
    assert budget.model.n_model == n1 + _received(r2.record.rounds) - 1


# ---- 8. RTC's frozen budget after a cold start ------------------------------------------------


def test_lerobot_rtc_freezes_for_every_latency_since_the_start() -> None:
    assert make_config("lerobot-rtc", "navida").freeze_window is None
    assert make_config("rtc-freeze", "navida").freeze_window == 10
    profile = load_profile("cold-start")
    episode = generate_route(0, 0, PRESETS[profile.navigator])
    results = {name: run_episode(name, profile, episode, 0).record.rounds
               for name in ("lerobot-rtc", "rtc-freeze")}
    for name, rounds in results.items():
        replied = [r for r in rounds if r.l_si is not None]
        assert len(replied) > 12, name
        warmup = replied[0].l_si
        assert warmup is not None and warmup > profile.warmup_extra_s
        # Every later pass is warm: all under the first.
        assert all(r.l_si is not None and r.l_si < warmup for r in replied[1:]), name
        window = None if name == "lerobot-rtc" else 10
        seen: list[float] = []
        after_ten = 0
        for r in rounds:
            if r.l_si is not None:
                seen.append(r.l_si)
            if r.psi is None:
                continue
            # The freeze budget: the max of the latencies received so far (of the last 10).
            assert r.psi == pytest.approx(max(seen if window is None else seen[-window:]))
            if name == "lerobot-rtc":
                assert r.psi >= warmup
            elif len(seen) > 10:
                assert r.psi < warmup  # the warm-up pass has left the window
                after_ten += 1
        assert name == "lerobot-rtc" or after_ten > 0


# ---- 9. continuous motion refuses refresh -----------------------------------------------------


def test_continuous_motion_refuses_refresh() -> None:
    with pytest.raises(ConfigError, match="continuous motion"):
        RuntimeConfig(name="x", horizon=3, refresh=True, stop_margin_s=0.1)
    with pytest.raises(ConfigError, match="continuous motion"):
        make_config("livevln-adaptive", "navida", stop_margin_s=0.1)
    RuntimeConfig(name="x", horizon=3, refresh=True)  # discrete: fine
    profile = load_profile("navida-g1")
    discrete = runtime_config("livevln-adaptive", profile, MotionMode.DISCRETE)
    continuous = runtime_config("livevln-adaptive", profile, MotionMode.CONTINUOUS)
    assert discrete.refresh is True and discrete.stop_margin_s == 0.0
    assert continuous.refresh is False and continuous.stop_margin_s > 0.0
    assert discrete.hedge is True and continuous.hedge is False  # a hedge is a deep refresh
    with pytest.raises(ConfigError, match="hedge needs refresh"):
        RuntimeConfig(name="x", horizon=3, hedge=True)
    with pytest.raises(ConfigError, match="use_streamed"):
        RuntimeConfig(name="x", horizon=3, refresh=True, hedge=True, use_streamed=True)


def test_a_deep_refresh_replaces_the_released_queue_behind_the_running_unit() -> None:
    """A refresh sensed with more of the running unit left than its likely latency freezes only
    that unit: its reply replaces the released queue at once. Here no reply is held: the next
    round waits for its just-in-time moment (a "gap" refresh)."""
    # A bimodal server, known from earlier episodes: 36 passes of 0.2 s, 4 of 1.5 s, over
    # frames 1-3 (no slope). The 98% budget covers the slow mode (1.5 s: guards of 2 units
    # of 1 s); deep_level 0.3 makes a deep refresh go by the fast mode (0.2 s).
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.ADAPTIVE, carry=True,
                                        deep_level=0.3))
    for i in range(40):
        budget.update(1.5 if i % 10 == 9 else 0.2, 1 + i % 3, 0.0)
    rt = _adaptive(budget)
    cmds = _bootstrap(rt, (FORWARD, LEFT, FORWARD), 0.2)
    assert cmds[0] == Execute(0, FORWARD, 0, Role.GUARD) and rt.queue == (LEFT,)
    sense_at = rt.next_deadline()
    assert sense_at is not None and 0.2 < sense_at < 1.2  # the next round, just in time
    # The running unit has 1 s left, more than 0.2 s: a deep refresh at once.
    (refresh,) = [c for c in cmds if isinstance(c, Sense)]
    assert refresh.pending == (FORWARD,)
    rt.handle(RequestSent(refresh.round), 0.2)
    rt.handle(ReplyReceived(refresh.round, (RIGHT, FORWARD, FORWARD)), 0.3)
    assert rt.held is None and rt.queue[0] == RIGHT  # released behind the running unit
    rt.poll(0.3)
    rt.handle(UnitDone(0), 1.2)
    assert rt.poll(1.2)[0] == Execute(1, RIGHT, refresh.round, Role.GUARD)
    rec = rt.record.rounds[refresh.round]
    assert rec.applied is True and rec.pending == 1


def test_after_a_deep_refresh_the_next_round_is_sensed_for_the_frames_it_will_carry() -> None:
    """The deep refresh's guard starts after the running unit: the next round, sensed just in
    time, also sends that unit's steps as frames, and its budget must be for them."""
    # 0.1 s per frame, and a slow mode 10% of the time that the 98% budget covers.
    budget = LatencyBudget(BudgetConfig(estimator=Estimator.ADAPTIVE, carry=True,
                                        deep_level=0.3))
    for i in range(40):
        frames = 1 + i % 3
        budget.update(0.1 + 0.1 * frames + (1.4 if i % 10 == 9 else 0.0), frames, 0.0)
    assert budget.model is not None and budget.model._fitted().slope
    rt = _adaptive(budget)
    cmds = _bootstrap(rt, (FORWARD, LEFT, FORWARD), 0.2)
    (refresh,) = [c for c in cmds if isinstance(c, Sense)]
    assert refresh.pending == (FORWARD,)  # deep
    rt.handle(RequestSent(refresh.round), 0.2)
    # Back with 0.1 s of the running unit left: too little for another deep refresh.
    rt.handle(ReplyReceived(refresh.round, (RIGHT, LEFT, FORWARD, FORWARD)), 1.1)
    assert not [c for c in rt.poll(1.1) if isinstance(c, Sense)]
    guard = rt.queue
    assert guard[0] == RIGHT and len(guard) >= 2
    guard_end = 1.2 + len(guard)  # after the running unit (0.2 + 1 s), 1 s a unit
    t_next = rt.next_deadline()
    assert t_next is not None and 1.2 < t_next < guard_end
    # By then the running unit (1 step) and the guard's units that ended before t_next (1 s
    # each from 1.2) have run since the refresh's sense: its frames, and the current one.
    steps_done = 1 + int(t_next - 1.2)
    assert guard_end - t_next >= budget.psi(steps_done + 1, t_next) - 1e-9


def test_a_deep_refresh_waits_for_the_deep_level_and_a_gap_refresh_needs_no_held_reply(
        ) -> None:
    """No reply is held: the next round waits for its just-in-time moment. A deep ("gap")
    refresh is sent meanwhile only if a reply at ``deep_level`` would land before the running
    unit ends: here 1 s is left, under the 75% quantile but over the 30% one."""
    def robot(deep_level: float) -> tuple[Runtime, list[object]]:
        budget = LatencyBudget(BudgetConfig(estimator=Estimator.ADAPTIVE, carry=True,
                                            deep_level=deep_level))
        for i in range(40):
            budget.update(0.6 + 0.15 * (i % 5), 1, 0.0)  # 0.6 .. 1.2 s, no slope
        # 75% quantile 1.06 s, 30% 0.91 s, against the running unit's 1 s
        assert (budget.deep_budget(1, 0.3) > 1.0) is (deep_level > 0.5)
        rt = _adaptive(budget)
        return rt, _bootstrap(rt, (FORWARD, LEFT, FORWARD), 0.3)

    default, cmds = robot(BudgetConfig().deep_level)
    assert cmds == [Execute(0, FORWARD, 0, Role.GUARD)] and default.queue == (LEFT,)
    sense_at = default.next_deadline()
    assert sense_at is not None and sense_at > 0.3  # the next round waits
    eager, cmds = robot(0.3)
    (refresh,) = [c for c in cmds if isinstance(c, Sense)]
    assert refresh.pending == (FORWARD,) and eager.held is None  # the running unit alone
    # Needed when the released units run out: the running unit and LEFT, 1 s each.
    assert eager.need_by(refresh.round) == pytest.approx(2.3)


def test_hedges_cut_the_wait_on_a_heavy_tail_and_the_fleet_runtime_sends_none() -> None:
    """The same 40 cloud episodes (a Pareto round trip) with and without hedges: hedging waits
    less after the bootstrap, at a few extra requests; livevln-fleet never hedges."""
    profile = load_profile("cloud")
    episodes = [generate_route(0, i, PRESETS["navida"]) for i in range(40)]

    def run(name: str, **overrides: object) -> tuple[float, float, float]:
        carried: dict[str, LatencyBudget] = {}
        wait = requests = hedges = 0.0
        for episode in episodes:
            m = run_episode(name, profile, episode, 0, carried=carried, **overrides).metrics
            wait += m["t_wait_after_boot"]
            requests += m["n_request"]
            hedges += m["n_hedge"]
        return wait, requests, hedges

    hedged, plain, fleet = run("livevln-adaptive"), run("livevln-adaptive", hedge=False), \
        run("livevln-fleet")
    assert plain[2] == 0 and fleet[2] == 0
    assert 0 < hedged[2] < 0.1 * hedged[1]  # a few requests in a hundred
    assert hedged[0] < plain[0]
