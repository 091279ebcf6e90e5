"""The verdict that opens the tables: the rule applied to documents built by the real
aggregation from episodes whose metrics are chosen so that each runtime meets one case."""

from __future__ import annotations

from typing import Any

import pytest

from livevln.adapters.timemodel import load_profile
from livevln.deploy.aggregate import summarize
from livevln.eval.tables import format_tables
from livevln.eval.verdict import STALENESS_SLACK, judge, verdict_tables

EPISODES = 8


def episodes(t_wait: float, staleness: float, sr: list[float] | None = None,
             n_request: float = 10.0) -> list[dict[str, Any]]:
    """Episodes of a runtime: t_wait varies a little from one to the next, SR as given."""
    out = []
    for i in range(EPISODES):
        metrics = {"t_wait": t_wait + 0.01 * i, "t_episode": 30.0 + t_wait + 0.01 * i,
                   "staleness": staleness, "n_request": n_request, "eta_wait": 0.1}
        if sr is not None:
            metrics.update(sr=sr[i], spl=0.9 * sr[i], ne=3.0 * (1 - sr[i]), os=sr[i],
                           ndtw=0.8, sdtw=0.8 * sr[i], path_length=9.0)
        out.append({"episode": i, "outcome": "stopped", "metrics": metrics})
    return out


def document(runtimes: dict[str, list[dict[str, Any]]], scenario: str = "world"
             ) -> dict[str, Any]:
    return summarize(load_profile("navida-g1"), {"episodes": EPISODES, "scenario": scenario},
                     runtimes)


ALL = [1.0] * EPISODES
HALF = [1.0, 0.0] * (EPISODES // 2)


@pytest.fixture()
def world_doc() -> dict[str, Any]:
    return document({
        "blocking": episodes(10.0, 2.0, ALL, n_request=8.0),
        "fast-but-lost": episodes(1.0, 1.5, HALF),  # waits least, loses SR in half
        "fast-but-stale": episodes(2.0, 2.0 * (1 + 2 * STALENESS_SLACK), ALL),
        "chosen-one": episodes(3.0, 2.0 * (1 + STALENESS_SLACK / 2), ALL, n_request=12.0),
        "slower": episodes(4.0, 1.0, ALL),
        "no-gain": episodes(11.0, 1.0, ALL),
    })


def test_the_least_waiting_runtime_that_keeps_quality_and_freshness_is_chosen(
        world_doc: dict[str, Any]) -> None:
    found = judge(world_doc)
    assert found.chosen == "chosen-one" and found.task_measured
    assert found.why["fast-but-lost"].startswith("loses SR: -50.0 points")
    assert found.why["fast-but-stale"].startswith("staler: 2.20 s vs 2.00 s")
    assert found.why["slower"] == "keeps quality, waits more: T_wait 4.04 s"
    assert found.why["chosen-one"] == "chosen: waits least, keeps quality"
    assert found.why["no-gain"] == "waits no less: T_wait 11.04 s"
    assert "use chosen-one: it waits least without losing SR/SPL or freshness" in (
        found.headline)


def test_the_verdict_table_shows_the_cut_with_the_paired_interval_and_the_costs(
        world_doc: dict[str, Any]) -> None:
    main, others = verdict_tables(world_doc)
    rows = {row[0]: row[1:] for row in main.rows}
    mine, base = (world_doc["runtimes"][n] for n in ("chosen-one", "blocking"))
    cut = mine["episode_mean"]["t_wait"] / base["episode_mean"]["t_wait"] - 1
    diff, lo, hi = mine["paired_vs_blocking"]["t_wait"]
    assert rows["T_wait s"] == [f"{mine['episode_mean']['t_wait']:.2f}",
                                f"{base['episode_mean']['t_wait']:.2f}",
                                f"{cut:+.0%} ({diff:+.2f} s)", f"[{lo:+.2f}, {hi:+.2f}]"]
    assert rows["requests"][:3] == ["12.00", "8.00", "+4.00"]  # what it costs
    assert rows["staleness s"][:2] == ["2.05", "2.00"]
    assert set(rows) == {"T_wait s", "T_episode s", "SR", "SPL", "staleness s", "requests"}
    assert others.rows[0][0] == "chosen-one"
    assert "paired 95% CI" in others.title and "blocking" not in [r[0] for r in others.rows]
    # It fits 80 columns in one part (tests/test_tables.py: it opens the tables).
    text = format_tables([main, others], "table", 80)
    assert max(len(line) for line in text.splitlines()) <= 80 and "part 1 of" not in text


def test_when_every_runtime_that_waits_less_loses_something_blocking_stays() -> None:
    doc = document({"blocking": episodes(10.0, 2.0, ALL),
                    "lost": episodes(1.0, 1.0, HALF), "stale": episodes(2.0, 5.0, ALL)})
    (only,) = verdict_tables(doc)
    assert judge(doc).chosen is None and "keep blocking" in only.title
    assert {row[0] for row in only.rows} == {"lost", "stale"}


def test_a_field_run_is_judged_on_waiting_and_freshness_alone() -> None:
    doc = document({"blocking": episodes(10.0, 2.0), "livevln": episodes(1.0, 1.9)},
                   scenario="field")
    main, others = verdict_tables(doc)
    assert "measured in real time" in main.title and "SR/SPL" not in main.title
    assert {row[0] for row in main.rows} == {"T_wait s", "T_episode s", "staleness s",
                                             "requests"}
    assert "SR and SPL not measured here" in others.title


def test_without_blocking_there_is_no_verdict() -> None:
    (only,) = verdict_tables(document({"livevln": episodes(1.0, 1.0, ALL)}))
    assert "no verdict: blocking did not run" in only.title
    assert only.rows == [["none", "blocking did not run: nothing to compare with"]]
