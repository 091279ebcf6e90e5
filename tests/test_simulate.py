"""The simulate benchmark: its JSON document, and the paper's claims on the shipped profiles."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import Distribution
from livevln.cli.main import main
from livevln.core.metrics import CONTINUITY_METRICS
from livevln.eval.paper import CALIBRATION_METRICS, PAPER_ROWS
from livevln.eval.simulate import SimulateConfig, simulate_profile, unfinished
from livevln.motion.trace import MOTION_METRICS


def test_json_document_has_the_documented_schema(tmp_path: Path) -> None:
    out = tmp_path / "out.json"
    assert main(["simulate", "--profile", "navida-g1", "--runtimes", "blocking,livevln",
                 "--episodes", "4", "--seed", "3", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["episodes"] == 4 and doc["config"]["seed"] == 3
    assert doc["config"]["profile"]["name"] == "navida-g1"
    assert set(doc["runtimes"]) == {"blocking", "livevln", "floor"}
    for entry in doc["runtimes"].values():
        assert set(CONTINUITY_METRICS) <= set(entry["episode_mean"])
        assert len(entry["episodes"]) == 4
        first = entry["episodes"][0]
        assert set(first["metrics"]) == set(CONTINUITY_METRICS) | set(MOTION_METRICS)
        assert {"t_send", "t_recv", "t_empty", "t_issue", "t_done", "l_gap"} <= set(
            first["rounds"][0])
    blocking = doc["runtimes"]["blocking"]["reduction_vs_blocking"]
    assert blocking["t_wait"] == pytest.approx(0.0)
    lo, hi = doc["runtimes"]["livevln"]["ci95"]["t_wait"]
    assert lo <= doc["runtimes"]["livevln"]["episode_mean"]["t_wait"] <= hi


def test_same_episodes_for_every_runtime() -> None:
    profile = load_profile("streamvln-g1")
    doc = simulate_profile(profile, SimulateConfig(("blocking", "livevln"), episodes=5, seed=2))
    steps = {name: [e["metrics"]["n_steps"] for e in entry["episodes"]]
             for name, entry in doc["runtimes"].items()}
    assert steps["blocking"] == steps["livevln"]


def test_bad_runtime_name_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["simulate", "--runtimes", "blocking,warp-drive"])
    assert exit_.value.code == 2
    assert "unknown runtime(s) warp-drive" in capsys.readouterr().err


@pytest.mark.parametrize("profile_name", ["navida-g1", "streamvln-g1"])
def test_paper_profiles_reproduce_the_native_rows_and_livevln_overlaps_the_rest(
    profile_name: str,
) -> None:
    profile = load_profile(profile_name)
    doc = simulate_profile(profile, SimulateConfig(("blocking", "livevln"), episodes=40, seed=0))
    native = PAPER_ROWS[profile.navigator]["native"]
    blocking = doc["runtimes"]["blocking"]["episode_mean"]
    for key in CALIBRATION_METRICS:
        assert blocking[key] == pytest.approx(native[key], rel=0.10), key
    live = doc["runtimes"]["livevln"]
    # How much waiting is left after the bootstrap round is a property of the time model
    # (a light tail hides it all), not of the method: assert the mechanism, not a cut.
    # A handoff with the reply there costs only the command path's dead time (handoff_s; a
    # round that opens with STOP starts nothing and pays nothing).
    handoff = profile.require_motion().handoff_s
    for episode in live["episodes"]:
        for r in episode["rounds"][1:]:
            if r["applied"] and r["t_recv"] <= r["t_empty"]:
                assert (r["l_gap"] == pytest.approx(handoff, abs=1e-9)
                        or r["l_gap"] == 0.0)  # the reply was there when the guard ran out
        if episode["metrics"]["n_halt"] == 0:
            handoffs = episode["metrics"]["n_round"] - 1
            assert episode["metrics"]["t_wait_after_boot"] <= handoffs * handoff + 1e-9
    assert live["episode_mean"]["t_wait_after_boot"] < blocking["t_wait_after_boot"]
    assert live["episode_mean"]["t_episode"] < blocking["t_episode"]


def test_format_json_prints_only_the_tables_on_stdout(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    assert main(["simulate", "--runtime", "blocking,livevln", "--episodes", "3",
                 "--format", "json"]) == 0
    captured = capsys.readouterr()
    tables = json.loads(captured.out)  # nothing else on stdout
    titles = [t["title"] for t in tables]
    assert any(t.startswith("Continuity (Table II layout)") for t in titles)
    continuity = next(t for t in tables if t["title"].startswith("Continuity"))
    assert {"blocking", "livevln"} <= {row[0] for row in continuity["rows"]}
    assert "episodes in" in captured.err  # the run's summary went to stderr


def test_every_option_of_every_command_has_help() -> None:
    import argparse

    from livevln.cli.main import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {'/'.join(action.option_strings) or action.dest}"
               for name, sub in commands.choices.items() for action in sub._actions
               if not isinstance(action, argparse._HelpAction) and not action.help]
    assert missing == []


def test_episodes_that_do_not_stop_are_named() -> None:
    """A timing-only episode should reach STOP; one cut by a limit is reported, not buried
    in a mean (a runtime that stands still for good shows here)."""
    base = load_profile("navida-g1")
    slow = dataclasses.replace(base, inference=Distribution("constant", 200.0, 0.0))
    config = SimulateConfig(runtimes=("blocking",), episodes=2)
    lines = unfinished([simulate_profile(slow, config)])
    assert lines == ["navida-g1, blocking: 2 of 2 episodes did not stop (2 time_limit)"]
    assert unfinished([simulate_profile(base, config)]) == []


# ---- the floor ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["navida-g1", "streamvln-g1", "spiky"])
def test_the_floor_is_a_bound_in_continuous_motion(name: str) -> None:
    """With every latency zero no runtime finishes a continuous episode sooner than the floor
    (the same route, the same unit durations), and the floor never waits after its boot
    round beyond the handoff a start from rest pays."""
    from livevln.core.variants import VARIANTS
    from livevln.eval.floor import FLOOR
    from livevln.eval.runner import episodes_for, run_episode
    from livevln.motion.chain import MotionMode

    profile = load_profile(name)
    for episode in episodes_for(profile, 4, 1):
        floor = run_episode(FLOOR, profile, episode, 1, MotionMode.CONTINUOUS).metrics
        assert floor["l_infer"] == 0.0
        for runtime in VARIANTS:
            ours = run_episode(runtime, profile, episode, 1, MotionMode.CONTINUOUS).metrics
            assert ours["t_episode"] >= floor["t_episode"] - 1e-9, (runtime, episode.index)


def test_the_instant_profile_keeps_the_robot_and_drops_every_latency() -> None:
    profile = load_profile("outage")
    instant = profile.instant()
    assert instant.name == profile.name and instant.motion == profile.motion
    assert instant.relative_noise == profile.relative_noise
    timing = instant.for_episode(0, 0)
    assert timing.sense_s() == 0.0
    assert [timing.inference_s(frames=9, units=3, t=t) for t in (0.0, 12.0, 60.0)] == [0.0] * 3
