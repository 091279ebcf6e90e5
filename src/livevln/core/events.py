"""Events fed into the runtime core and commands it returns (frozen, validated dataclasses)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from livevln.core.units import ActionUnit


class Outcome(enum.Enum):
    """How an episode ended: by the task (stopped) or by a limit or an error (truncated)."""

    STOPPED = "stopped"
    STEP_LIMIT = "step_limit"
    TIME_LIMIT = "time_limit"
    ERROR = "error"


class Role(enum.Enum):
    """Why a unit was issued: from a released guard, or as a backup after a miss."""

    GUARD = "guard"
    BACKUP = "backup"


# ---- events in --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Start:
    """The episode begins now."""


@dataclass(frozen=True, slots=True)
class RequestSent:
    """The observation of ``round`` has been captured and sent to the navigator."""

    round: int


@dataclass(frozen=True, slots=True)
class ReplyReceived:
    """The navigator answered ``round`` with the units that follow the request's pending prefix."""

    round: int
    units: tuple[ActionUnit, ...]
    queue_s: float | None = None  # the server's report: how long the request waited there
    itl_s: float | None = None  # ... and its decode's mean time between tokens

    def __post_init__(self) -> None:
        if not all(isinstance(u, ActionUnit) for u in self.units):
            raise TypeError("ReplyReceived.units must be ActionUnit instances")


@dataclass(frozen=True, slots=True)
class ReplyStreamed:
    """The navigator has decoded the first ``units`` of ``round``'s reply and streams them
    ahead of the rest (a server that streams tokens); its ReplyReceived follows, with all."""

    round: int
    units: tuple[ActionUnit, ...]

    def __post_init__(self) -> None:
        if not all(isinstance(u, ActionUnit) for u in self.units):
            raise TypeError("ReplyStreamed.units must be ActionUnit instances")


@dataclass(frozen=True, slots=True)
class ReplyFailed:
    """``round`` will get no usable reply (unreadable answer, server error, deadline passed).
    ``fatal``: the navigator will not answer this episode (it kept sending for a whole call's
    deadline without finishing an answer): the episode ends in error at once instead of
    asking again."""

    round: int
    reason: str
    fatal: bool = False


@dataclass(frozen=True, slots=True)
class UnitDone:
    """The unit issued with sequence number ``seq`` has finished executing."""

    seq: int


@dataclass(frozen=True, slots=True)
class UnitStarted:
    """The unit issued as ``seq`` began to run only now: something held it since its Execute
    (a handoff's dead time, ``[motion] handoff_s`` in docs/profiles.md, in virtual time; the
    real-time driver's hand-over to its execution thread, a millisecond or two). The robot
    stood still in between, so that time counts as waiting, not execution: the unit's and its
    round's ``t_issue`` move here. A driver whose units start at their Execute never sends it."""

    seq: int


@dataclass(frozen=True, slots=True)
class Abort:
    """The driver gives up on the episode (robot fault, operator interrupt, lost server)."""

    reason: str


Event = (Start | RequestSent | ReplyReceived | ReplyStreamed | ReplyFailed | UnitDone
         | UnitStarted | Abort)


# ---- commands out -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Sense:
    """Capture an observation now and request a continuation after ``pending``.

    ``progress`` is the completed fraction (0..1) of ``pending[0]`` at this moment; a navigator
    that cannot use it ignores it.
    """

    round: int
    pending: tuple[ActionUnit, ...]
    progress: float = 0.0


@dataclass(frozen=True, slots=True)
class Execute:
    """Start executing ``unit`` now; report ``UnitDone(seq)`` when it has finished."""

    seq: int
    unit: ActionUnit
    source_round: int
    role: Role


@dataclass(frozen=True, slots=True)
class Halt:
    """Command zero motion: nothing is left to execute."""

    reason: str


@dataclass(frozen=True, slots=True)
class End:
    """The episode is over; the robot must be halted and any reply still in flight ignored."""

    outcome: Outcome
    reason: str = ""


Command = Sense | Execute | Halt | End
