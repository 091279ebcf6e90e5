"""When to sense: only once the released units run out (blocking), at handoff (the paper), just
in time (ours), at a queue threshold (LeRobot async) or every s issued units (RTC); LeRobot's
own loops as they run are in ``lerobot.py``."""

from __future__ import annotations

from typing import TYPE_CHECKING

from livevln.core.state import Held

if TYPE_CHECKING:
    from livevln.core.records import RoundRecord
    from livevln.core.runtime import Runtime
    from livevln.core.units import ActionUnit


class SensePolicy:
    """Sense when nothing is left to run: the mechanism's miss asks then (blocking)."""

    def at_issue(self, rt: Runtime, now: float) -> None:
        """A released unit was issued, and nothing is in flight or held."""

    def at_tick(self, rt: Runtime, now: float) -> None:
        """A released unit was issued, whatever is in flight or held (before ``at_issue``)."""

    def on_request(self, rt: Runtime, now: float) -> None:
        """A request was just sensed (round ``rt._next_round - 1``), whoever asked for it."""

    def on_reply(self, rt: Runtime, units: tuple[ActionUnit, ...], now: float) -> None:
        """The reply awaited came with ``units``, measured, before it is applied."""

    def after_handoff(self, rt: Runtime, held: Held, t_guard: float, now: float) -> None:
        """A guard of predicted length ``t_guard`` was released and nothing is in flight."""

    def after_failure(self, rt: Runtime, rec: RoundRecord, now: float) -> None:
        """Round ``rec`` gave nothing to run: ask again at the next unit boundary, or now if
        nothing is left to run."""
        if rt._current is None and not rt._queue:
            rt._request(now)


class AtEmpty(SensePolicy):
    """Blocking: sense once the released queue is used up."""


class AtQueueThreshold(SensePolicy):
    """LeRobot async: sense when remaining / H <= ``threshold`` and nothing is in flight."""

    def __init__(self, horizon: int, threshold: float) -> None:
        self.horizon = horizon
        self.threshold = threshold

    def at_issue(self, rt: Runtime, now: float) -> None:
        if len(rt._queue) / self.horizon <= self.threshold:
            rt._request(now)


class EveryUnits(SensePolicy):
    """RTC: sense every ``every`` issued units (d <= s <= H - d)."""

    def __init__(self, every: int) -> None:
        self.every = every

    def at_issue(self, rt: Runtime, now: float) -> None:
        if rt._issued_since_send >= self.every:
            rt._request(now)

    def after_failure(self, rt: Runtime, rec: RoundRecord, now: float) -> None:
        rt._issued_since_send = self.every  # due at the next unit boundary
        super().after_failure(rt, rec, now)


class AtHandoff(SensePolicy):
    """The paper: sense o_{t+1} at every handoff, while the new guard runs."""

    def after_handoff(self, rt: Runtime, held: Held, t_guard: float, now: float) -> None:
        rt._request(now)

    def after_failure(self, rt: Runtime, rec: RoundRecord, now: float) -> None:
        rt._sense_at = None
        rt._ask_again(now, rec.round)


class JustInTime(AtHandoff):
    """Ours: sense at handoff + max(0, T_guard - psi), the freshest frame that still fits."""

    def after_handoff(self, rt: Runtime, held: Held, t_guard: float, now: float) -> None:
        rt._sense_at = now + jit_offset(rt, held.guard, t_guard, now)
        if rt._sense_at <= now:
            rt._sense_at = None
            rt._request(now)
        else:
            rt._maybe_refresh(now)


def jit_offset(rt: Runtime, guard: tuple[ActionUnit, ...], t_guard: float, now: float,
               ahead: int = 0) -> float:
    """When to sense after the handoff: as late as the budget allows. Sensing after j of
    the guard's units sends their steps as frames, and a request of more frames takes
    longer; the latest moment whose budget, for the frames it sends, still ends by the
    guard's end. Not at a unit's predicted end (the unit may end a little early and add
    its frames): at least a tenth of the unit before it. ``ahead``: the steps that finish
    before the guard starts, sent as frames too. Until the budget is confident, at once."""
    if not rt.budget.confident:
        return 0.0
    ends = [0.0]
    for unit in guard:
        ends.append(ends[-1] + rt.durations.tau(unit))
    steps = [0]
    for unit in guard:
        steps.append(steps[-1] + unit.steps)
    for j in range(len(guard) - 1, -1, -1):
        frames = rt._frames_now() + ahead + steps[j]
        lead = rt.budget.psi(frames, now + ends[j] - rt.record.t_start)
        lead += rt.config.stop_margin_s
        at = t_guard - lead
        if at >= ends[j]:
            edge = ends[j + 1] - 0.1 * rt.durations.tau(guard[j])
            return max(ends[j], min(at, edge))
    return 0.0
