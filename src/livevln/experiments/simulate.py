"""The timing-only benchmark: every runtime on the same episodes and seeds of each profile."""

from __future__ import annotations

import platform
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from livevln import __version__
from livevln.adapters.timemodel.profile import Profile
from livevln.experiments.aggregate import bootstrap_ci, episode_means, reductions
from livevln.experiments.runner import EpisodeResult, episodes_for, run_episode

CI_METRICS = ("t_wait", "t_wait_after_boot", "t_episode", "eta_wait", "n_pause")


@dataclass(frozen=True, slots=True)
class SimulateConfig:
    runtimes: tuple[str, ...]
    episodes: int = 40
    seed: int = 0
    lengths: str = "short"


def simulate_profile(
    profile: Profile,
    config: SimulateConfig,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run every runtime of ``config`` on the same episodes of ``profile``.

    Returns the ``{"config": ..., "runtimes": {...}}`` document of ``livevln simulate --json``.
    """
    episodes = episodes_for(profile, config.episodes, config.seed, config.lengths)
    results: dict[str, list[EpisodeResult]] = {}
    for name in config.runtimes:
        results[name] = []
        for episode in episodes:
            results[name].append(run_episode(name, profile, episode, config.seed))
            if progress is not None:
                progress(1)
    return summarize(profile, config, results)


def summarize(
    profile: Profile, config: SimulateConfig, results: Mapping[str, Sequence[EpisodeResult]]
) -> dict[str, Any]:
    runtimes: dict[str, Any] = {}
    baseline = None
    if "blocking" in results:
        baseline = episode_means([r.metrics for r in results["blocking"]])
    for name, eps in results.items():
        per_episode = [r.metrics for r in eps]
        means = episode_means(per_episode)
        entry: dict[str, Any] = {
            "episode_mean": means,
            "ci95": {k: bootstrap_ci([m[k] for m in per_episode]) for k in CI_METRICS},
            "outcomes": _count(r.record.outcome.value if r.record.outcome else "none" for r in eps),
            "episodes": [r.to_dict() for r in eps],
        }
        if baseline is not None:
            entry["reduction_vs_blocking"] = reductions(means, baseline)
        runtimes[name] = entry
    return {
        "config": {
            "profile": profile.to_dict(),
            "runtimes": list(config.runtimes),
            "episodes": config.episodes,
            "seed": config.seed,
            "lengths": config.lengths,
            "livevln_version": __version__,
            "python": platform.python_version(),
        },
        "runtimes": runtimes,
    }


def _count(items: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        out[item] = out.get(item, 0) + 1
    return out
