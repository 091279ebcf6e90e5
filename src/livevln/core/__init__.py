"""The pure runtime core: units, the guard/tail state machine, budgets and metrics (no I/O)."""

from livevln.core.config import BudgetConfig, RuntimeConfig
from livevln.core.events import (
    Abort,
    Command,
    End,
    Event,
    Execute,
    Halt,
    ReplyFailed,
    ReplyReceived,
    ReplyStreamed,
    RequestSent,
    Sense,
    Start,
    UnitDone,
    UnitStarted,
)
from livevln.core.runtime import Phase, Runtime
from livevln.core.units import ActionUnit, Continuation, Kind
from livevln.core.variants import VARIANTS, make_config

__all__ = [
    "VARIANTS",
    "Abort",
    "ActionUnit",
    "BudgetConfig",
    "Command",
    "Continuation",
    "End",
    "Event",
    "Execute",
    "Halt",
    "Kind",
    "Phase",
    "ReplyFailed",
    "ReplyReceived",
    "ReplyStreamed",
    "RequestSent",
    "Runtime",
    "RuntimeConfig",
    "Sense",
    "Start",
    "UnitDone",
    "UnitStarted",
    "make_config",
]
