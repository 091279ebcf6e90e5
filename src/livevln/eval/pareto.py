"""Pareto frontiers of runtimes on two lower-is-better metrics (pure: no plotting here)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from livevln.eval.tables import provenance

Point = tuple[str, float, float]
"""A runtime's name and its two metrics (x, y), both lower-is-better."""

X_METRIC = "t_wait_after_boot"
"""The Pareto chart's x: waiting after the bootstrap round (s, episode mean)."""
Y_METRIC = "staleness"
"""The Pareto chart's y: the observation's age at each unit's start (s, episode mean)."""


def dominates(a: Point, b: Point) -> bool:
    """``a`` is at least as good as ``b`` on both axes and better on one (lower is better)."""
    return a[1] <= b[1] and a[2] <= b[2] and (a[1] < b[1] or a[2] < b[2])


def frontier(points: Sequence[Point]) -> list[str]:
    """The names of the non-dominated points, in x order (then y, then input order).

    Both axes are lower-is-better. Points with the same x and y do not dominate each other, so
    exact duplicates on the frontier are all on it (and a duplicate that another point
    dominates is off it, like its twin). A point with a NaN or an infinite coordinate cannot be
    compared and is never on the frontier (nor does it dominate anything)."""
    finite = [p for p in points if math.isfinite(p[1]) and math.isfinite(p[2])]
    kept = [(i, p) for i, p in enumerate(finite)
            if not any(dominates(q, p) for q in finite)]
    kept.sort(key=lambda item: (item[1][1], item[1][2], item[0]))
    return [p[0] for _, p in kept]


def runtime_points(doc: dict[str, Any], x: str = X_METRIC, y: str = Y_METRIC) -> list[Point]:
    """One point per runtime of a simulate or bench document: its episode means of ``x`` and
    ``y`` (a runtime lacking either is left out)."""
    out: list[Point] = []
    for name, entry in doc["runtimes"].items():
        means = entry.get("episode_mean", {})
        if isinstance(means.get(x), int | float) and isinstance(means.get(y), int | float):
            out.append((name, float(means[x]), float(means[y])))
    return out


def chart_title(doc: dict[str, Any]) -> str:
    """The Pareto chart's title: the profile, the episodes and where the numbers come from."""
    config = doc["config"]
    return (f"After-boot waiting vs freshness, profile {config['profile']['name']}, "
            f"{config.get('episodes', '?')} episodes ({provenance(doc)})")
