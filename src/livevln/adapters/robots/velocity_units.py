"""Units on a velocity-command base: the unit-level Robot port over a VelocityRobot, whose control
loop tracks the same reference as virtual time (ChainMotion), so that continuous motion runs in
real time, or, stepped by a virtual-time driver, in virtual time."""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from livevln.core.errors import RobotError
from livevln.core.units import ActionUnit, Kind
from livevln.motion.chain import ChainMotion, MotionMode
from livevln.motion.model import MotionModel
from livevln.ports.robot import InProgress
from livevln.ports.velocity import Odometry, VelocityLimits, VelocityRobot

TOLERANCE = 0.02
"""A unit that ends at rest is done this close to its end (a fraction of one primitive step)."""
REST_FRACTION = 0.01
"""At rest: both measured speeds under this fraction of their limits."""
STALL_S = 0.5
"""A unit whose base makes no progress for this long while its reference runs ahead is done:
the base is blocked (it hit something), and it is brought to rest."""
GAIN = 3.0
"""Proportional correction, in 1/s: commanded speed per unit of position error."""
EXECUTE_FACTOR = 4.0
EXECUTE_MARGIN_S = 2.0
"""``execute`` waits at most ``EXECUTE_FACTOR`` times a unit's predicted duration plus
``EXECUTE_MARGIN_S`` (robot seconds, on the wall clock): a unit ends by odometry on the robot's
clock, so one whose clock stopped (unstamped odometry, a frozen /clock) would never end."""


def velocity_limits(model: MotionModel) -> VelocityLimits:
    """A velocity base with the motion model's limits (forward and turn axes) and the default
    emergency deceleration (or the driving one, where that is harder)."""
    default = VelocityLimits()
    return VelocityLimits(max_v=model.forward.max_velocity, max_omega=model.turn.max_velocity,
                          max_accel=model.forward.max_acceleration,
                          max_alpha=model.turn.max_acceleration,
                          estop_accel=max(default.estop_accel, model.forward.max_acceleration),
                          estop_alpha=max(default.estop_alpha, model.turn.max_acceleration))


class _Phase(enum.Enum):
    IDLE = "idle"  # no run: zero velocity is streamed
    RUNNING = "running"  # a unit executes: execute() waits for its end
    COASTING = "coasting"  # the unit ended at speed: the run goes on into the committed units


class VelocityUnitRobot:
    """Executes units on a ``VelocityRobot`` by streaming (v, omega) from a control thread.

    The reference is ``ChainMotion``'s plan on the robot's clock (``odometry().t``): ``start``
    when a unit is issued, ``replan`` when ``commit`` changes what follows it. Every control
    period (``model.control_hz`` of robot time, and at a unit's predicted end) the thread
    commands the planned speed one command ahead plus ``gain`` times the position error, the
    measured progress being the distance along the run (forward) or the accumulated yaw change
    (turns, left positive), never more than lets the base stop by the end of the plan. A unit
    is done when that progress reaches its end; when the run stops there, once at rest and
    settled. As in virtual time, a unit issued the moment the previous one ended needs no new
    command path (the run goes on into it when it was committed); after a halt a unit starts
    ``dispatch_s`` later. Between units and while halted it streams zero velocity.

    ``time_scale`` is wall seconds per robot second (it paces the thread and the capture, and
    scales ``execute``'s limit); ``capture_s`` draws the robot seconds a frame takes to capture
    and send.

    ``execute`` waits at most ``time_limit_s(unit)`` of the wall clock: past it (the base's
    odometry clock stopped, or the base cannot follow the model at all) the base is stopped and
    ``RobotError`` names the unit and the limit.

    ``stepped``: no control thread; a virtual-time driver runs the same control law itself,
    ``begin`` a unit, then ``step`` (one control step) until ``unit_done``, advancing the base
    by what each step returns. ``reset`` then starts no thread, ``execute`` is refused, and the
    driver times the capture (``capture_s`` must be None).
    """

    _chain: ChainMotion
    _phase: _Phase
    _unit: ActionUnit | None
    _kind: Kind | None  # the axis of the run
    _sign: float
    _progress: float  # measured, from the run's start (m or rad)
    _unit_start: float  # the running unit, in run coordinates
    _unit_end: float
    _tol: float
    _committed: tuple[ActionUnit, ...]
    _streaming: bool  # a unit ended and no halt came since: the next one needs no dispatch
    _next: ActionUnit | None  # the committed unit the run goes on into
    _t_handover: float
    _rest_since: float | None
    _moved: tuple[float, float]  # (t, progress) when the progress last grew
    _last: Odometry | None

    def __init__(self, base: VelocityRobot, model: MotionModel, mode: MotionMode, *,
                 time_scale: float = 1.0, capture_s: Callable[[], float] | None = None,
                 gain: float = GAIN, stepped: bool = False) -> None:
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be a finite number > 0, got {time_scale}")
        if stepped and capture_s is not None:
            raise ValueError("a stepped VelocityUnitRobot is timed by its driver: "
                             "capture_s must be None")
        self.base = base
        self.model = model
        self.mode = mode
        self.time_scale = time_scale
        self.capture_s = capture_s
        self.gain = gain
        self.period_s = 1.0 / model.control_hz
        self.stepped = stepped
        self.halts = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._finished: threading.Event | None = None
        self._issued: threading.Event | None = None  # the unit begin() issued; set once done
        self._clear()

    # ---- the Robot port ------------------------------------------------------------------

    def reset(self) -> None:
        with self._lock:
            self._release()
            self.base.reset()
            self._clear()
            self._issued = None
        if not self.stepped:
            self._ensure_running()

    def sense(self, in_progress: InProgress | None = None) -> Any:
        """The base's frame; a real base reports what it measures, so ``in_progress`` is
        ignored."""
        frame = self.base.sense()
        delay = self.capture_s() if self.capture_s is not None else 0.0
        if delay > 0:
            time.sleep(delay * self.time_scale)
        return frame

    def execute(self, unit: ActionUnit) -> None:
        """Run ``unit``; returns once it is done (or halted)."""
        if unit.is_stop:
            return
        if self.stepped:
            raise RuntimeError("execute() on a stepped VelocityUnitRobot: it has no control "
                               "thread; drive it with begin(), step() and unit_done()")
        self._ensure_running()
        limit = self.time_limit_s(unit)
        finished = self._issue(unit)
        self._wake.set()
        if not finished.wait(limit):
            self._time_out(unit, finished, limit)
        with self._lock:
            self._check_failed()

    def time_limit_s(self, unit: ActionUnit) -> float:
        """The wall seconds ``execute`` waits for ``unit``: ``EXECUTE_FACTOR`` times its
        predicted duration (from rest to rest, ``model.discrete_s``, plus braking from full
        speed, for a unit issued while the base still brakes) plus ``EXECUTE_MARGIN_S`` and the
        stall check's ``STALL_S``, robot seconds times ``time_scale``."""
        margin = EXECUTE_MARGIN_S + STALL_S
        return (EXECUTE_FACTOR * self._predicted_s(unit) + margin) * self.time_scale

    def _predicted_s(self, unit: ActionUnit) -> float:
        """Robot seconds ``unit`` takes at most as planned: from rest to rest, after braking."""
        return self.model.discrete_s(unit) + self.model.braking_s

    def _time_out(self, unit: ActionUnit, finished: threading.Event, limit: float) -> None:
        """``unit`` ran past its limit: stop the base, end the unit, raise."""
        with self._lock:
            if finished.is_set():  # it ended as the wait gave up
                return
            try:
                self.base.stop()  # first: nothing below may keep the base moving
                stopped = "the base was told to stop"
            except Exception as exc:
                stopped = f"stopping the base failed too ({type(exc).__name__}: {exc})"
            finally:  # the control thread streams zero from now on
                self._phase, self._unit, self._next, self._streaming = (_Phase.IDLE, None, None,
                                                                        False)
                self._release()
        raise RobotError(
            f"velocity units: {unit} did not end within {limit:.3g} s of the wall clock "
            f"({EXECUTE_FACTOR:g} x its predicted {self._predicted_s(unit):.3g} s + "
            f"{EXECUTE_MARGIN_S + STALL_S:g} s of robot time, at time_scale "
            f"{self.time_scale:g}); {stopped}. Does the base's odometry clock advance "
            f"(odometry().t), and can the base reach the model's speeds?")

    def halt(self) -> None:
        """Command zero velocity now; a unit that runs is cut short."""
        with self._lock:
            self.halts += 1
            try:
                self.base.stop()  # first: nothing below may keep the base moving
            finally:
                self._phase, self._unit, self._next, self._streaming = (_Phase.IDLE, None, None,
                                                                        False)
                self._release()
            self._chain.halt(self.base.odometry().t)

    def commit(self, units: tuple[ActionUnit, ...]) -> None:
        """The units committed after the running one (``Runtime.committed``)."""
        units = tuple(units)
        with self._lock:
            if units == self._committed:
                return  # the driver calls after every event; most change nothing
            self._committed = units
            if self._phase is _Phase.RUNNING:
                self._chain.replan(self.base.odometry().t, self._committed)
        self._wake.set()

    # ---- stepped by a virtual-time driver (no control thread) -----------------------------

    def begin(self, unit: ActionUnit) -> None:
        """Issue ``unit`` and return at once: what ``execute`` does before it blocks. Then
        ``step`` until ``unit_done``."""
        self._require_no_thread("begin")
        if unit.is_stop:
            self._issued = threading.Event()
            self._issued.set()
            return
        self._issued = self._issue(unit)

    def step(self) -> float:
        """One control step at the base's time; returns the robot seconds until the next
        (the driver advances the base by that much, then steps again)."""
        self._require_no_thread("step")
        return self._tick()

    def unit_done(self) -> bool:
        """The unit ``begin`` issued has ended (done, blocked or halted)."""
        self._require_no_thread("unit_done")
        return self._issued is not None and self._issued.is_set()

    @property
    def active(self) -> bool:
        """A unit runs or the base still moves: control steps are due."""
        with self._lock:
            if self._phase is _Phase.RUNNING:
                return True
            odo = self.base.odometry()
            return odo.v != 0.0 or odo.omega != 0.0

    def fraction(self) -> float:
        """How much of the running unit the base has covered, as measured (0 between units)."""
        with self._lock:
            if self._phase is not _Phase.RUNNING:
                return 0.0
            self._measure(self.base.odometry())
            span = self._unit_end - self._unit_start
            done = (self._progress - self._unit_start) / span if span > 0 else 0.0
            return min(1.0, max(0.0, done))

    def _require_no_thread(self, name: str) -> None:
        if self._thread is not None:
            raise RuntimeError(f"{name}() steps a VelocityUnitRobot without its control thread, "
                               f"but the thread runs (reset() or execute() started it); "
                               f"construct it with stepped=True")

    def close(self) -> None:
        """Stop the control thread and command zero velocity (the base itself stays open)."""
        self._closing.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            self._release()
        self.base.stop()

    # ---- units (the caller holds the lock) -----------------------------------------------

    def _clear(self) -> None:
        self._chain = ChainMotion(self.model, self.mode)
        self._phase, self._unit, self._kind, self._sign = _Phase.IDLE, None, None, 1.0
        self._progress = self._unit_start = self._unit_end = self._tol = 0.0
        self._committed, self._next, self._t_handover, self._streaming = (), None, 0.0, False
        self._rest_since, self._moved, self._last = None, (0.0, 0.0), None

    def _issue(self, unit: ActionUnit) -> threading.Event:
        """Begin ``unit``; the event is set when it ends."""
        finished = threading.Event()
        with self._lock:
            self._check_failed()
            self._begin(unit)
            self._finished = finished
        return finished

    def _begin(self, unit: ActionUnit) -> None:
        """Plan ``unit`` as virtual time does: issued the moment the previous unit ended, it
        needs no new command path (the run goes on into it when it was committed); after a
        halt it is a new run that starts ``dispatch_s`` later."""
        odo = self.base.odometry()
        self._measure(odo)
        streaming = self._streaming
        if streaming and self._phase is _Phase.COASTING and unit == self._next:
            t = self._t_handover  # where the reference crossed: it goes on without a jump
            self._unit_start = self._unit_end
        else:
            t = odo.t
            self._new_run(unit.kind)
            if not streaming:
                self._chain.halt(t)
        if streaming:
            self._chain.done(t)
        self._chain.start(t, unit, self._committed)
        self._unit, self._next, self._phase = unit, None, _Phase.RUNNING
        self._unit_end = self._unit_start + self.model.magnitude(unit)
        self._rest_since, self._moved = None, (odo.t, self._progress)

    def _new_run(self, kind: Kind) -> None:
        self._kind = kind
        self._sign = -1.0 if kind is Kind.TURN_RIGHT else 1.0
        self._progress = self._unit_start = 0.0
        self._tol = TOLERANCE * self.model.magnitude(ActionUnit(kind, 1))

    def _finish(self, t: float, coasting: bool) -> None:
        """The running unit is done at ``t``; the run goes on (``coasting``) or stopped."""
        self._streaming = self.mode is MotionMode.CONTINUOUS
        self._next = self._committed[0] if coasting and self._committed else None
        self._t_handover = min(self._chain.t_done, t)
        self._phase = _Phase.COASTING if coasting else _Phase.IDLE
        self._unit = None
        self._release()

    def _block(self, t: float) -> None:
        """No progress although the reference runs ahead: the base is blocked; rest."""
        self._chain.halt(t)
        self._finish(t, coasting=False)
        self._streaming = False

    def _release(self) -> None:
        finished, self._finished = self._finished, None
        if finished is not None:
            finished.set()

    def _check_failed(self) -> None:
        if self._error is not None:
            err = self._error
            raise RuntimeError(f"the velocity unit robot's control thread failed: "
                               f"{type(err).__name__}: {err}") from err

    # ---- the control loop ----------------------------------------------------------------

    def _ensure_running(self) -> None:
        with self._lock:
            if self._thread is not None or self._closing.is_set():
                return
            self._thread = threading.Thread(target=self._loop, name="livevln-velocity-units",
                                            daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._closing.is_set():
                self._wake.clear()
                self._wake.wait(self._tick() * self.time_scale)
        except Exception as exc:  # kept for execute(): a dead loop must not hang the driver
            with self._lock:
                self._error = exc
                self._release()
            try:
                self.base.stop()
            except Exception as stop_exc:  # the base is gone: execute() reports the first error
                exc.add_note(f"stopping the base failed too: {type(stop_exc).__name__}: "
                             f"{stop_exc}")

    def _tick(self) -> float:
        """One control step; returns the robot seconds until the next."""
        with self._lock:
            odo = self.base.odometry()
            self._measure(odo)
            if self._phase is _Phase.RUNNING:
                self._check_end(odo)
            if self._phase is _Phase.IDLE or self._kind is None:
                self.base.command(0.0, 0.0)
                return self.period_s
            hold = self._hold(odo)
            speed = self._sign * self._speed(odo.t, hold)
            if self._kind is Kind.FORWARD:
                self.base.command(speed, 0.0)
            else:
                self.base.command(0.0, speed)
            return hold

    def _measure(self, odo: Odometry) -> None:
        last, self._last = self._last, odo
        if last is None or self._kind is None:
            return
        if self._kind is Kind.FORWARD:
            self._progress += math.hypot(odo.x - last.x, odo.y - last.y)
        else:
            self._progress += self._sign * math.remainder(odo.yaw - last.yaw, math.tau)

    def _check_end(self, odo: Odometry) -> None:
        t = odo.t
        if self._progress > self._moved[1] + self._tol / 5:
            self._moved = (t, self._progress)
        if self._goes_on():
            if self._progress >= self._unit_end:
                self._finish(t, coasting=True)
            elif self._stalled(t):
                self._block(t)
            return
        if self._blends() and self._progress >= self._unit_end - self._braking_m(odo):
            # Blended corner: done as braking starts; the base brakes on its own (zero is
            # commanded) through the rest of the unit while the committed turn begins.
            self._finish(t, coasting=False)
            return
        if self._progress >= self._unit_end - self._tol and self._at_rest(odo):
            self._rest_since = t if self._rest_since is None else self._rest_since
            if t >= self._rest_since + self._settle_s() - 1e-9:
                self._finish(t, coasting=False)
            return
        self._rest_since = None
        if self._stalled(t):
            self._block(t)

    def _blends(self) -> bool:
        """A forward run that ends here hands over to a committed turn, with blending on."""
        return (self.model.blend_turns and self.mode is MotionMode.CONTINUOUS
                and self._kind is Kind.FORWARD and self._chain.hands_over)

    def _braking_m(self, odo: Odometry) -> float:
        return odo.v * odo.v / (2 * self.model.forward.max_acceleration)

    def _goes_on(self) -> bool:
        """The plan carries the run past the running unit's end."""
        return self._unit_start + self._chain.run_end > self._unit_end + 1e-9

    def _stalled(self, t: float) -> bool:
        reference = self._unit_start + self._chain.reference(t)[0]
        return reference - self._progress > self._tol and t - self._moved[0] >= STALL_S

    def _at_rest(self, odo: Odometry) -> bool:
        return (abs(odo.v) < REST_FRACTION * self.model.forward.max_velocity
                and abs(odo.omega) < REST_FRACTION * self.model.turn.max_velocity)

    def _settle_s(self) -> float:
        return 0.0 if self._chain.hands_over else self.model.stop_settle_s

    def _hold(self, odo: Odometry) -> float:
        """How long the next command holds: a period, less when the unit ends or the
        reference changes its acceleration before."""
        hold = self.period_s
        change = self._chain.next_change(odo.t)
        if change is not None:
            hold = min(hold, change - odo.t)
        if self._phase is _Phase.RUNNING and self._kind is not None:
            speed = abs(odo.v) if self._kind is Kind.FORWARD else abs(odo.omega)
            remaining = self._unit_end - self._progress
            stops = not self._goes_on() and remaining <= self._tol
            if speed > 0 and stops:  # the predicted rest
                hold = min(hold, speed / self.model.limits(self._kind).max_acceleration)
            elif speed > 0 and remaining > 0:  # the predicted crossing
                hold = min(hold, remaining / speed)
            if self._rest_since is not None:
                hold = min(hold, self._rest_since + self._settle_s() - odo.t)
        return max(hold, self.period_s / 20)

    def _speed(self, t: float, hold: float) -> float:
        """The speed to hold from ``t`` for ``hold``: the reference's at ``t + hold`` plus the
        correction, capped so that the base can still stop by the end of the plan."""
        assert self._kind is not None
        axis = self.model.limits(self._kind)
        position, _ = self._chain.reference(t)
        _, ahead = self._chain.reference(t + hold)
        error = self._unit_start + position - self._progress
        if ahead <= 0 and abs(error) <= self._tol:
            return 0.0  # at rest at the end of the plan
        room = max(0.0, self._unit_start + self._chain.run_end - self._progress)
        a_hold = axis.max_acceleration * hold
        cap = math.sqrt(a_hold * a_hold + 2 * axis.max_acceleration * room) - a_hold
        return min(max(ahead + self.gain * error, 0.0), cap, axis.max_velocity)
