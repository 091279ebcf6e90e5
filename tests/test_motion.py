"""The motion layer: time-optimal profiles, the chain executor in both modes, motion metrics,
and the [motion] section of profiles."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import parse_profile
from livevln.core.errors import ConfigError, ProfileError
from livevln.core.units import FORWARD, LEFT, ActionUnit, Kind
from livevln.eval.runner import episode_driver, episodes_for, run_episode
from livevln.motion.chain import ChainMotion, MotionMode, Trace
from livevln.motion.model import AxisLimits, Controller, MotionModel
from livevln.motion.profile import (
    Segment,
    end_time,
    plan_to_rest,
    rest_to_rest_s,
    state_at,
    time_at,
)
from livevln.motion.trace import motion_metrics, sample

MODEL = MotionModel(Controller.GOAL_POSE, 10.0, dispatch_s=0.06, settle_s=0.08,
                    forward=AxisLimits(0.5, 1.0), turn=AxisLimits(0.6, 1.0))


def test_rest_to_rest_durations_have_the_closed_forms() -> None:
    # Reaches the velocity limit: d / v + v / a. Does not: 2 sqrt(d / a).
    assert rest_to_rest_s(1.0, 0.5, 1.0) == pytest.approx(1.0 / 0.5 + 0.5 / 1.0)
    assert rest_to_rest_s(0.1, 0.5, 1.0) == pytest.approx(2 * math.sqrt(0.1 / 1.0))


@settings(max_examples=300, deadline=None)
@given(s0=st.floats(0, 2), v0=st.floats(0, 1.5), extra=st.floats(0, 3),
       v_max=st.floats(0.05, 1.5), a_max=st.floats(0.1, 5))
def test_a_plan_to_rest_ends_at_rest_at_the_target(s0: float, v0: float, extra: float,
                                                   v_max: float, a_max: float) -> None:
    target = s0 + extra
    segments = plan_to_rest(0.0, s0, v0, target, v_max, a_max)
    s_end, v_end = state_at(segments, end_time(segments) + 1.0)
    if extra > 1e-9:
        assert s_end == pytest.approx(target, abs=1e-9) and v_end == 0.0
    for seg in segments:
        s, v = seg.at(seg.t1)
        assert v >= -1e-9 and s <= target + 1e-9  # never backwards, never past the end
        if v0 * v0 / (2 * a_max) < extra:  # room to stop at the limit: the limit holds
            assert abs(seg.a) <= a_max + 1e-9 and v <= max(v_max, v0) + 1e-9
    if extra > 1e-6:
        assert time_at(segments, s0 + extra / 2) <= time_at(segments, target)


def test_discrete_units_take_the_models_rest_to_rest_time() -> None:
    chain = ChainMotion(MODEL, MotionMode.DISCRETE)
    for t, unit in ((0.0, ActionUnit(Kind.FORWARD, 3)), (5.0, LEFT)):
        t_done = chain.start(t, unit, committed=(FORWARD, FORWARD))  # ignored: discrete
        assert t_done - t == pytest.approx(MODEL.discrete_s(unit))
        chain.done(t_done)


def _speeds(chain: ChainMotion, t_end: float) -> list[float]:
    return [v for _, v, _ in sample(chain.trace, t_end, 100.0)]


def test_continuous_units_cross_committed_boundaries_at_speed() -> None:
    chain = ChainMotion(MODEL, MotionMode.CONTINUOUS)
    t = 0.0
    ends = []
    for left in range(3, 0, -1):  # three forward units, each with the rest committed
        t = chain.start(t, FORWARD, committed=(FORWARD,) * (left - 1))
        ends.append(t)
        chain.done(t)
    discrete = 3 * MODEL.discrete_s(FORWARD)
    assert t < 0.8 * discrete
    speeds = _speeds(chain, t)
    for boundary in ends[:2]:
        assert speeds[round(boundary * 100)] > 0.3  # not slowed to a stop at the boundary
    assert speeds[-1] == 0.0


def test_continuous_motion_never_passes_the_committed_end() -> None:
    """Nothing committed after the unit: the base plans to rest at its end; a commitment that
    arrives later lets it speed on, one that never comes leaves it stopped there."""
    chain = ChainMotion(MODEL, MotionMode.CONTINUOUS)
    t_done = chain.start(0.0, ActionUnit(Kind.FORWARD, 2), committed=())
    assert t_done == pytest.approx(MODEL.discrete_s(ActionUnit(Kind.FORWARD, 2)))
    later = chain.replan(0.6, committed=(FORWARD,))
    assert later is not None and later < t_done  # no settling at a boundary it now crosses
    chain.done(later)
    t_end = chain.start(later, FORWARD, committed=())
    chain.done(t_end)
    travelled = sum(seg.at(seg.t1)[0] - seg.s0 for kind, seg in chain.trace.pieces)
    assert travelled == pytest.approx(0.75, abs=1e-6)  # exactly what was committed


def test_motion_metrics_count_stops_but_not_the_final_one() -> None:
    trace = Trace([(Kind.FORWARD, Segment(0.0, 1.0, 0.0, 0.5, 0.0)),
                   (Kind.FORWARD, Segment(1.5, 1.0, 0.5, 0.5, 0.0))])  # still 1.0-1.5, then end
    samples = sample(trace, 4.0, 20.0)
    m = motion_metrics(samples, max_v=0.5, max_omega=1.0)
    assert m["n_stop"] == 1.0
    assert m["mean_speed"] == pytest.approx(0.5 * 2.0 / 4.0, abs=0.03)
    assert m["peak_accel"] == pytest.approx(0.5 * 20.0)  # a step in speed, sampled at 20 Hz


@pytest.mark.parametrize("runtime", ["blocking", "livevln", "livevln-fixed", "rtc-freeze",
                                     "lerobot-async"])
def test_continuous_runs_the_same_route_faster_with_fewer_stops(runtime: str) -> None:
    profile = load_profile("spiky")  # StreamVLN timing with latency spikes: misses happen
    for episode in episodes_for(profile, 3, 0):
        discrete = run_episode(runtime, profile, episode, 0, MotionMode.DISCRETE)
        continuous = run_episode(runtime, profile, episode, 0, MotionMode.CONTINUOUS)
        intended = [p for p in episode.primitives if not p.is_stop]
        assert continuous.executed == discrete.executed == intended
        assert continuous.metrics["t_execution"] < discrete.metrics["t_execution"]
        assert continuous.metrics["n_stop"] <= discrete.metrics["n_stop"]
        m = continuous.metrics
        assert m["t_episode"] == pytest.approx(m["t_execution"] + m["t_wait"])
        # A commitment never shrinks, so the base never brakes harder than its limit.
        assert m["peak_accel"] <= profile.require_motion().forward.max_acceleration + 1e-6


def _with_motion(extra: str) -> dict[str, object]:
    import tomllib

    return tomllib.loads('''
name = "m"
navigator = "streamvln"
[sense]
distribution = "constant"
median_s = 0.1
[inference]
distribution = "constant"
median_s = 0.3
[units]
relative_noise = 0.0
[motion]
dispatch_s = 0.05
[motion.forward]
max_velocity = 0.5
max_acceleration = 1.0
''' + extra)


def test_a_profile_with_motion_derives_its_unit_durations() -> None:
    profile = parse_profile(_with_motion("[motion.turn]\nmax_velocity = 0.6\n"
                                         "max_acceleration = 1.0\n"), "m.toml")
    assert profile.motion is not None and profile.motion.controller is Controller.GOAL_POSE
    one = profile.for_episode(0, 0).unit_s(FORWARD)
    assert one == pytest.approx(profile.motion.discrete_s(FORWARD))
    prior = profile.duration_prior()
    assert prior.forward_overhead_s + prior.forward_per_step_s == pytest.approx(one)


@pytest.mark.parametrize(("extra", "message"), [
    ("", "field 'motion.turn' is missing"),
    ("[motion.turn]\nmax_velocity = 0.6\nmax_acceleration = 0\n",
     "field 'motion.turn.max_acceleration' must be between"),
    ("[motion.turn]\nmax_velocity = 0.6\nmax_acceleration = 1.0\n[units.forward]\n"
     "per_step_s = 1.0\n", "field 'units.forward' must not be given with [motion]"),
])
def test_a_bad_motion_section_names_the_field(extra: str, message: str) -> None:
    with pytest.raises(ProfileError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_profile(_with_motion(extra), "m.toml")


def test_continuous_motion_needs_a_motion_model() -> None:
    profile = parse_profile({
        "name": "old", "navigator": "navida",
        "sense": {"distribution": "constant", "median_s": 0.1},
        "inference": {"distribution": "constant", "median_s": 0.3},
        "units": {"forward": {"per_step_s": 1.0}, "turn": {"per_step_s": 1.0}}}, "old.toml")
    episode = episodes_for(profile, 1, 0)[0]
    with pytest.raises(ProfileError, match="continuous motion needs a \\[motion\\] section"):
        run_episode("livevln", profile, episode, 0, MotionMode.CONTINUOUS)


def test_a_blended_forward_unit_ends_as_it_starts_braking_into_a_committed_turn() -> None:
    blend = dataclasses.replace(MODEL, blend_turns=True)
    plain_done = ChainMotion(MODEL, MotionMode.CONTINUOUS).start(0.0, FORWARD, (LEFT,))
    chain = ChainMotion(blend, MotionMode.CONTINUOUS)
    t_done = chain.start(0.0, FORWARD, (LEFT,))
    assert t_done == pytest.approx(plain_done - MODEL.forward.braking_s, abs=0.02)
    chain.done(t_done)
    t_turn = chain.start(t_done, LEFT, ())  # no dispatch: the stream goes on
    chain.done(t_turn)
    rows = sample(chain.trace, t_turn, 100.0)
    assert any(v > 0.05 and w > 0.05 for _, v, w in rows)  # braking while turning
    travelled = sum(seg.at(seg.t1)[0] - seg.s0 for kind, seg in chain.trace.pieces
                    if kind is Kind.FORWARD)
    assert travelled == pytest.approx(0.25, abs=1e-6)  # the unit's whole distance, no more
    # Without a committed turn after it, nothing blends.
    assert ChainMotion(blend, MotionMode.CONTINUOUS).start(0.0, FORWARD, ()) == pytest.approx(
        MODEL.discrete_s(FORWARD))


def test_resampling_keeps_the_ends_and_spaces_points_by_arc_length() -> None:
    from livevln.motion.trace import resample

    dense = [(0.01 * k, 0.0) for k in range(61)] + [(0.6, 0.01 * k) for k in range(1, 31)]
    points = resample(dense, 0.25)
    assert points[0] == (0.0, 0.0) and points[-1] == (0.6, 0.3)
    assert points[1:4] == [pytest.approx((0.25, 0.0)), pytest.approx((0.5, 0.0)),
                           pytest.approx((0.6, 0.15))]  # around the corner, 0.25 m of path
    assert len(points) == 5


@pytest.mark.parametrize("name", ["navida-g1", "streamvln-g1"])
def test_actuation_noise_slows_a_base_but_never_speeds_it_past_its_cap(name: str) -> None:
    """A limit is a limit: every drawn run reaches at most its axis's max_velocity (so no unit
    is faster than the noiseless one), and the noise still varies the durations."""
    profile = load_profile(name)
    motion = profile.require_motion()
    assert profile.relative_noise > 0
    # Units long enough to reach the limit (a short one never does, and noise on the cap
    # leaves it alone).
    for unit in (ActionUnit(Kind.FORWARD, 3), ActionUnit(Kind.TURN_LEFT, 3)):
        timing = profile.for_episode(0, 0)
        nominal = motion.discrete_s(unit)
        drawn = [timing.unit_s(unit) for _ in range(2000)]
        assert min(drawn) >= nominal - 1e-12
        assert max(drawn) > nominal * 1.01  # the slow tail is there
        assert 0.4 < sum(d > nominal + 1e-12 for d in drawn) / len(drawn) < 0.6
        assert len({round(d, 9) for d in drawn}) > 500  # each slowed run by its own draw
    runs = 0
    for mode in MotionMode:
        for episode in episodes_for(profile, 3, 0):
            driver, _, chain = episode_driver("livevln", profile, episode, 0, mode)
            driver.run()
            assert chain is not None
            for kind, seg in chain.trace.pieces:
                runs += 1
                cap = motion.limits(kind).max_velocity
                assert max(abs(seg.v0), abs(seg.v0 + seg.a * seg.duration)) <= cap + 1e-9
    assert runs > 50


def test_a_speed_factor_above_one_is_capped_at_the_limit() -> None:
    unit = ActionUnit(Kind.FORWARD, 3)
    assert MODEL.discrete_s(unit, 1.3) == MODEL.discrete_s(unit)
    assert MODEL.discrete_s(unit, 0.8) > MODEL.discrete_s(unit)
    chain = ChainMotion(MODEL, MotionMode.CONTINUOUS, speed_factor=lambda: 1.5)
    t_done = chain.start(0.0, unit, committed=())
    assert t_done == pytest.approx(MODEL.discrete_s(unit))
    with pytest.raises(ConfigError, match="speed factor"):
        MODEL.discrete_s(unit, 0.0)
