"""Benchmark aggregation: means over episodes, bootstrap intervals, reductions against blocking."""

from __future__ import annotations

import math
import platform
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from livevln import __version__
from livevln.adapters.timemodel.profile import Profile

REDUCTION_METRICS = ("t_wait", "t_wait_after_boot", "t_episode", "eta_wait", "n_pause",
                     "n_pause_after_boot")
CI_METRICS = ("t_wait", "t_wait_after_boot", "t_episode", "eta_wait", "n_pause",
              "sr", "spl", "ndtw", "ne", "os")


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
    idx = rng.integers(0, data.size, size=(n_boot, data.size))
    means = data[idx].mean(axis=1)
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


def summarize(
    profile: Profile, settings: dict[str, Any], entries: Mapping[str, Sequence[dict[str, Any]]]
) -> dict[str, Any]:
    """The benchmark document of one profile from per-episode entries (each with "metrics").

    ``{"config": {...}, "runtimes": {"<name>": {"episode_mean", "ci95", "outcomes",
    "reduction_vs_blocking", "episodes"}}}``; reductions only when blocking ran.
    """
    runtimes: dict[str, Any] = {}
    baseline = None
    if "blocking" in entries:
        baseline = episode_means([e["metrics"] for e in entries["blocking"]])
    for name, eps in entries.items():
        per_episode = [e["metrics"] for e in eps]
        means = episode_means(per_episode)
        outcomes: dict[str, int] = {}
        for e in eps:
            outcomes[str(e.get("outcome"))] = outcomes.get(str(e.get("outcome")), 0) + 1
        entry: dict[str, Any] = {
            "episode_mean": means,
            "ci95": {k: bootstrap_ci([m[k] for m in per_episode])
                     for k in CI_METRICS if k in means},
            "outcomes": outcomes,
            "episodes": list(eps),
        }
        if baseline is not None:
            entry["reduction_vs_blocking"] = reductions(means, baseline)
            base_eps = [e["metrics"] for e in entries["blocking"]]
            if len(base_eps) == len(per_episode):
                entry["paired_vs_blocking"] = {
                    k: paired_difference_ci([m[k] for m in per_episode],
                                            [m[k] for m in base_eps])
                    for k in PAIRED_METRICS if k in means}
        runtimes[name] = entry
    config = {"profile": profile.to_dict(), **settings, "livevln_version": __version__,
              "python": platform.python_version()}
    return {"config": config, "runtimes": runtimes}
