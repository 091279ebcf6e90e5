"""Refreshes of a held reply: sense again while a reply waits for its handoff, and let the newer
plan replace it (or, a deep refresh, replace the released queue behind the running unit)."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

from livevln.core.policies.sensing import jit_offset
from livevln.core.state import Held, Queued
from livevln.core.units import total_steps

if TYPE_CHECKING:
    from livevln.core.records import RoundRecord
    from livevln.core.runtime import Runtime


class RefreshPolicy:
    """Never refresh. A refresh's reply (one of a hedge, which is a deep refresh) is applied
    by ``on_reply`` all the same."""

    replaces_held = False  # a newer reply may replace a held one: its guard is not committed

    def maybe(self, rt: Runtime, now: float) -> None:
        """A moment to consider a refresh: a unit runs and nothing is in flight."""

    def on_reply(self, rt: Runtime, held: Held, rec: RoundRecord, now: float,
                 deep: bool) -> None:
        """The reply to a refresh, sensed while ``rt._held`` waited for its handoff: a
        newer plan of the same units' successors, which replaces the held one; one that
        cannot (empty, disagreeing) is dropped and the held reply stays. A deep refresh's
        plan starts after the running unit: it replaces the released queue too, and hands
        off at once (what of the queue started meanwhile must agree with it)."""
        if not held.units:
            rec.failed = "empty continuation (a refresh: the held reply stays)"
        elif rt._split(held, rec, now, fallback=True, replace_queue=deep):
            if deep:
                rt._retire_hedged()
                _early_handoff(rt, held, now)
                if rt._done:
                    return
            else:
                rt._held = held
            rt._maybe_refresh(now)
            return
        if rt._hedged is not None:  # a hedge that cannot be used: the round is awaited again
            rt._inflight, rt._hedged = rt._hedged, None
            return
        if rt._held is None and rt._sense_at is None and not rt._done:
            rt._ask_again(now, held.round)  # it stood in for the round due meanwhile


class NoRefresh(RefreshPolicy):
    """One request per round (besides hedges)."""


class Refresh(RefreshPolicy):
    """While a unit runs and either a reply is held, or the next round waits for its
    just-in-time moment, or a released STOP leaves no next round to ask: sense again when
    a reply to a fresh observation is likely to be used. A deep refresh (the running unit
    frozen) if a reply at ``deep_level`` lands before the unit ends; else, with a reply
    held, an ordinary one if a reply at ``refresh_level`` lands before its handoff. Not
    under the economy."""

    replaces_held = True

    def maybe(self, rt: Runtime, now: float) -> None:
        if (rt.economy or rt._current is None or rt._inflight is not None
                or (rt._held is None and (not rt._queue or (
                    rt._sense_at is None and not rt._stop_queued())))):
            return
        running_left = rt._running_left(now)
        left = rt._released_left(now)
        frames, t = rt._frames_now(), now - rt.record.t_start
        expect = rt.budget.refresh_budget(frames, t)
        if rt._queue and running_left >= rt.budget.deep_budget(frames, t):
            # Likely back before the queue starts: its reply replaces the queue, and the held
            # reply if there is one, behind the running unit.
            rt._request(now, frozen=0)
        elif rt._held is not None and left >= expect:
            rt._request(now)  # its reply replaces the held reply


def _early_handoff(rt: Runtime, held: Held, now: float) -> None:
    """A refresh's reply is released behind the queued units it froze; the rest of the
    queue and the held reply are dropped; the next round is sensed just in time. A robot
    that ran out of units meanwhile starts on them at once, as a replacing reply does."""
    rt._held = None
    rt._amend = None  # the old guard's round is no longer what this guard hides
    rt._rounds[held.round].applied = True
    n_kept = max(0, held.kept_until_seq - rt._next_seq)
    kept = list(rt._queue)[:n_kept]
    rt._queue = deque([*kept, *(Queued(u, held.round, held.t_obs) for u in held.guard)])
    rt._tail = [Queued(u, held.round, held.t_obs) for u in held.tail]
    rt._backups_in_row = 0
    start = now + rt._running_left(now) + rt.durations.total([q.unit for q in kept])
    t_guard = rt.durations.total(held.guard)
    rt._guard_end = start + t_guard
    # The running and kept units finish before the guard starts: their steps are frames too.
    ahead = total_steps([*rt._running_units(), *(q.unit for q in kept)])
    rt._sense_at = start + jit_offset(rt, held.guard, t_guard, start, ahead)
    if rt._current is None:
        rt._boundary(now)
