"""Execution of the committed units in virtual time: each unit from rest to rest (discrete), or
the chain of committed units tracked as one reference, crossing boundaries at speed
(continuous)."""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from livevln.core.units import ActionUnit, Kind
from livevln.motion.model import MotionModel, capped
from livevln.motion.profile import Segment, end_time, plan_to_rest, state_at, time_at


class MotionMode(enum.Enum):
    """How units follow each other on the robot."""

    DISCRETE = "discrete"  # every unit starts and ends at rest (the native loops)
    CONTINUOUS = "continuous"  # committed units of one kind are one run; no stop between them


@dataclass(slots=True)
class Trace:
    """What the base did, as constant-acceleration pieces of forward or turning motion."""

    pieces: list[tuple[Kind, Segment]] = field(default_factory=list)


class ChainMotion:
    """The base of a virtual-time robot. ``start`` a unit with the units committed after it,
    ``replan`` when that commitment grows, ``done`` when its end time comes.

    Continuous mode never carries more speed than lets the base stop by the end of what is
    committed: the run is planned to rest at its committed end and only extended when more is
    committed, so a late reply never moves the robot past the guard. Turns are in place: a
    forward run and a turn never share a run (the grammar's geometry is kept).
    """

    def __init__(self, model: MotionModel, mode: MotionMode,
                 speed_factor: Callable[[], float] = lambda: 1.0) -> None:
        self.model = model
        self.mode = mode
        self.speed_factor = speed_factor
        self.trace = Trace()
        self._kind: Kind | None = None  # the axis in motion after the last unit, None at rest
        self._v = 0.0
        self._factor = 1.0
        self._unit: ActionUnit | None = None
        self._unit_len = 0.0
        self._length = 0.0
        self._t_move = 0.0
        self._v_start = 0.0
        self._segments: list[Segment] = []
        self._recorded = {True: 0.0, False: 0.0}  # forward / turning motion traced up to here
        self._last_done: float | None = None
        self._hands_over = False
        self._blending = False  # the running unit ends as it starts braking into a turn
        self.t_done = 0.0

    def start(self, now: float, unit: ActionUnit, committed: Sequence[ActionUnit]) -> float:
        """Issue ``unit`` at ``now``; returns when it will be done."""
        # A continuous base hands over from the unit that just ended without a new command
        # path (its reference was already extended); after a wait it starts like any other.
        streaming = self.mode is MotionMode.CONTINUOUS and self._last_done == now
        if not (streaming and self._kind is unit.kind and self._v > 1e-9):
            self._v, self._factor = 0.0, capped(self.speed_factor())  # a new run: its noise
        self._unit, self._unit_len = unit, self.model.magnitude(unit)
        self._t_move = now if streaming else now + self.model.dispatch_s
        self._v_start = self._v
        axis = unit.kind is Kind.FORWARD
        self._recorded[axis] = max(self._recorded[axis], now)
        return self._plan(self._t_move, 0.0, self._v, committed)

    def handoff_delay(self, now: float, release: bool) -> float:
        """How long a unit issued at ``now`` waits on the command path before it can start:
        the model's ``handoff_s`` for the first unit of a new release (``release``), except
        where a continuous base streams into it (the unit was committed before the boundary,
        so its reference was extended without a new command)."""
        if not release or self.model.handoff_s <= 0:
            return 0.0
        if self.mode is MotionMode.CONTINUOUS and self._last_done == now:
            return 0.0
        return self.model.handoff_s

    def replan(self, now: float, committed: Sequence[ActionUnit]) -> float | None:
        """The commitment after the running unit changed: the new end time, or None."""
        if self._unit is None or self.mode is MotionMode.DISCRETE:
            return None
        if (abs(self._run_length(committed) - self._length) < 1e-12
                and _hands_over(committed) == self._hands_over):
            return None
        if now <= self._t_move:
            return self._plan(self._t_move, 0.0, self._v_start, committed)
        self._record(now)
        s, v = state_at(self._segments, now)
        return self._plan(now, s, v, committed)

    def done(self, now: float) -> None:
        """The running unit reached its end at ``now``."""
        if self._unit is None:
            return
        if self._blending:
            # The base brakes through the corner while the turn starts: its braking is motion
            # that happens, and the next unit (a turn) starts from rest on its own axis.
            self._record(end_time(self._segments))
            self._kind, self._v = None, 0.0
        else:
            self._record(now)
            _, v = state_at(self._segments, now) if self._segments else (0.0, 0.0)
            self._kind, self._v = (self._unit.kind, v) if v > 1e-9 else (None, 0.0)
        self._unit = None
        self._last_done = now

    def halt(self, now: float) -> None:
        """Zero motion: whatever runs is cut (the episode ended, a limit struck)."""
        if self._unit is not None:
            self._record(now)
        self._unit, self._kind, self._v = None, None, 0.0

    @property
    def run_end(self) -> float:
        """Where the current plan comes to rest, from the running unit's start (m or rad)."""
        return self._length

    @property
    def hands_over(self) -> bool:
        """The run ends with the running unit and a committed unit of another kind follows at
        once: the base need not settle before it."""
        return self._hands_over

    def reference(self, now: float) -> tuple[float, float]:
        """The planned position (from the running unit's start) and speed at ``now``, on the
        last plan (kept after ``done`` and ``halt`` until the next ``start``; at rest without
        one)."""
        if not self._segments:
            return 0.0, 0.0
        return state_at(self._segments, now)

    def next_change(self, now: float) -> float | None:
        """The first time after ``now`` at which the planned acceleration changes (a segment
        starts or ends), None once the plan is over: a controller that commands speeds in
        steps lands on these to follow the plan exactly."""
        times = (t for seg in self._segments for t in (seg.t0, seg.t1) if t > now + 1e-9)
        return min(times, default=None)

    def fraction(self, now: float) -> float:
        """How much of the running unit is done at ``now`` (for sensing part-way)."""
        if self._unit is None or self._unit_len <= 0 or not self._segments:
            return 0.0
        s, _ = state_at(self._segments, now)
        return min(1.0, max(0.0, s / self._unit_len))

    # ---- internals ---------------------------------------------------------------------------

    def _run_length(self, committed: Sequence[ActionUnit]) -> float:
        assert self._unit is not None
        length = self._unit_len
        if self.mode is MotionMode.CONTINUOUS:
            for unit in committed:
                if unit.kind is not self._unit.kind:
                    break
                length += self.model.magnitude(unit)
        return length

    def _plan(self, t: float, s: float, v: float, committed: Sequence[ActionUnit]) -> float:
        assert self._unit is not None
        if self._unit.is_stop:
            self._segments, self.t_done = [], t
            return t
        axis = self.model.limits(self._unit.kind)
        self._length = self._run_length(committed)
        self._hands_over = self._blending = False
        self._segments = plan_to_rest(t, s, v, self._length, axis.max_velocity * self._factor,
                                      axis.max_acceleration)
        if self._length <= self._unit_len + 1e-12:
            # The run ends with this unit. With nothing committed after it the base stops and
            # settles; a continuous base turns in place at once into a committed turn.
            self._hands_over = self.mode is MotionMode.CONTINUOUS and _hands_over(committed)
            self._blending = (self._hands_over and self.model.blend_turns
                              and self._unit.kind is Kind.FORWARD and len(self._segments) > 1)
            if self._blending:
                # Done as braking starts: the committed turn begins while the base brakes.
                self.t_done = max(t, self._segments[-1].t0)
                return self.t_done
            settle = 0.0 if self._hands_over else self.model.stop_settle_s
            self.t_done = max(t, end_time(self._segments)) + settle
        else:
            self.t_done = time_at(self._segments, self._unit_len)
        return self.t_done

    def _record(self, until: float) -> None:
        """Append the planned motion between the last recorded time and ``until``."""
        assert self._unit is not None
        axis = self._unit.kind is Kind.FORWARD
        for seg in self._segments:
            lo, hi = max(seg.t0, self._recorded[axis]), min(seg.t1, until)
            if hi - lo > 1e-12:
                s0, v0 = seg.at(lo)
                self.trace.pieces.append((self._unit.kind, Segment(lo, hi - lo, s0, v0, seg.a)))
        self._recorded[axis] = max(self._recorded[axis], until)


def _hands_over(committed: Sequence[ActionUnit]) -> bool:
    """A unit of another kind is committed next: a continuous base need not settle first."""
    return bool(committed) and not committed[0].is_stop
