"""Motion freshness: how far the robot was commanded to move between an observation's capture
and the start of the unit planned from it (staleness_m, staleness_deg)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livevln.core.events import Outcome, Role
from livevln.core.metrics import CONTINUITY_METRICS, continuity_metrics, motion_staleness
from livevln.core.records import EpisodeRecord, UnitRecord
from livevln.core.units import ActionUnit, Kind, StepSizes


def unit(seq: int, kind: Kind, steps: int, t_issue: float, t_done: float | None,
         t_obs: float, source_round: int = 0) -> UnitRecord:
    return UnitRecord(seq, ActionUnit(kind, steps), Role.GUARD, source_round, t_issue, t_obs,
                      t_done)


def record(*units: UnitRecord, t_end: float = 10.0) -> EpisodeRecord:
    return EpisodeRecord("hand-built", t_start=0.0, t_end=t_end, outcome=Outcome.STOPPED,
                         units=list(units))


def test_the_new_metrics_are_continuity_metrics() -> None:
    assert {"staleness", "staleness_m", "staleness_deg"} <= set(CONTINUITY_METRICS)


def test_hand_built_episode() -> None:
    # Round 0 observed at t=0 answers "forward 2 steps" (t=0..2) and "turn 1 step" (t=2..3);
    # round 1, observed at t=1, gives the unit issued at t=3.
    rec = record(unit(0, Kind.FORWARD, 2, 0.0, 2.0, 0.0),
                 unit(1, Kind.TURN_LEFT, 1, 2.0, 3.0, 0.0),
                 unit(2, Kind.FORWARD, 1, 3.0, 4.0, 1.0, source_round=1))
    # Unit 0: observed at its own start, nothing moved in [0, 0].
    # Unit 1: in [0, 2] the whole 2-step forward unit ran: 2 x 0.25 m = 0.5 m, no turn.
    # Unit 2: in [1, 3] half of the forward unit (t=1..2 of 0..2): 0.25 m, and the whole
    #         1-step turn (t=2..3): 15 degrees.
    per_unit_m = [0.0, 0.5, 0.25]
    per_unit_deg = [0.0, 0.0, 15.0]
    m = continuity_metrics(rec)
    assert m["staleness_m"] == pytest.approx(sum(per_unit_m) / 3)  # 0.25
    assert m["staleness_m"] == pytest.approx(0.25)
    assert m["staleness_deg"] == pytest.approx(sum(per_unit_deg) / 3)  # 5 degrees
    assert m["staleness"] == pytest.approx((0.0 + 2.0 + 2.0) / 3)  # seconds, as before
    # Other step sizes scale the commanded motion, nothing else.
    metres, degrees = motion_staleness(rec, StepSizes(forward_m=0.5, turn_deg=30.0))
    assert (metres, degrees) == pytest.approx((0.5, 10.0))


def test_partial_overlaps_at_both_ends_and_an_unfinished_unit() -> None:
    rec = record(unit(0, Kind.FORWARD, 3, 0.0, 3.0, 0.0),
                 unit(1, Kind.TURN_RIGHT, 2, 3.0, 5.0, 0.0),
                 unit(2, Kind.FORWARD, 1, 5.0, None, 4.0, source_round=1),  # never finished
                 unit(3, Kind.STOP, 0, 6.0, 6.0, 5.5, source_round=2))
    # Unit 0: 0.  Unit 1: [0, 3], the whole forward unit, 0.75 m.
    # Unit 2: [4, 5], half of the 2-step right turn (t=3..5): 15 degrees (right turns count
    #         like left ones: degrees turned, not a heading).
    # Unit 3: [5.5, 6], only unit 2 ran then, and with no t_done it counts as not moved.
    m = continuity_metrics(rec)
    assert m["staleness_m"] == pytest.approx((0.0 + 0.75 + 0.0 + 0.0) / 4)
    assert m["staleness_deg"] == pytest.approx((0.0 + 0.0 + 15.0 + 0.0) / 4)


def test_an_episode_without_units_has_no_motion_staleness() -> None:
    m = continuity_metrics(record(t_end=1.0))
    assert m["staleness_m"] == 0.0 and m["staleness_deg"] == 0.0


def test_a_real_blocking_run_moves_nothing_between_sensing_and_its_first_unit() -> None:
    from livevln.adapters.timemodel import load_profile
    from livevln.core.variants import PRESETS
    from livevln.eval.routes import generate_route
    from livevln.eval.runner import run_episode

    profile = load_profile("navida-g1")
    episode = generate_route(0, 0, PRESETS[profile.navigator])
    result = run_episode("blocking-more-rounds", profile, episode, 0)
    # One unit per round, sensed after the previous unit ended: nothing ran in between.
    assert result.metrics["staleness_m"] == 0.0 and result.metrics["staleness_deg"] == 0.0
    assert result.metrics["staleness"] > 0.0  # it still waited for the reply


# ---- property-style: random timelines ----------------------------------------------------

KINDS = (Kind.FORWARD, Kind.TURN_LEFT, Kind.TURN_RIGHT, Kind.STOP)
units_drawn = st.lists(
    st.tuples(st.sampled_from(KINDS), st.integers(1, 3), st.floats(0.0, 3.0),
              st.floats(0.0, 2.0), st.floats(0.0, 1.0), st.booleans()),
    max_size=25)


def timeline(drawn: list[tuple[Kind, int, float, float, float, bool]], own_start: bool
             ) -> EpisodeRecord:
    """Units one after another (a gap before each); each observed ``lag`` of the time since
    the episode start before its start, or at its own start; the last may be unfinished."""
    units, now = [], 0.0
    for seq, (kind, steps, duration, gap, lag, unfinished) in enumerate(drawn):
        start = now + gap
        done = None if unfinished and seq == len(drawn) - 1 else start + duration
        obs = start if own_start else start * (1.0 - lag)
        units.append(unit(seq, kind, steps, start, done, obs))
        now = start + duration
    return record(*units, t_end=now + 1.0)


@settings(max_examples=200, deadline=None)
@given(units_drawn)
def test_no_motion_staleness_when_every_unit_is_observed_at_its_own_start(
        drawn: list[tuple[Kind, int, float, float, float, bool]]) -> None:
    m = continuity_metrics(timeline(drawn, own_start=True))
    assert m["staleness_m"] == 0.0 and m["staleness_deg"] == 0.0


def brute_force(rec: EpisodeRecord) -> tuple[float, float]:
    """The definition, unit by unit and without the sorted scan: the prorated overlap of
    every finished unit with every [t_obs, t_issue]."""
    per_unit = []
    for u in rec.units:
        metres = degrees = 0.0
        for v in rec.units:
            if v.t_done is None or v.unit.is_stop or u.t_issue <= u.t_obs:
                continue
            if v.t_done > v.t_issue:
                share = max(0.0, min(u.t_issue, v.t_done) - max(u.t_obs, v.t_issue)) / (
                    v.t_done - v.t_issue)
            else:
                share = 1.0 if u.t_obs <= v.t_issue < u.t_issue else 0.0
            if v.unit.kind is Kind.FORWARD:
                metres += share * v.unit.steps * 0.25
            else:
                degrees += share * v.unit.steps * 15.0
        per_unit.append((metres, degrees))
    if not per_unit:
        return 0.0, 0.0
    return (sum(m for m, _ in per_unit) / len(per_unit),
            sum(d for _, d in per_unit) / len(per_unit))


@settings(max_examples=200, deadline=None)
@given(units_drawn)
def test_motion_staleness_matches_its_definition(
        drawn: list[tuple[Kind, int, float, float, float, bool]]) -> None:
    rec = timeline(drawn, own_start=False)
    metres, degrees = motion_staleness(rec)
    want_m, want_deg = brute_force(rec)
    assert metres == pytest.approx(want_m, abs=1e-9)
    assert degrees == pytest.approx(want_deg, abs=1e-9)
    total_m = sum(u.unit.magnitude() for u in rec.units if u.unit.kind is Kind.FORWARD)
    assert 0.0 <= metres <= total_m + 1e-9
