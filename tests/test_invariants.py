"""Invariants of every runtime under random time models, in virtual time (hypothesis)."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import Distribution, Profile, UnitTiming
from livevln.core import BudgetConfig, Phase, Runtime, make_config
from livevln.core.events import Outcome, Role
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord, RoundRecord
from livevln.core.units import FORWARD, STOP, ActionUnit, Kind
from livevln.core.variants import PRESETS, VARIANTS
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.routes import generate_route
from livevln.eval.runner import run_episode
from livevln.ports.navigator import NavReply, NavRequest

EPS = 1e-9


@st.composite
def profiles(draw: st.DrawFn) -> Profile:
    base = load_profile(draw(st.sampled_from(["navida-g1", "streamvln-g1"])))
    kind = draw(st.sampled_from(["constant", "normal", "lognormal", "pareto", "empirical"]))
    spread = {"constant": 0.0, "normal": draw(st.floats(0.0, 0.3)),
              "lognormal": draw(st.floats(0.0, 1.0)), "pareto": draw(st.floats(1.1, 4.0)),
              "empirical": draw(st.floats(0.0, 0.5))}[kind]
    values = tuple(draw(st.lists(st.floats(0.0, 2.0), min_size=1, max_size=20))) \
        if kind == "empirical" else ()
    return dataclasses.replace(
        base,
        inference=Distribution(kind, draw(st.floats(0.01, 2.0)), spread, values),
        per_frame_s=draw(st.floats(0.0, 0.3)),
        spike_probability=draw(st.sampled_from([0.0, 0.1, 0.5])),
        spike_extra_s=draw(st.floats(0.0, 3.0)),
        forward=UnitTiming(draw(st.floats(0.1, 2.0)), draw(st.floats(0.0, 0.5))),
        turn=UnitTiming(draw(st.floats(0.1, 2.0)), draw(st.floats(0.0, 0.5))),
        relative_noise=draw(st.floats(0.0, 0.3)),
    )


def _dead_time(profile: Profile, record: EpisodeRecord, r: RoundRecord) -> float:
    """What a round's gap holds beyond its latency: the profile's handoff dead time
    ([motion] handoff_s, the command path's), paid when the round's first unit moves (a STOP
    does not)."""
    first = next(u for u in record.units if u.source_round == r.round)
    if profile.motion is None or first.unit.is_stop:
        return 0.0
    return profile.motion.handoff_s


def check_timeline(record: EpisodeRecord) -> None:
    m = continuity_metrics(record)
    assert m["t_episode"] == pytest.approx(m["t_execution"] + m["t_wait"], abs=1e-6)
    gaps = sum(r.l_gap for r in record.rounds if r.l_gap is not None)
    assert record.t_wait == pytest.approx(gaps + record.t_wait_trailing, abs=1e-6)
    for r in record.rounds:
        if r.t_send is not None:
            assert r.t_sense <= r.t_send + EPS
        if r.t_recv is not None:
            assert r.t_send is not None and r.t_send <= r.t_recv + EPS
        if r.t_issue is not None:
            assert r.t_empty is not None and r.t_empty <= r.t_issue + EPS
            assert r.t_recv is not None and r.t_recv <= r.t_issue + EPS
            assert r.t_done is not None and r.t_issue <= r.t_done + EPS
    issue_times = [u.t_issue for u in record.units]
    assert issue_times == sorted(issue_times)
    for a, b in zip(record.units, record.units[1:], strict=False):
        assert a.t_done is not None and a.t_done <= b.t_issue + EPS  # one unit at a time


_CHECK = Runtime._check


def _never_idle_with_released_units(rt: Runtime, before: Phase, event_type: type) -> None:
    """The transition table's check, and: a robot never stands still while released units
    wait (a reply that released them must start them)."""
    _CHECK(rt, before, event_type)
    assert not (rt.phase in (Phase.WAITING, Phase.BOOTSTRAP) and rt.queue), (
        f"standing still with released units {rt.queue} after {event_type.__name__}")


# LeRobot's own loops drop units by their timestep labels and by the latency, whatever ran
# (docs/schedulers.md): they may skip or repeat planned units. tests/test_literal_peers.py
# checks them against LeRobot's code; here, only that they end and keep a sound timeline.
LITERAL = ("lerobot-async-literal", "lerobot-rtc-literal")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(profile=profiles(), variant=st.sampled_from([v for v in VARIANTS if v not in LITERAL]),
       index=st.integers(0, 10_000), lengths=st.sampled_from(["short", "r2r"]))
def test_every_runtime_executes_exactly_the_intended_route(
    profile: Profile, variant: str, index: int, lengths: str
) -> None:
    episode = generate_route(3, index, PRESETS[profile.navigator], lengths)
    with pytest.MonkeyPatch.context() as patch:  # after every event and poll: never idle
        patch.setattr(Runtime, "_check", _never_idle_with_released_units)
        result = run_episode(variant, profile, episode, seed=index, time_limit_s=None)
    record = result.record
    assert record.outcome is Outcome.STOPPED
    # No unit run twice, none skipped: the robot ran exactly the consistent navigator's plan.
    assert result.executed == [p for p in result.intended if not p.is_stop]
    assert record.units[-1].unit.is_stop and record.stop_issued
    assert all(r.agreed is not False for r in record.rounds)  # backups aligned
    check_timeline(record)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(profile=profiles(), variant=st.sampled_from(LITERAL),
       index=st.integers(0, 10_000), lengths=st.sampled_from(["short", "r2r"]))
def test_the_literal_peers_end_at_stop_with_a_sound_timeline(
    profile: Profile, variant: str, index: int, lengths: str
) -> None:
    episode = generate_route(3, index, PRESETS[profile.navigator], lengths)
    with pytest.MonkeyPatch.context() as patch:  # after every event and poll: never idle
        patch.setattr(Runtime, "_check", _never_idle_with_released_units)
        result = run_episode(variant, profile, episode, seed=index)
    record = result.record
    check_timeline(record)
    if record.outcome is Outcome.TIME_LIMIT and variant == "lerobot-rtc-literal":
        # Latencies longer than a chunk's units drop whole chunks: LeRobot's loop starves.
        assert sum(not r.applied for r in record.rounds) > len(record.rounds) / 2
        return
    assert record.outcome is Outcome.STOPPED
    assert record.units[-1].unit.is_stop


@settings(max_examples=150, deadline=None)
@given(latency=st.floats(0.05, 1.0), per_step=st.floats(0.3, 2.0), delta=st.floats(0.01, 0.5),
       index=st.integers(0, 1000))
def test_latency_under_the_guard_means_no_gap_after_the_first_round(
    latency: float, per_step: float, delta: float, index: int
) -> None:
    base = load_profile("streamvln-g1")
    profile = dataclasses.replace(
        base,
        sense=Distribution("constant", 0.0),
        network=Distribution("constant", 0.0),
        inference=Distribution("constant", latency),
        per_frame_s=0.0,
        forward=UnitTiming(per_step),
        turn=UnitTiming(per_step),
        relative_noise=0.0,
    )
    episode = generate_route(5, index, PRESETS["streamvln"])
    result = run_episode("livevln", profile, episode, seed=index,
                         budget=BudgetConfig(delta_s=delta))
    rounds = [r for r in result.record.rounds if r.t_issue is not None]
    # What is left of each gap is the profile's handoff dead time ([motion] handoff_s): the
    # command path's, paid by every released continuation even with its reply there.
    dead = [_dead_time(profile, result.record, r) for r in rounds]
    assert rounds[0].l_gap == pytest.approx(latency + dead[0])
    assert all(r.l_gap == pytest.approx(d) for r, d in zip(rounds[1:], dead[1:], strict=True))
    assert result.metrics["n_backup"] == 0
    assert result.metrics["t_wait_after_boot"] == pytest.approx(sum(dead[1:]))


@settings(max_examples=100, deadline=None)
@given(profile=profiles(), index=st.integers(0, 1000))
def test_blocking_gap_is_the_whole_exposed_latency(profile: Profile, index: int) -> None:
    episode = generate_route(9, index, PRESETS[profile.navigator])
    record = run_episode("blocking", profile, episode, seed=index).record
    for r in record.rounds:
        if r.t_issue is not None:
            assert r.t_empty == pytest.approx(r.t_sense)  # blocking senses when it runs dry
            assert r.l_gap == pytest.approx(r.l_si + _dead_time(profile, record, r))


class ScriptedNavigator:
    """Answers the first request with ``first`` and every later one with ``then``."""

    def __init__(self, first: tuple[ActionUnit, ...], then: tuple[ActionUnit, ...] = ()) -> None:
        self.first, self.then = first, then or first

    def reset(self) -> None:
        pass

    def infer(self, request: NavRequest) -> NavReply:
        return NavReply(request.round, self.first if request.round == 0 else self.then)


def _run(variant: str, navigator: ScriptedNavigator, **overrides: object) -> tuple[
        EpisodeRecord, RouteRobot]:
    profile = load_profile("navida-g1")
    runtime = Runtime(make_config(variant, "navida", profile.duration_prior(), **overrides))
    robot = RouteRobot()
    record = VirtualDriver(runtime, navigator, robot, profile.for_episode(0, 0)).run()
    return record, robot


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_stop_ends_the_episode_and_units_after_it_are_discarded(variant: str) -> None:
    record, robot = _run(variant, ScriptedNavigator((FORWARD, STOP, FORWARD), (STOP, FORWARD)))
    assert record.outcome is Outcome.STOPPED
    assert record.units[-1].unit.is_stop
    if variant == "lerobot-rtc-literal":
        # LeRobot's RTC merge drops ceil(latency / dt) units of the first chunk too, though
        # nothing ran: here its FORWARD (a first latency under one unit's duration).
        assert record.rounds[0].dropped_steps == 1
        assert [u.unit for u in record.units] == [STOP] and robot.executed == []
        return
    assert [u.unit for u in record.units if u.role is Role.GUARD][:2] == [FORWARD, STOP]
    assert robot.executed == [FORWARD]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_the_step_limit_holds(variant: str) -> None:
    endless = ScriptedNavigator((ActionUnit(Kind.FORWARD, 3), ActionUnit(Kind.FORWARD, 2)))
    record, robot = _run(variant, endless, step_limit=37)
    assert record.outcome is Outcome.STEP_LIMIT
    assert 37 - 3 < len(robot.executed) <= 37
    check_timeline(record)


def test_the_default_step_limit_is_500() -> None:
    record, robot = _run("livevln", ScriptedNavigator((ActionUnit(Kind.FORWARD, 3),)),
                         time_limit_s=None)
    assert record.outcome is Outcome.STEP_LIMIT and len(robot.executed) == 498


def test_the_wall_time_limit_halts_mid_unit() -> None:
    record, _ = _run("livevln", ScriptedNavigator((FORWARD,) * 3), time_limit_s=10.0)
    assert record.outcome is Outcome.TIME_LIMIT
    assert record.t_end == pytest.approx(10.0)
    check_timeline(record)


def test_same_seed_same_episode_event_for_event() -> None:
    profile = load_profile("wifi-jitter")
    episode = generate_route(1, 2, PRESETS["navida"])
    a = run_episode("livevln", profile, episode, seed=4)
    b = run_episode("livevln", profile, episode, seed=4)
    c = run_episode("livevln", profile, episode, seed=5)
    assert [r.to_dict() for r in a.record.rounds] == [r.to_dict() for r in b.record.rounds]
    assert a.metrics != c.metrics


def test_route_navigator_plans_after_pending() -> None:
    route = (FORWARD, ActionUnit(Kind.TURN_LEFT, 2), FORWARD, STOP)
    nav = RouteNavigator(route, horizon=2)
    from livevln.ports.navigator import Observation

    req = NavRequest(1, Observation(1, 0.0, 1.5), pending=(ActionUnit(Kind.TURN_LEFT, 2),),
                     progress=0.25)
    assert nav.infer(req).units == (FORWARD, STOP)
    skip = NavRequest(2, Observation(2, 0.0, 2.5))  # half-way through the second turn step
    assert nav.infer(skip).units == (ActionUnit(Kind.TURN_LEFT, 1), FORWARD)
