"""The mechanism's bookkeeping: a request in flight, a released or tail unit, a held reply."""

from __future__ import annotations

from dataclasses import dataclass

from livevln.core.units import ActionUnit


@dataclass(slots=True)
class InFlight:
    """A request whose reply may still come."""

    round: int
    obs_steps: int  # primitive index at which the reply's first unit applies
    kept_until_seq: int  # replacing runtimes keep queued units with seq below this
    t_sense: float
    frames: int = 1  # frames the request carries: steps finished since the last sense, + 1
    covered: bool = False  # sensed while a released unit ran: a guard was sized to hide it
    shift: float | None = None  # how much earlier than predicted its guard ran out, once known
    deep: bool = False  # a refresh that may replace the released queue behind its frozen part
    sent: bool = False
    streamed: tuple[ActionUnit, ...] = ()  # its reply's first units, streamed ahead of it
    hedge_waited: bool = False  # its hedge waited once for the robot's units to run down


@dataclass(slots=True)
class Queued:
    """A unit of a round's reply, released (the guard) or held back (the tail)."""

    unit: ActionUnit
    source_round: int
    t_obs: float


@dataclass(slots=True)
class Held:
    """A reply that arrived before its handoff: split into guard and tail as it arrives."""

    round: int
    units: tuple[ActionUnit, ...]
    t_obs: float
    obs_steps: int
    kept_until_seq: int
    guard: tuple[ActionUnit, ...] = ()  # decided when the reply arrives, released at handoff
    tail: tuple[ActionUnit, ...] = ()
