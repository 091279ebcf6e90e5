"""Benchmark aggregation: means over episodes, bootstrap intervals, reductions against blocking."""

from __future__ import annotations

import math
import platform
import sys
from array import array
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from livevln import __version__
from livevln.adapters.timemodel.profile import Profile

REDUCTION_METRICS = ("t_wait", "t_wait_after_boot", "t_episode", "eta_wait", "n_pause",
                     "n_pause_after_boot")
CI_METRICS = ("t_wait", "t_wait_after_boot", "t_episode", "eta_wait", "n_pause",
              "sr", "spl", "ndtw", "ne", "os")


BOOT_BLOCK = 1 << 18
"""How many resampled indices ``bootstrap_ci`` holds at once (2 MiB of them, and of values)."""


def mean_of(values: Sequence[float]) -> float:
    """Mean where a NaN or inf counts as 0 (the VLN-CE convention)."""
    clean = [v if math.isfinite(v) else 0.0 for v in values]
    return float(sum(clean) / len(clean)) if clean else 0.0


def bootstrap_ci(
    values: Sequence[float], *, n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean."""
    data = np.asarray([v if math.isfinite(v) else 0.0 for v in values], dtype=float)
    if data.size == 0:
        return (0.0, 0.0)
    if data.size == 1:
        return (float(data[0]), float(data[0]))
    rng = np.random.default_rng(seed)
    # The resamples drawn a block of rows at a time (at most BOOT_BLOCK indices at once): the
    # same draws and means as one (n_boot, n) draw, in memory that does not grow with the episodes.
    rows = max(1, BOOT_BLOCK // data.size)
    means = np.concatenate([data[rng.integers(0, data.size, size=(min(rows, n_boot - start),
                                                                  data.size))].mean(axis=1)
                            for start in range(0, n_boot, rows)])
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return (float(lo), float(hi))


def paired_difference_ci(values: Sequence[float], baseline: Sequence[float], *,
                         n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of (value - baseline) over the same episodes, with its 95% bootstrap interval."""
    diffs = [(v if math.isfinite(v) else 0.0) - (b if math.isfinite(b) else 0.0)
             for v, b in zip(values, baseline, strict=True)]
    lo, hi = bootstrap_ci(diffs, n_boot=n_boot, seed=seed)
    return (mean_of(diffs), lo, hi)


PAIRED_METRICS = ("sr", "spl", "ndtw", "t_episode", "t_wait")


def episode_means(per_episode: Sequence[dict[str, float]]) -> dict[str, float]:
    keys = per_episode[0].keys() if per_episode else ()
    return {k: mean_of([m[k] for m in per_episode]) for k in keys}


def reductions(means: dict[str, float], baseline: dict[str, float]) -> dict[str, float]:
    """1 - runtime / baseline for each waiting metric (0.75 means cut by 75%)."""
    out: dict[str, float] = {}
    for key in REDUCTION_METRICS:
        base = baseline.get(key, 0.0)
        if base > 0:
            out[key] = 1.0 - means.get(key, 0.0) / base
    return out


class MetricTable:
    """One runtime's episodes as the aggregate keeps them: per episode its index, its outcome
    and its metrics as a row of floats (8 bytes a value, in columns), nothing else: what the
    means, the bootstrap intervals, the outcome counts and the paired differences read. The
    rounds and units of an episode are not kept here (``spool.EpisodeSpool`` holds them on
    disk). Episodes may be added in any order; the document reads them in index order.

    The columns are the metrics of the first episode added (as ``episode_means`` reads the
    first episode's keys); ``names`` is every metric any episode had, in first-seen order."""

    def __init__(self) -> None:
        self.keys: tuple[str, ...] = ()
        self.names: dict[str, None] = {}
        self.indices = array("q")
        self.outcomes: list[str] = []
        self.columns: dict[str, array[float]] = {}
        self._order: list[int] | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def add(self, index: int, entry: Mapping[str, Any]) -> None:
        """One episode's entry (``"metrics"``, ``"outcome"``); only those are read."""
        metrics: Mapping[str, Any] = entry["metrics"]
        if not self.indices:
            self.keys = tuple(metrics)
            self.columns = {k: array("d") for k in self.keys}
        for k in self.keys:  # a KeyError where episode_means would raise one
            self.columns[k].append(metrics[k])
        self.names.update(dict.fromkeys(metrics))
        self.indices.append(index)
        self._order = None
        self.outcomes.append(sys.intern(str(entry.get("outcome"))))

    @classmethod
    def of(cls, episodes: Iterable[Mapping[str, Any]]) -> MetricTable:
        """The table of episodes given in order (their positions stand for their indices)."""
        table = cls()
        for position, entry in enumerate(episodes):
            table.add(position, entry)
        return table

    def order(self) -> list[int]:
        """Positions of the episodes in index order (stable: equal indices as added)."""
        if self._order is None:
            self._order = sorted(range(len(self.indices)), key=self.indices.__getitem__)
        return self._order

    def values(self, key: str) -> list[float]:
        """The metric ``key`` of every episode, in index order."""
        column = self.columns[key]
        return [column[i] for i in self.order()]

    def means(self) -> dict[str, float]:
        """``episode_means`` of the episodes."""
        return {k: mean_of(self.values(k)) for k in self.keys} if self.indices else {}

    def outcome_counts(self) -> dict[str, int]:
        """Episodes per outcome, in the order the outcomes first occur (in index order)."""
        counts: dict[str, int] = {}
        for i in self.order():
            counts[self.outcomes[i]] = counts.get(self.outcomes[i], 0) + 1
        return counts


def document(profile: Profile, settings: dict[str, Any], tables: Mapping[str, MetricTable],
             episodes: Mapping[str, Sequence[dict[str, Any]]]) -> dict[str, Any]:
    """The benchmark document of one profile from each runtime's ``MetricTable`` and its
    episodes (a list, or a ``spool.SpooledEpisodes`` read from disk), in index order.

    ``{"config": {...}, "runtimes": {"<name>": {"episode_mean", "ci95", "outcomes",
    "reduction_vs_blocking", "episodes"}}}``; reductions only when blocking ran.
    """
    runtimes: dict[str, Any] = {}
    base = tables.get("blocking")
    baseline = base.means() if base is not None else None
    for name, table in tables.items():
        means = table.means()
        entry: dict[str, Any] = {
            "episode_mean": means,
            "ci95": {k: bootstrap_ci(table.values(k)) for k in CI_METRICS if k in means},
            "outcomes": table.outcome_counts(),
            "episodes": episodes[name],
        }
        if base is not None and baseline is not None:
            entry["reduction_vs_blocking"] = reductions(means, baseline)
            if len(base) == len(table):
                entry["paired_vs_blocking"] = {
                    k: paired_difference_ci(table.values(k), base.values(k))
                    for k in PAIRED_METRICS if k in means}
        runtimes[name] = entry
    config = {"profile": profile.to_dict(), **settings, "livevln_version": __version__,
              "python": platform.python_version()}
    return {"config": config, "runtimes": runtimes}


def summarize(
    profile: Profile, settings: dict[str, Any], entries: Mapping[str, Sequence[dict[str, Any]]]
) -> dict[str, Any]:
    """The benchmark document of one profile from per-episode entries (each with "metrics"),
    held in memory (``document`` with each runtime's ``MetricTable`` made of them)."""
    tables = {name: MetricTable.of(eps) for name, eps in entries.items()}
    return document(profile, settings, tables, {name: list(eps) for name, eps in entries.items()})
