"""The physical floor: the same episodes with instant inference, a row beside every runtime."""

from __future__ import annotations

from typing import Any

from livevln.adapters.timemodel.profile import Profile

FLOOR = "floor"
"""The floor's name in runtime lists, documents and tables."""
FLOOR_RUNTIME = "livevln"
"""The runtime the floor runs: with every latency zero its guard is one unit, every reply is
there before the unit ends, and a continuous base crosses every boundary at speed."""


def resolve(name: str, profile: Profile) -> tuple[str, Profile]:
    """The runtime and profile an episode of ``name`` runs: the floor's, or as named."""
    if name == FLOOR:
        return FLOOR_RUNTIME, profile.instant()
    return name, profile


def floor_ratio(doc: dict[str, Any], name: str, metric: str = "t_episode") -> float | None:
    """Runtime ``name``'s mean ``metric`` over the floor's in one document, or None without
    a floor."""
    runtimes = doc["runtimes"]
    if FLOOR not in runtimes or name not in runtimes:
        return None
    floor = runtimes[FLOOR]["episode_mean"].get(metric)
    ours = runtimes[name]["episode_mean"].get(metric)
    if not floor or ours is None:
        return None
    return float(ours) / float(floor)
