"""Event logs: every round and unit line is final, and a log rebuilds the record's metrics."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import assert_lines_are_final

from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.timemodel import load_profile
from livevln.core import Runtime, make_config
from livevln.core.errors import ConfigError
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord
from livevln.core.variants import PRESETS, VARIANTS
from livevln.drivers.eventlog import EventLog, read_log, record_from_log
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.routes import generate_route


def _logged_episode(variant: str, profile_name: str, index: int, path: Path) -> EpisodeRecord:
    profile = load_profile(profile_name)
    preset = PRESETS[profile.navigator]
    episode = generate_route(0, index, preset)
    log = EventLog(path, {"runtime": variant, "profile": profile.name})
    runtime = Runtime(make_config(variant, preset, profile.duration_prior()))
    record = VirtualDriver(runtime, RouteNavigator(episode.units, preset.horizon), RouteRobot(),
                           profile.for_episode(0, index), log=log).run()
    log.close(record)
    return record


# spiky misses and backs up; navida-g1 merges steps; both end with a STOP guard.
@pytest.mark.parametrize("profile_name", ["navida-g1", "spiky"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_metrics_rebuilt_from_the_log_equal_the_record(variant: str, profile_name: str,
                                                      tmp_path: Path) -> None:
    path = tmp_path / "ep.jsonl"
    record = _logged_episode(variant, profile_name, 7, path)
    contents = read_log(path)
    assert sorted(line["round"] for line in contents.rounds) == [r.round for r in record.rounds]
    assert_lines_are_final(contents, record)
    assert continuity_metrics(record_from_log(contents)) == continuity_metrics(record)


@pytest.mark.parametrize("variant", ["blocking", "livevln", "livevln-jit", "rtc-freeze"])
def test_a_log_cut_anywhere_holds_only_final_lines(variant: str, tmp_path: Path) -> None:
    """A run killed mid-episode: whatever the log holds up to the kill is exact."""
    path = tmp_path / "ep.jsonl"
    record = _logged_episode(variant, "spiky", 3, path)
    lines = path.read_text().splitlines(keepends=True)
    for keep in range(1, len(lines), 3):
        cut = tmp_path / "cut.jsonl"
        cut.write_text("".join(lines[:keep]) + lines[keep][:10])
        contents = read_log(cut)
        assert contents.truncated and contents.summary is None
        assert_lines_are_final(contents, record)
        rebuilt = record_from_log(contents)
        # Counters are what they were at the kill: never ahead of the episode's final ones.
        assert rebuilt.n_miss <= record.n_miss and rebuilt.n_halt <= record.n_halt
        # Units rebuild as a prefix of what ran.
        assert [u.seq for u in rebuilt.units] == list(range(len(rebuilt.units)))


def test_the_log_is_never_written_through_a_link(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("someone's file")
    link = tmp_path / "ep0.jsonl"
    link.symlink_to(victim)
    with pytest.raises(ConfigError, match="is a symbolic link"):
        EventLog(link, {"runtime": "livevln"})
    assert victim.read_text() == "someone's file"
