"""Streamed replies: a robot with nothing to run starts on the first units of the reply it waits
for as the server streams them (ReplyStreamed), instead of backing up or standing still."""

from __future__ import annotations

from typing import TYPE_CHECKING

from livevln.core.errors import LocalProtocolError
from livevln.core.events import ReplyStreamed
from livevln.core.state import Queued
from livevln.core.units import drop_steps, expand, truncate_at_stop

if TYPE_CHECKING:
    from livevln.core.runtime import Runtime


class StreamingPolicy:
    """Ignore streamed units: wait for the whole reply."""

    def on_streamed(self, rt: Runtime, event: ReplyStreamed, now: float) -> None:
        """The first units of a reply, ahead of it."""

    def next_unit(self, rt: Runtime) -> Queued | None:
        """The streamed unit the robot may run next, if any."""
        return None


class IgnoreStreamed(StreamingPolicy):
    """Whole replies only."""


class UseStreamed(StreamingPolicy):
    """Keep the awaited reply's streamed units for the boundary that finds nothing else to
    run; a robot standing still starts on them at once."""

    def on_streamed(self, rt: Runtime, event: ReplyStreamed, now: float) -> None:
        flight = rt._inflight
        if flight is None or flight.round != event.round:
            return
        if not flight.sent:
            raise LocalProtocolError(f"streamed reply for round {event.round} before its "
                                     "RequestSent")
        units, known = truncate_at_stop(event.units), expand(flight.streamed)
        steps = expand(units)
        if len(steps) > len(known) and steps[:len(known)] == known:  # only a stream that grows
            flight.streamed = units
        if rt._current is None and not rt._queue and rt._held is None:
            item = self.next_unit(rt)
            if item is not None:
                rt._issue_streamed(item, now)

    def next_unit(self, rt: Runtime) -> Queued | None:
        """The next unit of the awaited reply's streamed units, after the steps the robot ran
        since the point that reply applies from (which must agree with it); None if there is
        none. Not for a deep refresh, whose reply replaces a queue."""
        flight = rt._inflight
        if flight is None or flight.deep or not flight.streamed:
            return None
        ran = rt._started_steps - flight.obs_steps
        if ran < 0:
            return None
        rest, dropped = drop_steps(flight.streamed, ran)
        if expand(dropped) != rt._prims[flight.obs_steps:rt._started_steps] or not rest:
            return None
        return Queued(rest[0], flight.round, flight.t_sense)
