"""Timing-only scenario: seeded routes of primitive steps, chunked in a preset's grammar."""

from __future__ import annotations

import random
from dataclasses import dataclass

from livevln.core.units import STOP, ActionUnit, Kind
from livevln.core.variants import NavigatorPreset

LENGTHS = {"short": (22, 36), "r2r": (40, 140)}
"""Movement primitives per episode: the paper's real-robot episodes (~30) or R2R-like."""


@dataclass(frozen=True, slots=True)
class RouteEpisode:
    """One timing-only episode: the intended units of a consistent navigator, ending in STOP."""

    index: int
    units: tuple[ActionUnit, ...]

    @property
    def primitives(self) -> tuple[ActionUnit, ...]:
        return tuple(p for u in self.units for p in u.primitives())


def generate_route(
    seed: int,
    index: int,
    preset: NavigatorPreset,
    lengths: str = "short",
    merge_prob: float = 0.7,
) -> RouteEpisode:
    """A route of alternating forward runs and turns, seeded by (seed, index).

    The same primitives are produced for every preset; only their chunking into units
    differs (a NaVIDA-like navigator merges a repeated step with probability ``merge_prob``,
    up to the preset's limit).
    """
    if lengths not in LENGTHS:
        raise ValueError(f"unknown route lengths {lengths!r}; known: {', '.join(LENGTHS)}")
    low, high = LENGTHS[lengths]
    rng = random.Random(f"route:{seed}:{index}")
    target = rng.randint(low, high)
    prims: list[ActionUnit] = []
    forward = rng.random() < 0.7
    while len(prims) < target:
        if forward:
            run, kind = rng.randint(1, 5), Kind.FORWARD
        else:
            run, kind = rng.randint(1, 3), rng.choice((Kind.TURN_LEFT, Kind.TURN_RIGHT))
        prims.extend(ActionUnit(kind) for _ in range(min(run, target - len(prims))))
        forward = not forward
    chunk_rng = random.Random(f"chunk:{seed}:{index}:{preset.name}")
    units: list[ActionUnit] = []
    for prim in prims:
        last = units[-1] if units else None
        if (
            last is not None
            and last.kind is prim.kind
            and last.steps < preset.max_merge
            and chunk_rng.random() < merge_prob
        ):
            units[-1] = ActionUnit(last.kind, last.steps + 1)
        else:
            units.append(prim)
    units.append(STOP)
    return RouteEpisode(index, tuple(units))
