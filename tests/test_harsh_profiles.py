"""Harsh profiles (issue 12): [warmup], [outage], the new shipped files, and the paper profiles'
draws left as they were."""

from __future__ import annotations

import copy
import json
import math
import random
import re
import statistics
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from livevln.adapters.timemodel import (
    HARSH_PROFILES,
    PAPER_PROFILES,
    ProfileError,
    builtin_profiles,
    load_profile,
    parse_profile,
)
from livevln.adapters.timemodel.profile import Profile, ProfileTiming
from livevln.cli.main import main
from livevln.core.units import ActionUnit, Kind

DOC = Path(__file__).resolve().parents[1] / "docs" / "profiles.md"
NEW = ("shared-gpu", "slow-server", "cold-start", "outage")


def shipped(name: str) -> dict[str, Any]:
    res = resources.files("livevln.adapters.timemodel") / "profiles" / f"{name}.toml"
    return tomllib.loads(res.read_text(encoding="utf-8"))


def with_sections(data: dict[str, Any], **sections: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(data)
    out.update(copy.deepcopy(sections))
    return out


def draws(profile: Profile, n: int = 20, seed: int = 3, episode: int = 5) -> list[float]:
    timing = profile.for_episode(seed, episode)
    return [timing.inference_s(frames=1 + i % 7, units=4, t=2.5 * i) for i in range(n)]


# ---- [warmup] ------------------------------------------------------------------------------


def test_warmup_adds_extra_then_half_then_nothing() -> None:
    base = shipped("navida-g1")  # the same name: the same random streams
    plain = parse_profile(base)
    warm = parse_profile(with_sections(base, warmup={"extra_s": 0.8, "requests": 2}))
    assert (warm.warmup_extra_s, warm.warmup_requests) == (0.8, 2)
    for episode in (0, 1):  # every episode is a fresh session: its own first passes pay
        diffs = [w - p for w, p in zip(draws(warm, 8, episode=episode),
                                       draws(plain, 8, episode=episode), strict=True)]
        assert diffs[0] == pytest.approx(0.8, abs=1e-12)
        assert diffs[1] == pytest.approx(0.4, abs=1e-12)
        assert diffs[2:] == pytest.approx([0.0] * 6, abs=1e-12)


def test_warmup_defaults_to_one_request() -> None:
    base = shipped("navida-g1")
    plain = parse_profile(base)
    warm = parse_profile(with_sections(base, warmup={"extra_s": 1.0}))
    diffs = [w - p for w, p in zip(draws(warm, 4), draws(plain, 4), strict=True)]
    assert diffs == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-12)
    none = parse_profile(with_sections(base, warmup={"extra_s": 1.0, "requests": 0}))
    assert draws(none) == draws(plain)


def test_cold_start_pays_its_warmup_on_the_first_pass_of_each_episode() -> None:
    cold = load_profile("cold-start")
    data = shipped("cold-start")
    del data["warmup"]
    steady = parse_profile(data)
    for episode in range(3):
        diffs = [c - s for c, s in zip(draws(cold, 5, episode=episode),
                                       draws(steady, 5, episode=episode), strict=True)]
        assert diffs == pytest.approx([1.4, 0.0, 0.0, 0.0, 0.0], abs=1e-12)


# ---- [outage] ------------------------------------------------------------------------------


def _first(profile: Profile, t: float) -> float:
    """The first request of a fresh episode, sent at t (the same draw on both profiles)."""
    return profile.for_episode(1, 2).inference_s(frames=2, units=4, t=t)


def test_outage_holds_a_request_in_flight_until_the_link_is_back() -> None:
    base = shipped("navida-g1")
    plain = parse_profile(base)
    cut = parse_profile(with_sections(base, outage={"at_s": 10.0, "duration_s": 3.0}))
    latency = _first(plain, 0.0)  # the first draw: the same whatever t (no drift)
    assert 0.1 < latency < 3.0

    # Sent before the window, the reply would have landed inside it: answered after its end.
    t = 10.0 - latency / 2
    assert t + latency > 10.0
    held = _first(cut, t)
    assert held == pytest.approx((13.0 - t) + latency)
    assert t + held > 13.0

    # Sent inside the window: starts once the link is back.
    assert _first(cut, 11.0) == pytest.approx(2.0 + latency)

    # Sent after the window (its end is open: 13.0 is already after) and well before it.
    assert _first(cut, 13.0) == latency
    assert _first(cut, 20.0) == latency
    t_early = 10.0 - latency - 0.5
    assert t_early + latency < 10.0
    assert _first(cut, t_early) == latency


def test_outage_of_no_duration_changes_nothing() -> None:
    base = shipped("navida-g1")
    plain = parse_profile(base)
    none = parse_profile(with_sections(base, outage={"duration_s": 0.0}))
    assert none.outage_duration_s == 0.0
    assert [_first(none, t) for t in (0.0, 9.9, 10.0, 12.0)] == [_first(plain, 0.0)] * 4


def test_outage_profile_in_the_virtual_driver(tmp_path: Path) -> None:
    """The driver passes the episode time of sending: no reply lands inside the outage, and
    the request in flight when it starts is answered after it, plus its own latency."""
    out = tmp_path / "outage.json"
    assert main(["simulate", "--profiles", "outage", "--runtimes", "blocking,livevln",
                 "--episodes", "4", "--json", str(out), "--no-floor"]) == 0
    doc = json.loads(out.read_text())
    profile = load_profile("outage")
    start, end = profile.outage_at_s, profile.outage_at_s + profile.outage_duration_s
    held = 0
    for runtime in doc["runtimes"].values():
        for episode in runtime["episodes"]:
            for rnd in episode["rounds"]:
                sent, received = rnd["t_send"], rnd["t_recv"]
                if sent is None or received is None:
                    continue
                assert not start < received <= end, (sent, received)
                if sent < start < received:
                    held += 1
                    # it started over: at least the one-frame prefill after the link is back
                    assert received > end + profile.per_frame_s
    assert held >= 1  # the case was exercised


# ---- validation ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sections", "message"),
    [
        ({"warmup": {"extra_s": 1.0, "requests": -1}},
         "field 'warmup.requests' must be between 0"),
        ({"warmup": {"extra_s": 1.0, "requests": 1.5}},
         "field 'warmup.requests' must be a whole number"),
        ({"warmup": {"extra_s": "big"}}, "field 'warmup.extra_s' must be a number"),
        ({"warmup": {"extra_s": -0.5}}, "field 'warmup.extra_s' must be between"),
        ({"warmup": {"extra": 1.0}}, "unknown field(s) 'warmup.extra'"),
        ({"outage": {"at_s": 12.0, "duration_s": "long"}},
         "field 'outage.duration_s' must be a number, got 'long'"),
        ({"outage": {"duration_s": 3.0}}, "field 'outage.at_s' is missing"),
        ({"outage": {"at_s": -1.0, "duration_s": 3.0}}, "field 'outage.at_s' must be between"),
        ({"outage": {"at_s": 12.0, "duration_s": math.nan}},
         "field 'outage.duration_s' must be a finite number"),
        ({"outage": 3.0}, "[outage] must be a table"),
    ],
)
def test_bad_warmup_and_outage_values_name_the_field(sections: dict[str, Any],
                                                     message: str) -> None:
    with pytest.raises(ProfileError) as err:
        parse_profile(with_sections(shipped("navida-g1"), **sections), "my-robot.toml")
    assert str(err.value).startswith("my-robot.toml: ")
    assert message in str(err.value)


# ---- the shipped files ---------------------------------------------------------------------


def _reparse(profile: Profile) -> Profile:
    """to_dict back through parse_profile: what to_dict adds for humans (the source, the unit
    timings a [motion] table implies) is not input."""
    data = profile.to_dict()
    del data["source"]
    if "motion" in data:
        data["units"] = {"relative_noise": data["units"]["relative_noise"]}
    return parse_profile(data, profile.source)


@pytest.mark.parametrize("name", builtin_profiles())
def test_every_shipped_profile_loads_and_round_trips(name: str) -> None:
    profile = load_profile(name)
    assert profile.name == name
    data = profile.to_dict()
    assert data["warmup"] == {"extra_s": profile.warmup_extra_s,
                              "requests": profile.warmup_requests}
    assert data["outage"] == {"at_s": profile.outage_at_s,
                              "duration_s": profile.outage_duration_s}
    assert _reparse(profile) == profile


def test_the_named_sets_are_shipped() -> None:
    names = set(builtin_profiles())
    assert set(PAPER_PROFILES) == {"navida-g1", "streamvln-g1"}
    assert set(HARSH_PROFILES) == {"cloud", "shared-gpu", "slow-server", "cold-start",
                                   "outage", "drift"}
    assert set(PAPER_PROFILES) | set(HARSH_PROFILES) <= names
    assert not set(PAPER_PROFILES) & set(HARSH_PROFILES)
    assert "heavy-tail" not in names  # cloud is the heavy-tailed one
    assert load_profile("cloud").network.kind == "pareto"


@pytest.mark.parametrize("name", NEW)
def test_new_profiles_say_what_they_model_and_that_they_are_simulated(name: str) -> None:
    res = resources.files("livevln.adapters.timemodel") / "profiles" / f"{name}.toml"
    text = res.read_text(encoding="utf-8")
    header = text[:text.index("name = ")]
    assert header.count("\n# ") >= 3 and header.startswith("# ")
    assert "SIMULATED" in header and "not a paper profile" in header
    assert "simulated" in load_profile(name).description


def _navida_draws_like(name: str) -> tuple[Profile, Profile]:
    """A harsh NaVIDA profile and navida-g1 under its name: only the harsh part differs."""
    data = shipped("navida-g1")
    data["name"] = name
    return load_profile(name), parse_profile(data)


def test_shared_gpu_is_navida_g1_plus_a_quarter_of_passes_behind_a_batch() -> None:
    shared, plain = _navida_draws_like("shared-gpu")
    timing, same = shared.for_episode(0, 0), plain.for_episode(0, 0)
    diffs = [timing.inference_s(frames=1, units=2, t=0.0)
             - same.inference_s(frames=1, units=2, t=0.0) for _ in range(4000)]
    assert all(d == pytest.approx(0.0, abs=1e-12) or d == pytest.approx(1.2, abs=1e-12)
               for d in diffs)
    share = sum(d > 0.6 for d in diffs) / len(diffs)
    assert 0.22 < share < 0.28


def test_outage_and_cold_start_are_navida_g1_outside_their_events() -> None:
    for name in ("outage", "cold-start"):
        harsh, plain = _navida_draws_like(name)
        a, b = harsh.for_episode(4, 9), plain.for_episode(4, 9)
        a.inference_s(frames=1, units=2, t=0.0)  # past the warm-up
        b.inference_s(frames=1, units=2, t=0.0)
        for t in (1.0, 5.0, 20.0, 30.0):  # far from the outage window
            assert a.inference_s(frames=3, units=2, t=t) == b.inference_s(frames=3, units=2,
                                                                             t=t)
        assert a.sense_s() == b.sense_s()


def _guards(profile: str, tmp_path: Path) -> list[int]:
    out = tmp_path / f"{profile}.json"
    assert main(["simulate", "--profiles", profile, "--runtimes", "livevln", "--episodes", "8",
                 "--json", str(out)]) == 0
    episodes = json.loads(out.read_text())["runtimes"]["livevln"]["episodes"]
    return [r["guard"] for e in episodes for r in e["rounds"][1:] if r["applied"]]


def test_slow_server_makes_the_paper_runtime_hold_several_units(tmp_path: Path) -> None:
    slow, base = load_profile("slow-server"), load_profile("streamvln-g1")
    assert slow.inference.median_s == pytest.approx(2.5 * base.inference.median_s)
    assert slow.per_frame_s == pytest.approx(2.5 * base.per_frame_s)
    assert (slow.sense, slow.network, slow.motion) == (base.sense, base.network, base.motion)
    guards, paper = _guards("slow-server", tmp_path), _guards("streamvln-g1", tmp_path)
    assert statistics.median(guards) >= 2 and max(guards) <= 3
    assert statistics.median(guards) > statistics.median(paper)


# ---- the paper profiles are untouched ------------------------------------------------------


@pytest.mark.parametrize("name", builtin_profiles())
def test_zero_warmup_and_outage_change_no_draw(name: str) -> None:
    data = shipped(name)
    if "warmup" in data or "outage" in data:
        pytest.skip("has its own warm-up or outage")
    plain = parse_profile(data)
    zero = parse_profile(with_sections(data, warmup={"extra_s": 0.0, "requests": 3},
                                       outage={"duration_s": 0.0}))
    assert draws(plain, 50) == draws(zero, 50)
    a, b = plain.for_episode(3, 5), zero.for_episode(3, 5)
    assert [a.sense_s() for _ in range(10)] == [b.sense_s() for _ in range(10)]
    unit = ActionUnit(Kind.FORWARD, 2)
    assert [a.unit_s(unit) for _ in range(10)] == [b.unit_s(unit) for _ in range(10)]


def test_navida_g1_draws_follow_the_documented_formula() -> None:
    """The first 20 latencies from an independent reading of docs/profiles.md's formula,
    on the same seeded stream: nothing new draws or adds on a paper profile."""
    timing: ProfileTiming = load_profile("navida-g1").for_episode(7, 11)
    rng = random.Random("navida-g1:7:11:latency")
    for i in range(20):
        frames = 1 + i % 12
        network = max(0.0, rng.gauss(0.03, 0.012))
        model = 0.17 * math.exp(rng.gauss(0.0, 0.20))
        expected = network + model + 0.20 * min(frames, 9)
        got = timing.inference_s(frames=frames, units=2, t=3.0 * i)
        assert got == pytest.approx(expected, rel=1e-12)


# ---- docs ----------------------------------------------------------------------------------


def _doc_table() -> dict[str, list[str]]:
    text = DOC.read_text()
    section = text[text.index("## Shipped profiles"):]
    section = section[:section.index("\n## ", 4)]
    rows = {}
    for line in section.splitlines():
        match = re.match(r"\| `([a-z0-9-]+)` \|(.*)\|$", line)
        if match:
            rows[match.group(1)] = [c.strip() for c in match.group(2).split("|")]
    return rows


def test_the_docs_table_lists_every_shipped_profile_with_its_numbers() -> None:
    rows = _doc_table()
    assert set(rows) == set(builtin_profiles())
    for name, (navigator, _what, median, p95, harsh) in rows.items():
        profile = load_profile(name)
        assert navigator == profile.navigator
        assert harsh == ("yes" if name in HARSH_PROFILES else "no"), name
        # median and p95 of sense + l_infer, one frame, t = 0, after the warm-up
        samples = []
        for episode in range(100):
            timing = profile.for_episode(0, episode)
            for _ in range(profile.warmup_requests if profile.warmup_extra_s else 0):
                timing.inference_s(frames=1, units=4, t=0.0)
            samples += [timing.sense_s() + timing.inference_s(frames=1, units=4, t=0.0)
                        for _ in range(100)]
        assert float(median.removesuffix(" s")) == pytest.approx(statistics.median(samples),
                                                                  abs=0.015), name
        p95_drawn = statistics.quantiles(samples, n=20)[-1]
        assert float(p95.removesuffix(" s")) == pytest.approx(p95_drawn, rel=0.05), name


def test_the_format_reference_documents_the_new_fields() -> None:
    text = DOC.read_text()
    fields = text[text.index("## Fields"):text.index("## Worked example")]
    for token in ("`[warmup]`", "`extra_s`", "`requests`", "`[outage]`", "`at_s`",
                  "`duration_s`"):
        assert token in fields
