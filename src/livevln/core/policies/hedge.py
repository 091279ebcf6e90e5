"""Hedges (The Tail at Scale): a round still unanswered at the budget's ``hedge_level`` quantile
is asked again from a fresh observation; whichever reply comes first is the round's."""

from __future__ import annotations

from typing import TYPE_CHECKING

from livevln.core.state import InFlight

if TYPE_CHECKING:
    from livevln.core.runtime import Runtime

HEDGE_MAX_OUTSTANDING = 4
"""Requests a hedging runtime may have out at once: the round, its hedge, and replies still due
of earlier hedged pairs (a Pareto tail keeps one out for seconds). A driver runs as many at a
time."""


class HedgePolicy:
    """Never hedge."""

    def arm(self, rt: Runtime, flight: InFlight) -> None:
        """``flight`` is a round's request, sensed under a guard that hides it."""

    def fire(self, rt: Runtime, now: float) -> None:
        """The moment ``arm`` set (``rt._hedge_at``) has come."""


class NoHedge(HedgePolicy):
    """One request per round."""


class Hedge(HedgePolicy):
    """Hedge unless the server reports ``queue_s`` of queueing or a decode ``itl_ratio`` times
    slower than the fastest seen: a loaded server answers a hedge late too."""

    def __init__(self, queue_s: float, itl_ratio: float) -> None:
        self.queue_s = queue_s
        self.itl_ratio = itl_ratio

    def arm(self, rt: Runtime, flight: InFlight) -> None:
        """Hedge ``flight`` if it is still unanswered at the budget's ``hedge_level`` quantile
        (only a confident model knows how late that is). Not the bootstrap round: the robot
        stands still for it whatever, and a cold server would get two first passes."""
        if rt.budget.confident and flight.round > 0:
            rt._hedge_at = flight.t_sense + rt.budget.hedge_budget(
                flight.frames, flight.t_sense - rt.record.t_start)

    def fire(self, rt: Runtime, now: float) -> None:
        """The round in flight is older than the budget's ``hedge_level`` quantile: ask again
        from a fresh observation, as a deep refresh (its reply replaces the released queue
        behind the running unit). Whichever reply comes first is used, the other is only
        measured. Not while the robot has more to run (the rest of the running unit, the
        released queue, the tail its backups may take) than a fresh reply at ``hedge_level``
        takes: then once, later, when that is all it has left. Not for a refresh (a held reply
        stands in for it), nor behind a released STOP, nor to spare a loaded server, nor past
        ``HEDGE_MAX_OUTSTANDING`` requests out."""
        flight = rt._inflight
        if (flight is None or rt._hedged is not None or rt._held is not None
                or len(rt._retired) + 2 > HEDGE_MAX_OUTSTANDING
                or rt.load.loaded(self.queue_s, self.itl_ratio, rt.budget.itl_floor)
                or rt.economy or rt._stop_queued()):
            return
        left = rt._released_left(now) + rt.durations.total([q.unit for q in rt._tail])
        lead = rt.budget.hedge_budget(rt._frames_now(), now - rt.record.t_start)
        if left > lead and not flight.hedge_waited:
            flight.hedge_waited = True
            rt._hedge_at = now + (left - lead)
            return
        rt._inflight = None
        rt._request(now, frozen=0, hedged=flight)
        if rt._inflight is None:  # pragma: no cover - no STOP is queued, so a request is made
            rt._inflight = flight
            return
        rt._hedged = flight
