"""The timing-only benchmark: every runtime on the same episodes and seeds of each profile."""

from __future__ import annotations

from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.profile import Profile
from livevln.deploy.aggregate import MetricTable, document
from livevln.deploy.motion import Carried
from livevln.eval.runner import episodes_for, run_episode
from livevln.eval.spool import EpisodeSpool, SpooledEpisodes, iter_documents
from livevln.files.atomic import write_chunks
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

    Returns the ``{"config": ..., "runtimes": {...}}`` document of ``livevln simulate --json``;
    each episode's entry is on disk (``spool.py``) as soon as it is done, and what the document
    keeps in memory does not grow with the episodes but by a row of metrics each (its
    ``episodes`` are a ``SpooledEpisodes``, read back from the spool when asked).
    """
    episodes = episodes_for(profile, config.episodes, config.seed, config.lengths)
    spool = EpisodeSpool()  # every episode's entry on disk the moment it is done
    tables: dict[str, MetricTable] = {}
    spooled: dict[str, SpooledEpisodes] = {}
    carried: Carried = {}  # runtimes that keep their latency model from episode to episode
    for name in config.runtimes:
        table = tables[name] = MetricTable()
        offsets = array("q")
        for episode in episodes:
            entry = run_episode(name, profile, episode, config.seed, config.motion,
                                carried=carried).to_dict()
            offsets.append(spool.append(entry))
            table.add(episode.index, entry)
            if progress is not None:
                progress(1)
        spooled[name] = SpooledEpisodes(spool, offsets, table.names)
    settings = {"runtimes": list(config.runtimes), "episodes": config.episodes,
                "seed": config.seed, "lengths": config.lengths, "scenario": "timing-only",
                "motion": config.motion.value}
    return document(profile, settings, tables, spooled)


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
    """What ``livevln simulate --json`` writes: one document, or a list for several profiles
    (whole, as one string: ``write_documents`` writes a long run's without holding it)."""
    return "".join(iter_documents(docs))


def write_documents(path: Path, docs: Sequence[dict[str, Any]]) -> Path:
    """``documents_json`` of ``docs`` into ``path`` (atomically), written in pieces: the
    episodes streamed one at a time from their spool."""
    return write_chunks(path, iter_documents(docs))
