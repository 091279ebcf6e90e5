"""How a reply is applied: what the request says will still run (pending: the committed units,
nothing, or RTC's frozen ones), and what its reply does (held with a revisable tail until the
guard ends, or replacing the queue at once)."""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

from livevln.core.state import Held, Queued
from livevln.core.units import ActionUnit, total_steps

if TYPE_CHECKING:
    from livevln.core.policies.guard import FrozenWindow
    from livevln.core.records import RoundRecord
    from livevln.core.runtime import Runtime

Pending = tuple[tuple[ActionUnit, ...], int, int]
"""A request's pending prefix, the primitive index its reply applies from, and the seq below
which the queue is kept."""


class PrefixPolicy:
    """pending = the committed units not finished at sensing (the paper)."""

    def pending(self, rt: Runtime, queued: list[ActionUnit], progress: float) -> Pending:
        """What a request sensed now pends on, given the released ``queued`` units and the
        running unit's ``progress``."""
        return ((*rt._running_units(), *queued), rt._started_steps + total_steps(queued),
                rt._next_seq + len(queued))


class CommittedPrefix(PrefixPolicy):
    """The paper's pending: the running unit and the whole released queue."""


class NoPrefix(PrefixPolicy):
    """pending = []: the reply starts at the observed pose and is aligned by skipping the
    steps run since (LeRobot async)."""

    def pending(self, rt: Runtime, queued: list[ActionUnit], progress: float) -> Pending:
        current = rt._current
        done_in_current = 0 if current is None else math.floor(progress * current.unit.steps)
        obs_steps = rt._started_steps - (0 if current is None else current.unit.steps)
        return (), obs_steps + done_in_current, rt._next_seq


class FrozenPrefix(PrefixPolicy):
    """RTC: pending = the queued units that will run during the next inference (the frozen d),
    at least those an earlier request promised to keep."""

    def __init__(self, window: FrozenWindow) -> None:
        self.window = window

    def pending(self, rt: Runtime, queued: list[ActionUnit], progress: float) -> Pending:
        current = rt._current
        left = 0.0 if current is None else rt.durations.tau(current.unit) * (1 - progress)
        frozen = self.window.frozen(queued, rt.durations, left)
        frozen = max(frozen, min(len(queued), rt._promised_until - rt._next_seq))
        return ((*rt._running_units(), *queued[:frozen]),
                rt._started_steps + total_steps(queued[:frozen]), rt._next_seq + frozen)


class ApplyPolicy:
    """Hold: a reply is split into guard and tail as it arrives and handed off when the
    released guard is exhausted (the paper)."""

    keep_tail = True

    def promise(self, rt: Runtime, kept_until: int) -> int:
        """The seq below which a request sensed now keeps the queue."""
        return kept_until

    def kept_at_request(self, rt: Runtime, n_queued: int, kept_until: int, deep: bool) -> int:
        """Queued units that run whatever a request sensed now answers (a deep refresh
        replaces the rest)."""
        return n_queued if not deep else max(0, kept_until - rt._next_seq)

    def committed(self, rt: Runtime) -> tuple[ActionUnit, ...]:
        """The released queue, then the guard a held reply releases at handoff (unless a
        refresh may replace it)."""
        held = () if rt._held is None or rt.policies.refresh.replaces_held else rt._held.guard
        return (*(q.unit for q in rt._queue), *held)

    def apply(self, rt: Runtime, held: Held, rec: RoundRecord, now: float) -> None:
        """A reply with units, for the round awaited (not a refresh)."""
        if rt._split(held, rec, now):
            rt._failed_in_row = 0  # a disagreement neither counts nor ends a failure streak
            rt._held = held
            if rt._current is None:
                rt._boundary(now)
            else:
                rt._maybe_refresh(now)


class Hold(ApplyPolicy):
    """The paper's rule; ``keep_tail``: hold the unreleased rest as the revisable tail."""

    def __init__(self, keep_tail: bool = True) -> None:
        self.keep_tail = keep_tail


class Replace(ApplyPolicy):
    """The peers: a reply replaces the queue behind the units its request kept, as soon as it
    arrives; a request keeps at least what an earlier one promised."""

    keep_tail = False

    def __init__(self, window: FrozenWindow) -> None:
        self.window = window  # its psi is what the round records

    def promise(self, rt: Runtime, kept_until: int) -> int:
        kept_until = max(kept_until, rt._promised_until)
        rt._promised_until = kept_until
        return kept_until

    def kept_at_request(self, rt: Runtime, n_queued: int, kept_until: int, deep: bool) -> int:
        return max(0, kept_until - rt._next_seq)

    def committed(self, rt: Runtime) -> tuple[ActionUnit, ...]:
        # What a request has promised to keep stays committed after its reply too: a
        # commitment never shrinks under a base that planned to carry speed into it.
        n_kept = max(0, rt._promised_until - rt._next_seq)
        return tuple(q.unit for q in list(rt._queue)[:n_kept])

    def apply(self, rt: Runtime, held: Held, rec: RoundRecord, now: float) -> None:
        rt._failed_in_row = 0
        n_kept = max(0, held.kept_until_seq - rt._next_seq)
        kept = list(rt._queue)[:n_kept]
        units = rt._align(held, rec, kept=[q.unit for q in kept])
        rec.psi = self.window.psi()
        rec.guard, rec.tail, rec.applied = len(units), 0, bool(units)
        rt._queue = deque(kept + [Queued(u, held.round, held.t_obs) for u in units])
        if rt._current is None:
            rt._boundary(now)
