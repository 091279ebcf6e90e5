"""Evaluation memory that stays flat: episodes streamed to a spool on disk give the same
documents, JSON and tables as the episodes held in memory, and what a run keeps in memory grows
by a row of metrics per episode, not by its records (issue 24, item 4)."""

from __future__ import annotations

import gc
import json
import math
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from livevln.adapters.timemodel.profile import load_profile
from livevln.deploy import aggregate
from livevln.deploy.aggregate import MetricTable, bootstrap_ci, document, summarize
from livevln.deploy.motion import Carried
from livevln.eval.bench import metric_columns, write_run
from livevln.eval.runner import episodes_for, run_episode
from livevln.eval.simulate import (
    SimulateConfig,
    documents_json,
    simulate_profile,
    write_documents,
)
from livevln.eval.spool import EpisodeSpool, SpooledEpisodes, iter_json
from livevln.eval.tables import format_tables, tables_for

RUNTIMES = ("blocking", "livevln", "lerobot-async")


def materialized(obj: Any) -> Any:
    """``obj`` with every spooled list read into a list (what the documents were before)."""
    if isinstance(obj, SpooledEpisodes):
        return list(obj)
    if isinstance(obj, dict):
        return {k: materialized(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(materialized(v) for v in obj)
    return obj


def as_json(obj: Any) -> Any:
    """What JSON keeps of ``obj`` (tuples as lists)."""
    return json.loads(json.dumps(obj))


def in_memory(profile_name: str, config: SimulateConfig) -> dict[str, Any]:
    """The document as simulate made it before the spool: every entry in a list, summarized."""
    profile = load_profile(profile_name)
    routes = episodes_for(profile, config.episodes, config.seed, config.lengths)
    carried: Carried = {}
    entries = {name: [run_episode(name, profile, r, config.seed, config.motion,
                                  carried=carried).to_dict() for r in routes]
               for name in config.runtimes}
    settings = {"runtimes": list(config.runtimes), "episodes": config.episodes,
                "seed": config.seed, "lengths": config.lengths, "scenario": "timing-only",
                "motion": config.motion.value}
    return summarize(profile, settings, entries)


@pytest.fixture(scope="module")
def pair() -> tuple[dict[str, Any], dict[str, Any]]:
    config = SimulateConfig(RUNTIMES, episodes=6, seed=4)
    return simulate_profile(load_profile("spiky"), config), in_memory("spiky", config)


def test_streamed_document_equals_the_in_memory_one(
        pair: tuple[dict[str, Any], dict[str, Any]]) -> None:
    streamed, held = pair
    for entry in streamed["runtimes"].values():
        assert isinstance(entry["episodes"], SpooledEpisodes)
        assert len(entry["episodes"]) == 6
    assert as_json(materialized(streamed)) == as_json(held)


def test_streamed_json_and_tables_are_the_same_text(
        pair: tuple[dict[str, Any], dict[str, Any]], tmp_path: Path) -> None:
    streamed, held = pair
    for docs in ([streamed], [streamed, streamed]):
        expected = json.dumps(docs[0] if len(docs) == 1 else docs, indent=1, default=list)
        expected_held = json.dumps(held if len(docs) == 1 else [held, held], indent=1)
        assert documents_json(docs) == expected == expected_held
        write_documents(tmp_path / "sim.json", docs)
        assert (tmp_path / "sim.json").read_text() == expected
    assert "".join(iter_json(streamed)) == json.dumps(held)
    for fmt in ("table", "json", "csv", "markdown"):
        assert format_tables(tables_for(streamed), fmt, 120) == \
            format_tables(tables_for(held), fmt, 120)


def test_records_read_back_from_the_spool_equal_what_was_written() -> None:
    profile = load_profile("navida-g1")
    entries = [run_episode("livevln", profile, r, 0).to_dict()
               for r in episodes_for(profile, 3, 0)]
    spool = EpisodeSpool()
    offsets = [spool.append(e) for e in entries]
    episodes = SpooledEpisodes(spool, offsets)
    assert [spool.read(o) for o in offsets] == as_json(entries) == list(episodes)
    assert episodes == as_json(entries) and episodes[1] == as_json(entries[1])
    assert episodes[1:] == as_json(entries[1:]) and len(episodes) == 3
    assert [json.loads(line) for line in episodes.lines()] == as_json(entries)
    episodes[0]["rounds"].clear()  # a read is a fresh copy
    assert episodes[0]["rounds"] == as_json(entries[0]["rounds"])
    spool.close()


def test_spooled_lists_are_written_as_json_dumps_writes_them() -> None:
    spool = EpisodeSpool()
    odd = [{"episode": 0, "metrics": {"t": 1.5, "n": float("nan")}, "s": "a\nb \u00e9 \x00"},
           {"episode": 1, "metrics": {}, "rounds": [[1, (2, 3)], {}], "x": -0.0}]
    full = SpooledEpisodes(spool, [spool.append(e) for e in odd])
    empty = SpooledEpisodes(spool, [])
    doc = {"a": [{"episodes": full, "k": (1, 2)}, {"episodes": empty}], "b": full}
    plain = {"a": [{"episodes": odd, "k": (1, 2)}, {"episodes": []}], "b": odd}
    for indent in (None, 1, 2):
        assert "".join(iter_json(doc, indent)) == json.dumps(plain, indent=indent)
    assert "".join(iter_json(full, 1)) == json.dumps(odd, indent=1)


def test_bench_files_of_a_spooled_document_are_those_of_a_held_one(tmp_path: Path) -> None:
    profile = load_profile("navida-g1")
    entries = {name: [{"episode": i, "episode_id": f"e{i}", "outcome": "stopped",
                       "metrics": {"t_wait": 0.5 * i + len(name), "t_episode": 9.0 + i,
                                   "eta_wait": 0.1, "n_round": 3.0, "n_pause": 1.0,
                                   **({"path_deviation": 0.2} if i == 1 else {})},
                       "rounds": [{"round": 0, "l_gap": 0.25}]} for i in (2, 0, 1)]
               for name in ("blocking", "livevln")}
    held = summarize(profile, {"episodes": 3}, {n: sorted(e, key=lambda x: x["episode"])
                                                for n, e in entries.items()})
    spool = EpisodeSpool()
    tables: dict[str, MetricTable] = {}
    spooled: dict[str, SpooledEpisodes] = {}
    for name, eps in entries.items():  # added out of order, as a pool's results come
        table = tables[name] = MetricTable()
        at = {}
        for e in eps:
            at[e["episode"]] = spool.append(e)
            table.add(e["episode"], e)
        spooled[name] = SpooledEpisodes(spool, (at[i] for i in sorted(at)), table.names)
    streamed = document(profile, {"episodes": 3}, tables, spooled)
    assert as_json(materialized(streamed)) == as_json(held)
    assert metric_columns({"p": streamed}) == metric_columns({"p": held})
    write_run(tmp_path / "a", {"p": streamed}, {"wall_s": 1.0}, {"command": "t"})
    write_run(tmp_path / "b", {"p": held}, {"wall_s": 1.0}, {"command": "t"})
    for name in ("p.json", "episodes.csv", "manifest.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_bootstrap_in_blocks_draws_what_one_draw_did(monkeypatch: pytest.MonkeyPatch) -> None:
    """The old interval: one (n_boot, n) array of indices; now blocks of rows, the same."""
    def one_draw(values: list[float], n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
        data = np.asarray([v if math.isfinite(v) else 0.0 for v in values], dtype=float)
        idx = np.random.default_rng(seed).integers(0, data.size, size=(n_boot, data.size))
        lo, hi = np.quantile(data[idx].mean(axis=1), [0.025, 0.975])
        return (float(lo), float(hi))

    values = [float(v) for v in np.random.default_rng(3).exponential(2.0, size=301)]
    values[5] = float("inf")
    expected = one_draw(values)
    for block in (1, 999, 301 * 7, 1 << 18):
        monkeypatch.setattr(aggregate, "BOOT_BLOCK", block)
        assert bootstrap_ci(values) == expected


def _retained_and_peak(episodes: int) -> tuple[int, int, dict[str, Any]]:
    config = SimulateConfig(("blocking", "livevln"), episodes=episodes, seed=1)
    profile = load_profile("navida-g1")
    simulate_profile(profile, SimulateConfig(("blocking", "livevln"), episodes=40, seed=1))  # warm
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        doc = simulate_profile(profile, config)
        gc.collect()  # cycles among an episode's records, already unreachable
        retained, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return retained - before, peak - before, doc


def test_memory_does_not_grow_with_the_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    """An invariant, not a wall-clock or RSS figure (robust on a loaded machine): what a
    simulate run keeps grows by an offset per runtime-episode, and its peak by under 4 kB (a
    metrics row, the route's units), where the episodes held in memory kept about 20 kB each
    and the bootstrap's resamples took 32 kB more. The bootstrap's scratch is capped by
    BOOT_BLOCK (2 MiB; made small here, so that both runs are past the cap)."""
    monkeypatch.setattr(aggregate, "BOOT_BLOCK", 4096)
    small_kept, small_peak, _ = _retained_and_peak(20)
    large_kept, large_peak, doc = _retained_and_peak(100)
    more = 2 * (100 - 20)  # runtime-episodes
    assert (large_kept - small_kept) / more < 500  # an offset each (the metrics are dropped)
    assert (large_peak - small_peak) / more < 4000  # the metrics row, the route's units
    entry = doc["runtimes"]["livevln"]
    assert isinstance(entry["episodes"], SpooledEpisodes) and len(entry["episodes"]) == 100
    assert entry["episodes"].spool.size > 100 * 2 * 4000  # the records are on disk instead


def test_bench_tasks_here_write_their_entries_to_files_that_are_read_and_removed(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A task run on this machine writes each entry to its file as it is done and sends back
    metrics and outcomes only; the run's documents read the entries from the spool, equal to
    what the task returns whole (a Ray task's way), and no task file is left behind."""
    pytest.importorskip("mujoco")
    import tempfile

    from livevln.eval import bench
    from livevln.eval.bench import BenchConfig, run_bench

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    config = BenchConfig(runtimes=("blocking", "livevln-adaptive"), profiles=("navida-g1",),
                         episodes=2)
    docs, _ = run_bench(config)
    entry = docs["navida-g1"]["runtimes"]["livevln-adaptive"]
    assert isinstance(entry["episodes"], SpooledEpisodes) and len(entry["episodes"]) == 2
    assert list(tmp_path.iterdir()) == []  # the tasks' folder and files are gone
    whole = {}
    for task in bench._tasks(config, [load_profile("navida-g1")],
                             bench.load_episodes(config.split)[:2]):
        for index, out in bench._task(task)[1]:
            for name, e in out.items():
                whole[(name, index)] = e
    for name in config.runtimes:
        got = list(docs["navida-g1"]["runtimes"][name]["episodes"])
        assert got == as_json([whole[(name, i)] for i in range(2)])
