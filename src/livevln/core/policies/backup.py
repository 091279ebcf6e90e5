"""What a miss does before the robot halts: back up from the front of the previous tail, one
primitive step while the reply is due (the paper) or the whole first unit (the former rule)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from livevln.core.state import Queued
from livevln.core.units import ActionUnit

if TYPE_CHECKING:
    from livevln.core.runtime import Runtime


def default_backup_check(unit: ActionUnit) -> bool:
    """A backup may move but never end the episode: STOP is not a valid backup."""
    return not unit.is_stop


class MissPolicy:
    """No backup: a miss halts at once (blocking, the peers)."""

    def backup(self, rt: Runtime, now: float) -> Queued | None:
        """The unit a miss runs now, taken from the tail, or None (HALT)."""
        return None


class NoBackup(MissPolicy):
    """HALT at every miss."""


class TailBackup(MissPolicy):
    """Up to ``max_backups`` in a row from the front of the tail, while something will still
    replace it (a reply in flight or a sense due)."""

    def __init__(self, max_backups: int) -> None:
        self.max_backups = max_backups

    def backup(self, rt: Runtime, now: float) -> Queued | None:
        if not rt._tail or rt._backups_in_row >= self.max_backups:
            return None
        if rt._inflight is None and rt._sense_at is None:
            # Nothing will ever replace the tail: no point in spending it as a backup.
            return None
        return self.take(rt, now)

    def take(self, rt: Runtime, now: float) -> Queued | None:
        raise NotImplementedError


class StepBackup(TailBackup):
    """The paper: one primitive step; another only while the reply is still due (its elapsed
    latency under the longest plausible one, unless ``while_due`` is off); never past the
    tail."""

    def __init__(self, max_backups: int, while_due: bool = True) -> None:
        super().__init__(max_backups)
        self.while_due = while_due

    def take(self, rt: Runtime, now: float) -> Queued | None:
        head = rt._tail[0]
        flight = rt._inflight
        if (self.while_due and rt._backups_in_row > 0 and flight is not None
                and now - flight.t_sense >= rt.budget.latest_expected()):
            return None  # the reply is later than any plausible latency: stop spending the tail
        step = head.unit.primitives()[0]
        if not rt.backup_check(step):
            return None
        if head.unit.steps > 1:
            rest = ActionUnit(head.unit.kind, head.unit.steps - 1)
            rt._tail[0] = Queued(rest, head.source_round, head.t_obs)
        else:
            rt._tail.pop(0)
        return Queued(step, head.source_round, head.t_obs)


class UnitBackup(TailBackup):
    """The whole first unit of the tail, with no check that a reply is due."""

    def take(self, rt: Runtime, now: float) -> Queued | None:
        if not rt.backup_check(rt._tail[0].unit):
            return None
        return rt._tail.pop(0)
