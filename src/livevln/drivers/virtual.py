"""Virtual-time driver: runs one episode of the core as a discrete-event simulation."""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from livevln.core.events import (
    End,
    Execute,
    Halt,
    ReplyStreamed,
    RequestSent,
    Role,
    Sense,
    Start,
    UnitDone,
    UnitStarted,
)
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import Runtime
from livevln.core.units import ActionUnit
from livevln.drivers.eventlog import EventLog
from livevln.drivers.replies import (
    RANK_DONE,
    RANK_REPLY,
    RANK_SENT,
    order_key,
    reply_event,
    wall_need_by,
)
from livevln.motion.chain import ChainMotion
from livevln.ports.navigator import Navigator, NavReply, NavRequest, Observation
from livevln.ports.robot import InProgress, Robot
from livevln.ports.timing import TimingModel
from livevln.ports.velocity import VelocityRobot

# A control tick ends a unit when it finds it done: it ranks as a unit end.
_RANKS = {"sent": RANK_SENT, "reply": RANK_REPLY, "streamed": RANK_REPLY, "done": RANK_DONE,
          "tick": RANK_DONE, "started": RANK_DONE}
SETTLE_TICKS = 1000
"""After the episode ends, a base still moving is stepped to rest for at most this many ticks."""


class SteppedBase(Robot, Protocol):
    """A unit-level base whose control law the driver steps on virtual time
    (``VelocityUnitRobot(..., stepped=True)``): ``begin`` a unit, ``step`` it one control step
    at a time (each returns the seconds until the next), until ``unit_done``."""

    @property
    def base(self) -> VelocityRobot: ...

    @property
    def active(self) -> bool: ...

    def commit(self, units: tuple[ActionUnit, ...]) -> None: ...

    def begin(self, unit: ActionUnit) -> None: ...

    def step(self) -> float: ...

    def unit_done(self) -> bool: ...

    def fraction(self) -> float: ...


@runtime_checkable
class Advancing(Protocol):
    """A velocity base whose physics runs in virtual time (``SimVelocityRobot``)."""

    def advance(self, dt: float) -> None: ...


class ReplyRoute(Protocol):
    """Where a driver's requests go when a server shared with other robots answers them (a
    fleet): it calls ``driver.deliver`` with the reply once the server has served it."""

    def submit(self, driver: VirtualDriver, reply: NavReply, frames: int, steps: int,
               need_by: float | None, now: float) -> None:
        """A request of ``frames`` new frames, sensed after ``steps`` steps, sent at ``now``,
        whose reply the robot needs by ``need_by`` (``Runtime.need_by``)."""
        ...


@dataclass(slots=True)
class _Running:
    seq: int
    unit: Any
    t_start: float
    duration: float
    token: int = 0  # the scheduled end that counts (a replanned unit ends at another time)


@dataclass(slots=True)
class VirtualTrace:
    """What the driver saw, beside the core's own record: for tests and timelines."""

    commands: list[tuple[float, Any]] = field(default_factory=list)
    requests: list[NavRequest] = field(default_factory=list)
    replies: list[tuple[float, NavReply]] = field(default_factory=list)


class VirtualDriver:
    """Drives ``runtime`` against a navigator and robot with durations from ``timing``.

    Deterministic: the same inputs and seeds give the same episode, event for event. Events
    at the same time are handled in the order of ``replies.order_key`` (a reply before a unit
    boundary). With ``log``, it writes the same JSONL event log as the real-time driver. With
    ``motion``, unit durations come from the base's motion (a chain of committed units crossed
    at speed, in continuous mode) instead of ``timing.unit_s``.

    With ``base`` (which must also be ``robot``), units run on a velocity base in virtual
    time: the driver tells it the commitment after every poll, ``begin``s each unit and steps
    its control law at control ticks, advancing the base's physics (``base.base.advance``) to
    every event's time; a unit ends at the tick that finds it done. Ticks run only while a
    unit runs or the base still moves.

    With ``route``, a request's reply comes back when ``route`` delivers it (``deliver``), not
    after ``timing.inference_s``: a fleet steps its drivers (``begin``, ``next_time``,
    ``step``, ``finish``) on one clock with the server they share.
    """

    def __init__(
        self,
        runtime: Runtime,
        navigator: Navigator,
        robot: Robot,
        timing: TimingModel,
        *,
        instruction: str = "",
        max_events: int = 200_000,
        log: EventLog | None = None,
        motion: ChainMotion | None = None,
        base: SteppedBase | None = None,
        route: ReplyRoute | None = None,
    ) -> None:
        self._physics = _physics(robot, motion, base)
        self.runtime = runtime
        self.navigator = navigator
        self.robot = robot
        self.timing = timing
        self.instruction = instruction
        self.max_events = max_events
        self.log = log
        self.motion = motion
        self.base = base
        self.route = route
        self.trace = VirtualTrace()
        self._heap: list[tuple[float, int, int, float, str, Any]] = []
        self._order = itertools.count()
        self._running: _Running | None = None
        self._steps_done = 0
        self._steps_at_last_sense = 0
        self._ended = False
        self._now = 0.0
        self._base_t = 0.0  # the virtual time the base's physics has reached
        self._tick_token = 0  # the scheduled tick that counts
        self._committed: tuple[ActionUnit, ...] = ()
        self._last_round: int | None = None  # the source round of the last unit issued

    def run(self) -> EpisodeRecord:
        self.begin()
        for _ in range(self.max_events):
            if self._ended:
                return self.finish()
            if self.next_time() is None:
                raise RuntimeError("virtual driver stalled: no event and no deadline")
            self.step()
        raise RuntimeError(f"episode did not end within {self.max_events} events")

    # ---- stepping, for a fleet on one clock ------------------------------------------------

    @property
    def ended(self) -> bool:
        return self._ended

    def begin(self) -> None:
        """Reset the navigator and the robot and start the episode at time 0."""
        self.navigator.reset()
        self.robot.reset()
        self._feed(Start(), 0.0)

    def next_time(self) -> float | None:
        """When ``step`` would act next; None while only a routed reply can wake it."""
        deadline = self.runtime.next_deadline()
        if self._deadline_first(deadline):
            return deadline
        return max(self._now, self._heap[0][3]) if self._heap else None

    def step(self) -> None:
        """Handle the next deadline or event."""
        deadline = self.runtime.next_deadline()
        if self._deadline_first(deadline):
            assert deadline is not None
            self._advance_base(deadline)
            self._poll(deadline)
            return
        _, _, _, t, kind, payload = heapq.heappop(self._heap)
        # Within the tie tolerance, order_key may put an event a hair after its successor.
        self._now = max(self._now, t)
        self._advance_base(self._now)
        self._on_event(kind, payload, self._now)

    def deliver(self, reply: NavReply, t: float) -> None:
        """A routed request's reply reaches the robot at (episode) time ``t``."""
        self._at(t, "reply", reply)

    def deliver_streamed(self, round: int, units: tuple[ActionUnit, ...], t: float) -> None:
        """A routed request's first ``units``, streamed ahead of its reply, reach the robot
        at (episode) time ``t``."""
        self._at(t, "streamed", ReplyStreamed(round, units))

    def finish(self) -> EpisodeRecord:
        """The episode has ended: bring a moving base to rest; the record."""
        self._settle_base()
        return self.runtime.record

    def _deadline_first(self, deadline: float | None) -> bool:
        return deadline is not None and (not self._heap or deadline <= self._heap[0][0])

    # ---- internals -------------------------------------------------------------------------

    def _at(self, t: float, kind: str, payload: Any) -> None:
        key, rank = order_key(t, _RANKS[kind])
        heapq.heappush(self._heap, (key, rank, next(self._order), t, kind, payload))

    def _feed(self, event: Any, now: float) -> None:
        if self.log is not None:
            self.log.event(now, event)
        self.runtime.handle(event, now)
        self._poll(now)

    def _poll(self, now: float) -> None:
        commands = self.runtime.poll(now)
        if self.base is not None:
            self._commit(now)  # before the commands: a unit reaches the base after its successors
        self._dispatch(commands, now)
        running = self._running
        if self.motion is not None and running is not None:
            # A held reply or a handoff may have committed more: the base need not slow down.
            t_done = self.motion.replan(now, self.runtime.committed)
            if t_done is not None:
                self._schedule_done(running, t_done)
        if self.log is not None:
            self.log.sync(self.runtime.record, self.runtime.open_rounds)

    def _schedule_done(self, running: _Running, t_done: float) -> None:
        running.token += 1
        running.duration = t_done - running.t_start
        self._at(t_done, "done", (running.seq, running.token))

    def _on_event(self, kind: str, payload: Any, now: float) -> None:
        if kind == "sent":
            request: NavRequest = payload
            self._feed(RequestSent(request.round), now)
            reply = self.navigator.infer(request)
            frames = request.observation.steps_since_last + 1
            steps = self._steps_at_last_sense  # steps run when it was sensed
            if self.route is not None:
                self.route.submit(self, reply, frames, steps,
                                  self.runtime.need_by(request.round), now)
                return
            latency = self.timing.inference_s(frames=frames, units=len(reply.units), t=now,
                                              steps=steps)
            self._at(now + latency, "reply", reply)
        elif kind == "streamed":
            self._feed(payload, now)
        elif kind == "reply":
            reply = payload
            self.trace.replies.append((now, reply))
            self._feed(reply_event(reply), now)
        elif kind == "tick":
            self._on_tick(payload, now)
        elif kind == "started":
            running = self._running
            if running is not None and running.seq == payload:
                self._feed(UnitStarted(payload), now)
        elif kind == "done":
            running = self._running
            if running is None or (running.seq, running.token) != payload:
                return  # cut short by the end of the episode, or replanned
            self._running = None
            if self.motion is not None:
                self.motion.done(now)
            self.robot.execute(running.unit)
            self._steps_done += running.unit.steps
            self._feed(UnitDone(running.seq), now)

    def _dispatch(self, commands: list[Any], now: float) -> None:
        for command in commands:
            self.trace.commands.append((now, command))
            if self.log is not None:
                self.log.command(now, command)
            if isinstance(command, Sense):
                self._sense(command, now)
            elif isinstance(command, Execute):
                release = (command.role is Role.GUARD and not command.unit.is_stop
                           and command.source_round != self._last_round)
                self._last_round = command.source_round
                running = _Running(command.seq, command.unit, now, 0.0)
                self._running = running
                if self.base is not None:
                    self.base.begin(command.unit)
                    self._schedule_tick(now)  # a new unit wakes the control loop at once
                elif self.motion is not None:
                    # A handoff's dead time: the new release waits on the command path, and
                    # the core counts it as waiting (UnitStarted), not as this unit's run.
                    held = self.motion.handoff_delay(now, release)
                    running.t_start = now + held
                    t_done = self.motion.start(running.t_start, command.unit,
                                               self.runtime.committed)
                    if held > 0:
                        self._at(running.t_start, "started", command.seq)
                    self._schedule_done(running, t_done)
                else:
                    self._schedule_done(running, now + self.timing.unit_s(command.unit))
            elif isinstance(command, Halt):
                self.robot.halt()
            elif isinstance(command, End):
                self._running = None
                if self.motion is not None:
                    self.motion.halt(now)
                self.robot.halt()
                self._ended = True

    def _sense(self, command: Sense, now: float) -> None:
        in_progress = None
        running = self._running
        if running is not None:
            if self.base is not None:
                fraction = self.base.fraction()
            elif self.motion is not None:
                fraction = self.motion.fraction(now)
            else:
                fraction = (now - running.t_start) / running.duration if running.duration else 0.0
            in_progress = InProgress(running.unit, min(max(fraction, 0.0), 1.0))
        frame = self.robot.sense(in_progress)
        obs = Observation(
            round=command.round,
            t=now,
            frame=frame,
            steps_since_last=self._steps_done - self._steps_at_last_sense,
        )
        self._steps_at_last_sense = self._steps_done
        # The robot knows how far the running unit really got; the core only estimated it.
        progress = command.progress
        if command.pending and in_progress is not None:
            progress = in_progress.fraction
        request = NavRequest(
            round=command.round,
            observation=obs,
            pending=command.pending,
            progress=progress,
            instruction=self.instruction,
            need_by_s=wall_need_by(self.runtime.need_by(command.round), now),
        )
        self.trace.requests.append(request)
        self._at(now + self.timing.sense_s(), "sent", request)

    # ---- a velocity base stepped in virtual time ------------------------------------------

    def _commit(self, now: float) -> None:
        """Tell the base what is committed; a change wakes its control loop (as in real time)."""
        assert self.base is not None
        committed = self.runtime.committed
        self.base.commit(committed)
        if committed != self._committed and self._running is not None:
            self._schedule_tick(now)
        self._committed = committed

    def _schedule_tick(self, t: float) -> None:
        self._tick_token += 1
        self._at(t, "tick", self._tick_token)

    def _on_tick(self, token: int, now: float) -> None:
        """One control step; the unit ends here if the step found it done."""
        base = self.base
        if base is None or token != self._tick_token or self._ended:
            return  # superseded by an earlier wake-up, or the episode is over
        hold = base.step()
        running = self._running
        if running is not None and base.unit_done():
            self._running = None
            self._steps_done += running.unit.steps
            self._feed(UnitDone(running.seq), now)
        if token == self._tick_token and not self._ended and base.active:
            self._schedule_tick(now + hold)  # no new unit woke the loop meanwhile

    def _advance_base(self, t: float) -> None:
        """Run the base's physics up to virtual time ``t``."""
        if self._physics is not None and t > self._base_t:
            self._physics.advance(t - self._base_t)
            self._base_t = t

    def _settle_base(self) -> None:
        """The episode is over: a base that still moves brakes to rest (its path counts)."""
        base, physics = self.base, self._physics
        if base is None or physics is None:
            return
        for _ in range(SETTLE_TICKS):
            if not base.active:
                return
            hold = base.step()
            physics.advance(hold)
            self._base_t += hold


def _physics(robot: Robot, motion: ChainMotion | None, base: SteppedBase | None
             ) -> Advancing | None:
    """The physics a stepped base runs on, checked; None without a base."""
    if base is None:
        return None
    if motion is not None:
        raise ValueError("motion and base are exclusive: a velocity base times its own units")
    if robot is not base:
        raise ValueError("with base, robot must be that same base (it senses and halts)")
    physics = base.base
    if not isinstance(physics, Advancing):
        raise TypeError(f"the base's velocity robot ({type(physics).__name__}) cannot run in "
                        f"virtual time: it has no advance(dt)")
    return physics
