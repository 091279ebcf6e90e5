"""The timing-only benchmark: every runtime on the same episodes and seeds of each profile."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from livevln.adapters.timemodel.profile import Profile
from livevln.deploy.aggregate import summarize
from livevln.deploy.motion import Carried
from livevln.eval.runner import episodes_for, run_episode
from livevln.motion.chain import MotionMode


@dataclass(frozen=True, slots=True)
class SimulateConfig:
    runtimes: tuple[str, ...]
    episodes: int = 40
    seed: int = 0
    lengths: str = "short"
    motion: MotionMode = MotionMode.DISCRETE


def simulate_profile(
    profile: Profile,
    config: SimulateConfig,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run every runtime of ``config`` on the same episodes of ``profile``.

    Returns the ``{"config": ..., "runtimes": {...}}`` document of ``livevln simulate --json``.
    """
    episodes = episodes_for(profile, config.episodes, config.seed, config.lengths)
    entries: dict[str, list[dict[str, Any]]] = {}
    carried: Carried = {}  # runtimes that keep their latency model from episode to episode
    for name in config.runtimes:
        entries[name] = []
        for episode in episodes:
            entries[name].append(run_episode(name, profile, episode, config.seed,
                                             config.motion, carried=carried).to_dict())
            if progress is not None:
                progress(1)
    settings = {"runtimes": list(config.runtimes), "episodes": config.episodes,
                "seed": config.seed, "lengths": config.lengths, "scenario": "timing-only",
                "motion": config.motion.value}
    return summarize(profile, settings, entries)


def unfinished(docs: Sequence[dict[str, Any]]) -> list[str]:
    """A line for every runtime of every profile some of whose episodes did not reach STOP
    (a limit or an error): in a timing-only run every episode should stop."""
    lines = []
    for doc in docs:
        name = doc["config"]["profile"]["name"]
        for runtime, entry in doc["runtimes"].items():
            outcomes: dict[str, int] = entry["outcomes"]
            others = {k: n for k, n in sorted(outcomes.items()) if k != "stopped"}
            if others:
                total = sum(outcomes.values())
                how = ", ".join(f"{n} {k}" for k, n in others.items())
                lines.append(f"{name}, {runtime}: {sum(others.values())} of {total} episodes "
                             f"did not stop ({how})")
    return lines


def documents_json(docs: Sequence[dict[str, Any]]) -> str:
    """What ``livevln simulate --json`` writes: one document, or a list for several profiles."""
    payload: Any = docs[0] if len(docs) == 1 else list(docs)
    return json.dumps(payload, indent=1)
