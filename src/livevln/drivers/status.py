"""Live status of a running episode: a frozen snapshot of the core, read without racing it.

``snapshot(runtime, now)`` only reads the core's public attributes and its record; the
real-time driver takes one on the core's thread after every step and hands copies to other
threads (``RealtimeDriver.status()``), so a renderer never touches the core itself.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

from livevln.core.events import Role
from livevln.core.runtime import Phase, Runtime

CONNECTION_STATES = ("ok", "lost", "back")
"""The link to the navigator: never lost, lost now, or back after a loss."""

_IDLE = frozenset({Phase.BOOTSTRAP, Phase.WAITING})


@dataclass(frozen=True, slots=True)
class Status:
    """One running episode at one moment, in the core's (profile) seconds.

    ``round`` is the newest round requested (None before the first); ``guard`` the units the
    round in force released at its handoff (0 before the first handoff); ``committed`` the
    units that will run after the executing one whatever replies come; ``psi_s`` the latency
    budget the next guard is sized for; ``t_wait_s`` the waiting so far, the open idle period
    included, so that it equals the final ``t_wait`` once the episode is over.
    """

    label: str
    elapsed_s: float
    round: int | None
    phase: str
    guard: int
    committed: int
    psi_s: float
    n_miss: int
    n_backup: int
    n_halt: int
    t_wait_s: float
    connection: str = "ok"
    outcome: str | None = None  # set once the episode is over
    reason: str = ""

    def __post_init__(self) -> None:
        if self.connection not in CONNECTION_STATES:
            raise ValueError(f"connection must be one of {CONNECTION_STATES}, "
                             f"got {self.connection!r}")

    @property
    def idle(self) -> bool:
        """Nothing is executing and the episode is not over: the waiting grows."""
        return self.phase in (Phase.BOOTSTRAP.value, Phase.WAITING.value)

    def at(self, elapsed_s: float) -> Status:
        """The same snapshot seen later: the clock runs on, and so does an open wait; nothing
        else is known until the next snapshot. An ended episode does not age."""
        if self.outcome is not None or self.phase == Phase.IDLE.value:
            return self
        dt = max(0.0, elapsed_s - self.elapsed_s)
        return dataclasses.replace(self, elapsed_s=self.elapsed_s + dt,
                                   t_wait_s=self.t_wait_s + (dt if self.idle else 0.0))


def snapshot(runtime: Runtime, now: float, *, label: str = "",
             connection: str = "ok") -> Status:
    """The status of ``runtime`` at core time ``now`` (call it on the core's thread).

    ``label`` names the episode (the runtime's name when empty). The core accrues ``t_wait``
    only when an idle period closes; the open one is rebuilt from the record: it began when the
    last unit finished, or at the start when none has run yet.
    """
    record = runtime.record
    phase = runtime.phase
    t_end = record.t_end if record.t_end is not None else now
    elapsed = 0.0 if phase is Phase.IDLE else max(0.0, t_end - record.t_start)
    t_wait = record.t_wait
    if phase in _IDLE:
        last = record.units[-1].t_done if record.units else record.t_start
        t_wait += max(0.0, now - (record.t_start if last is None else last))
    in_force = next((r for r in reversed(record.rounds) if r.applied), None)
    return Status(
        label=label or record.runtime,
        elapsed_s=elapsed,
        round=record.rounds[-1].round if record.rounds else None,
        phase=phase.value,
        guard=0 if in_force is None else in_force.guard,
        committed=len(runtime.committed),
        psi_s=runtime.budget.psi(),
        n_miss=record.n_miss,
        n_backup=sum(1 for u in record.units if u.role is Role.BACKUP),
        n_halt=record.n_halt,
        t_wait_s=t_wait,
        connection=connection,
        outcome=None if record.outcome is None else record.outcome.value,
        reason=record.reason,
    )


class StatusSource(Protocol):
    """Who offers the latest ``Status`` of a running episode: ``RealtimeDriver`` is one."""

    def status(self) -> Status | None: ...
