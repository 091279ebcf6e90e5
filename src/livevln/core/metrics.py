"""Continuity metrics of one episode, computed from its record (docs/metrics.md)."""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence

from livevln.core.events import Role
from livevln.core.records import EpisodeRecord, UnitRecord
from livevln.core.units import Kind, StepSizes

STEP_SIZES = StepSizes()
"""The step sizes commanded motion is counted in (VLN-CE: 0.25 m, 15 degrees)."""

PAUSE_S = 0.5
"""A round pauses when its visible gap l_gap exceeds this (paper: 0.5 s)."""

CONTINUITY_METRICS = (
    "n_round",
    "n_request",
    "n_failed",
    "n_disagree",
    "n_discarded",
    "t_execution",
    "t_wait",
    "t_episode",
    "eta_wait",
    "n_pause",
    "t_wait_boot",
    "t_wait_after_boot",
    "n_pause_after_boot",
    "n_miss",
    "n_backup",
    "n_halt",
    "n_covered",
    "n_late",
    "n_hedge",
    "staleness",
    "staleness_m",
    "staleness_deg",
    "l_infer",
    "l_gap",
    "l_exec",
    "l_total",
    "n_steps",
)


def _mean(values: Iterable[float | None]) -> float:
    clean = [v for v in values if v is not None and math.isfinite(v)]
    return sum(clean) / len(clean) if clean else 0.0


def _motion_between(units: Sequence[UnitRecord], starts: Sequence[float],
                    reach: Sequence[float], sizes: StepSizes, t0: float, t1: float
                    ) -> tuple[float, float]:
    """The commanded motion (metres forward, degrees turned either way) of the units that
    executed in [t0, t1], each prorated linearly over its own [t_issue, t_done] for the part of
    it inside the interval; a unit that never finished (t_done None) did not move.

    ``units`` are sorted by ``t_issue`` (``starts``); ``reach[j]`` is the latest ``t_done`` of
    ``units[:j + 1]``, so that the backward scan stops at the first unit that ended before t0.
    A unit of no duration counts whole when it starts in [t0, t1)."""
    metres = degrees = 0.0
    if t1 <= t0:
        return metres, degrees
    j = bisect.bisect_left(starts, t1) - 1  # the last unit that started before t1
    while j >= 0 and reach[j] >= t0:
        unit = units[j]
        j -= 1
        kind, done = unit.unit.kind, unit.t_done
        if done is None or kind is Kind.STOP:
            continue
        duration = done - unit.t_issue
        if duration > 0:
            share = max(0.0, min(t1, done) - max(t0, unit.t_issue)) / duration
        else:
            share = 1.0 if t0 <= unit.t_issue else 0.0
        if share <= 0.0:
            continue
        if kind is Kind.FORWARD:
            metres += share * unit.unit.steps * sizes.forward_m
        else:
            degrees += share * unit.unit.steps * sizes.turn_deg
    return metres, degrees


def motion_staleness(record: EpisodeRecord, sizes: StepSizes = STEP_SIZES
                     ) -> tuple[float, float]:
    """``staleness_m`` and ``staleness_deg``: for each issued unit, how far the robot was
    commanded to move between its observation's capture (t_obs) and its start (t_issue), in
    metres forward and degrees turned (left and right both count), averaged over the units.

    Commanded motion (steps times ``sizes``), never the measured pose: a timing-only run and a
    world run report the same measure."""
    ordered = sorted((u for u in record.units if math.isfinite(u.t_issue)),
                     key=lambda u: u.t_issue)
    starts = [u.t_issue for u in ordered]
    reach: list[float] = []
    for u in ordered:
        end = u.t_done if u.t_done is not None and math.isfinite(u.t_done) else u.t_issue
        reach.append(max(end, reach[-1]) if reach else end)
    moved = [_motion_between(ordered, starts, reach, sizes, u.t_obs, u.t_issue)
             for u in record.units]
    return _mean(m for m, _ in moved), _mean(d for _, d in moved)


def continuity_metrics(record: EpisodeRecord) -> dict[str, float]:
    """Per-episode metrics with the names of docs/metrics.md."""
    if record.t_end is None:
        raise ValueError("episode has not ended: no metrics yet")
    t_episode = record.t_end - record.t_start
    t_execution = sum(
        (u.t_done - u.t_issue) for u in record.units if u.t_done is not None
    )
    gaps = [r.l_gap for r in record.rounds if r.l_gap is not None]
    n_pause = sum(1 for g in gaps if g > PAUSE_S)
    first = record.units[0].t_issue if record.units else record.t_end
    t_wait_boot = first - record.t_start
    boot_paused = 1 if t_wait_boot > PAUSE_S and record.units else 0
    staleness_m, staleness_deg = motion_staleness(record)
    return {
        "n_round": float(sum(1 for r in record.rounds if r.applied)),
        "n_request": float(sum(1 for r in record.rounds if r.t_send is not None)),
        "n_failed": float(sum(1 for r in record.rounds if r.failed is not None)),
        "n_disagree": float(record.n_disagree),
        "n_discarded": float(record.n_stale + sum(
            1 for r in record.rounds
            if r.t_recv is not None and r.failed is None and not r.applied)),
        "t_execution": t_execution,
        "t_wait": record.t_wait,
        "t_episode": t_episode,
        "eta_wait": record.t_wait / t_episode if t_episode > 0 else 0.0,
        "n_pause": float(n_pause),
        "t_wait_boot": t_wait_boot,
        "t_wait_after_boot": record.t_wait - t_wait_boot,
        "n_pause_after_boot": float(n_pause - boot_paused),
        "n_miss": float(record.n_miss),
        "n_backup": float(sum(1 for u in record.units if u.role is Role.BACKUP)),
        "n_halt": float(record.n_halt),
        "n_covered": float(sum(1 for r in record.rounds if r.late is not None)),
        "n_late": float(sum(1 for r in record.rounds if r.late)),
        "n_hedge": float(sum(1 for r in record.rounds if r.hedge_of is not None)),
        "staleness": _mean(u.t_issue - u.t_obs for u in record.units),
        "staleness_m": staleness_m,
        "staleness_deg": staleness_deg,
        "l_infer": _mean(r.l_infer for r in record.rounds),
        "l_gap": _mean(gaps),
        "l_exec": _mean(r.l_exec for r in record.rounds),
        "l_total": _mean(r.l_total for r in record.rounds),
        "n_steps": float(sum(u.unit.steps for u in record.units)),
    }
