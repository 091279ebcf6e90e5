"""What a miss does before the robot halts: back up from the front of the previous tail, one
action unit of the navigator's grammar while the reply is due (the paper), or one primitive step
of it (the rule before issue 25), else HALT."""

from __future__ import annotations

from typing import TYPE_CHECKING

from livevln.core.state import Queued
from livevln.core.units import ActionUnit

if TYPE_CHECKING:
    from livevln.core.runtime import Runtime


def default_backup_check(unit: ActionUnit) -> bool:
    """A backup may move but never end the episode: STOP is not a valid backup."""
    return not unit.is_stop


def reply_due(rt: Runtime, now: float) -> bool:
    """The paper's "still covers the overrun": the request in flight is younger than the
    longest plausible latency (``LatencyBudget.latest_expected``: the larger of the estimate and
    the largest recent sample, plus delta), so its reply is expected while a backup starting now
    runs. An older one is late past anything seen (a stalled or lost server): a backup would
    only spend a plan made a round ago. Nothing in flight yet (a just-in-time sense not yet
    due, asked right after the backup is chosen): the reply is due for a whole latency."""
    flight = rt._inflight
    return flight is None or now - flight.t_sense < rt.budget.latest_expected()


class MissPolicy:
    """No backup: a miss halts at once (blocking, the peers)."""

    def backup(self, rt: Runtime, now: float) -> Queued | None:
        """The unit a miss runs now, taken from the tail, or None (HALT)."""
        return None


class NoBackup(MissPolicy):
    """HALT at every miss."""


class TailBackup(MissPolicy):
    """Up to ``max_backups`` in a row from the front of the tail, while something will still
    replace it (a reply in flight or a sense due). With ``while_due`` every backup, the first
    one included, must find the reply still due (``reply_due``); otherwise HALT."""

    def __init__(self, max_backups: int, while_due: bool = True) -> None:
        self.max_backups = max_backups
        self.while_due = while_due

    def backup(self, rt: Runtime, now: float) -> Queued | None:
        if not rt._tail or rt._backups_in_row >= self.max_backups:
            return None
        if rt._inflight is None and rt._sense_at is None:
            # Nothing will ever replace the tail: no point in spending it as a backup.
            return None
        if self.while_due and not reply_due(rt, now):
            return None  # the backup would not cover the overrun: HALT
        return self.take(rt, now)

    def take(self, rt: Runtime, now: float) -> Queued | None:
        raise NotImplementedError


class UnitBackup(TailBackup):
    """The paper: the tail's first action unit, whole, as the navigator's grammar gave it (a
    NaVIDA chunk of up to 3 merged steps, a StreamVLN action), if it passes the runtime's
    backup check: the controller runs it with one dispatch and one settling."""

    def take(self, rt: Runtime, now: float) -> Queued | None:
        if not rt.backup_check(rt._tail[0].unit):
            return None
        return rt._tail.pop(0)


class StepBackup(TailBackup):
    """One primitive step of the tail's first unit (the rule before issue 25); the rest of
    that unit stays at the tail's front. On a navigator that merges steps into a chunk, the
    robot then pays a unit's dispatch and settling twice for the chunk."""

    def take(self, rt: Runtime, now: float) -> Queued | None:
        head = rt._tail[0]
        step = head.unit.primitives()[0]
        if not rt.backup_check(step):
            return None
        if head.unit.steps > 1:
            rest = ActionUnit(head.unit.kind, head.unit.steps - 1)
            rt._tail[0] = Queued(rest, head.source_round, head.t_obs)
        else:
            rt._tail.pop(0)
        return Queued(step, head.source_round, head.t_obs)
