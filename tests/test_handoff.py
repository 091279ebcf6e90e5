"""The handoff's dead time (``[motion] handoff_s``): parsing, validation, and what it does to a
round in the virtual driver (waiting, not execution; the native gap kept when it comes out of
the sense time; nothing where a continuous base streams across the boundary)."""

from __future__ import annotations

import tomllib

import pytest

from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import (
    PAPER_PROFILES,
    Profile,
    builtin_profiles,
    parse_profile,
)
from livevln.core.errors import ConfigError, ProfileError
from livevln.eval.runner import EpisodeResult, episodes_for, run_episode
from livevln.motion.chain import MotionMode
from livevln.motion.model import AxisLimits, Controller, MotionModel

H = 0.1


def profile(handoff: float | None, sense: float) -> Profile:
    """A NaVIDA profile with constant latencies, so that every round is exact."""
    text = f"""
name = "handoff-test"
navigator = "navida"
[sense]
distribution = "constant"
median_s = {sense}
[inference]
distribution = "constant"
median_s = 0.3
per_frame_s = 0.05
[units]
relative_noise = 0.0
[motion]
dispatch_s = 0.06
settle_s = 0.08
{"" if handoff is None else f"handoff_s = {handoff}"}
[motion.forward]
max_velocity = 0.357
max_acceleration = 2.2
[motion.turn]
max_velocity = 0.422
max_acceleration = 2.64
"""
    return parse_profile(tomllib.loads(text), "handoff-test.toml")


def test_handoff_parsed_and_defaults_to_zero() -> None:
    assert profile(0.12, 0.1).require_motion().handoff_s == 0.12
    assert profile(None, 0.1).require_motion().handoff_s == 0.0
    assert profile(0.12, 0.1).to_dict()["motion"]["handoff_s"] == 0.12
    assert "handoff_s" not in profile(None, 0.1).to_dict()["motion"]  # reads as before
    for name in PAPER_PROFILES:
        assert load_profile(name).require_motion().handoff_s == pytest.approx(H)


@pytest.mark.parametrize("value, message", [
    ("-0.1", "field 'motion.handoff_s' must be between 0.0 and 10.0, got -0.1"),
    ("'slow'", "field 'motion.handoff_s' must be a number, got 'slow'"),
])
def test_handoff_refused_with_its_name(value: str, message: str) -> None:
    data = tomllib.loads(f"x = {value}")
    good = profile(None, 0.1).to_dict()
    raw = {k: v for k, v in good.items() if k not in ("source", "version", "spikes", "drift",
                                                      "warmup", "outage", "network")}
    raw["units"] = {"relative_noise": 0.0}
    raw["motion"] = {**raw["motion"], "handoff_s": data["x"]}
    with pytest.raises(ProfileError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_profile(raw, "bad.toml")


def test_motion_model_refuses_a_negative_handoff() -> None:
    axis = AxisLimits(0.5, 1.0)
    with pytest.raises(ConfigError, match=r"motion\.handoff_s must be >= 0"):
        MotionModel(Controller.GOAL_POSE, 10.0, 0.0, 0.0, axis, axis, handoff_s=-0.01)


def runs(p: Profile, runtime: str, mode: MotionMode = MotionMode.DISCRETE,
         n: int = 6) -> list[EpisodeResult]:
    return [run_episode(runtime, p, e, 0, mode, carried={}) for e in episodes_for(p, n, 0)]


def test_native_gap_unchanged_when_taken_out_of_sense_time() -> None:
    with_h = runs(profile(H, 0.02), "blocking")
    without = runs(profile(0.0, 0.02 + H), "blocking")
    for a, b in zip(with_h, without, strict=True):
        gaps_a = [r.l_gap for r in a.record.rounds if r.l_gap is not None]
        gaps_b = [r.l_gap for r in b.record.rounds if r.l_gap is not None]
        assert gaps_a[:-1] == pytest.approx(gaps_b[:-1], abs=1e-9)
        for key in ("n_round", "t_execution"):
            assert a.metrics[key] == pytest.approx(b.metrics[key], abs=1e-9)
        last = a.record.units[-1]
        # a round that opens with its STOP ends there: STOP starts nothing, so pays nothing
        stop = H if last.unit.is_stop and a.record.rounds[-1].t_issue == last.t_issue else 0.0
        if not stop:
            assert gaps_a[-1] == pytest.approx(gaps_b[-1], abs=1e-9)
        assert a.metrics["t_wait"] == pytest.approx(b.metrics["t_wait"] - stop, abs=1e-9)


def test_dead_time_is_waiting_at_every_handoff() -> None:
    with_h, without = runs(profile(H, 0.02), "livevln"), runs(profile(0.0, 0.02), "livevln")
    for a, b in zip(with_h, without, strict=True):
        m = a.metrics
        assert m["t_episode"] == pytest.approx(m["t_execution"] + m["t_wait"], abs=1e-9)
        # the units run as long as without it: the dead time is not execution
        assert m["t_execution"] == pytest.approx(b.metrics["t_execution"], abs=1e-9)
        rounds = [r for r in a.record.rounds if r.l_gap is not None and r.t_done is not None
                  and r.t_done > r.t_issue]
        assert rounds and all(r.l_gap >= H - 1e-9 for r in rounds)
        seamless = [r for r in rounds if r.t_recv is not None and r.t_recv <= r.t_empty]
        assert seamless and all(r.l_gap == pytest.approx(H, abs=1e-9) for r in seamless)
        assert m["t_wait"] >= len(rounds) * H - 1e-9


def test_a_continuous_base_streams_across_a_handoff() -> None:
    for result in runs(profile(H, 0.02), "livevln", MotionMode.CONTINUOUS):
        streamed = [r for r in result.record.rounds
                    if r.l_gap is not None and r.t_recv is not None and r.t_empty is not None
                    and r.t_recv < r.t_empty - 1e-9]
        assert streamed and all(r.l_gap == pytest.approx(0.0, abs=1e-9) for r in streamed)
        boot = result.record.rounds[0]
        assert boot.l_gap is not None and boot.l_gap >= H  # from rest: it pays


@pytest.mark.parametrize("name", builtin_profiles())
def test_every_shipped_profile_still_simulates(name: str) -> None:
    p = load_profile(name)
    for result in runs(p, "livevln", n=1):
        assert result.metrics["t_episode"] > 0
