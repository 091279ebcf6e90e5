"""Implement the Robot and VelocityRobot ports for your own base, and run an episode on each.

Two pure-Python unicycles (no simulator), each run once under ``RealtimeDriver`` with an
in-process navigator, at ``TIME_SCALE`` wall seconds per robot second.

The threading contract of the ``Robot`` port (``livevln.ports.robot``) under the real-time
driver:

- ``execute(unit)`` runs on the driver's execution thread and **blocks until the unit is done**
  (or cut short by ``halt``); one unit at a time. Raising from it ends the episode (a fault).
- ``sense()`` runs on the inference thread, **while** ``execute`` may be running: it reports
  what the robot measures now, part-way through a unit included. Both share state: lock it.
- ``halt()`` may come from **any thread at any time** (the core's thread on a miss or at the
  end, an interrupt handler), also when nothing moves: it must return at once, make a running
  ``execute`` return early, and leave the robot able to execute the next unit.
- ``reset()`` is called before the episode, when nothing runs.

A ``VelocityRobot`` (``livevln.ports.velocity``) is lower level: every call may come from any
thread, ``command``/``stop``/``odometry`` never block, and the base brings itself to rest when
commands stop for ``cmd_timeout_s``. ``VelocityUnitRobot`` turns one into a ``Robot``.

Run: ``python examples/robot_port.py``.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord
from livevln.core.units import FORWARD, LEFT, STOP, ActionUnit, Kind, drop_steps, total_steps
from livevln.drivers.realtime import RealtimeDriver
from livevln.motion.chain import MotionMode
from livevln.motion.model import AxisLimits, Controller, MotionModel
from livevln.ports.navigator import NavReply, NavRequest
from livevln.ports.robot import InProgress
from livevln.ports.velocity import Odometry, VelocityLimits

TIME_SCALE = 0.1  # wall seconds per robot second: the episode runs 10 times faster
ROUTE = (FORWARD,) * 4 + (LEFT,) * 6 + (FORWARD,) * 4 + (STOP,)  # ends at (1, 1), facing +y
STEP_M, STEP_RAD = 0.25, math.radians(15.0)


class RouteNavigator:
    """The Navigator port in-process: the next 4 units of ROUTE after the pending prefix, after
    0.6 robot seconds of 'inference'. It counts the steps run from the observations."""

    def reset(self) -> None:
        self.done = 0

    def infer(self, request: NavRequest) -> NavReply:
        self.done += request.observation.steps_since_last
        time.sleep(0.6 * TIME_SCALE)
        rest, _ = drop_steps(ROUTE, self.done + total_steps(request.pending))
        return NavReply(request.round, tuple(rest[:4]) or (STOP,))


class UnitRobot:
    """The Robot port: a unicycle that runs whole units at ``speed`` m/s and ``turn_rate``
    rad/s (robot time), its pose interpolated while a unit runs."""

    def __init__(self, speed: float = 0.5, turn_rate: float = 0.8) -> None:
        self.speed, self.turn_rate = speed, turn_rate
        self._lock = threading.Lock()  # execute (execution thread) vs sense (inference thread)
        self._halted = threading.Event()
        self._pose = (0.0, 0.0, 0.0)
        self._running: tuple[ActionUnit, float, float] | None = None  # unit, start, duration

    def duration_s(self, unit: ActionUnit) -> float:
        if unit.kind is Kind.FORWARD:
            return unit.steps * STEP_M / self.speed
        return 0.0 if unit.is_stop else unit.steps * STEP_RAD / self.turn_rate

    def reset(self) -> None:
        with self._lock:
            self._pose, self._running = (0.0, 0.0, 0.0), None

    def execute(self, unit: ActionUnit) -> None:
        """Blocks for the unit's duration, or until ``halt``; the pose then is where it got."""
        duration = self.duration_s(unit)
        self._halted.clear()  # a halt before this unit does not cancel it
        with self._lock:
            self._running = (unit, time.monotonic(), duration)
        self._halted.wait(duration * TIME_SCALE)
        with self._lock:
            self._pose, self._running = self._now(), None

    def sense(self, in_progress: InProgress | None = None) -> dict[str, Any]:
        """The measured pose, part-way through a running unit (``in_progress`` is a hint for
        simulated robots; a real one ignores it)."""
        with self._lock:
            return {"pose": self._now()}

    def halt(self) -> None:
        self._halted.set()  # never blocks, safe from any thread

    def _now(self) -> tuple[float, float, float]:
        x, y, yaw = self._pose
        if self._running is None:
            return self._pose
        unit, start, duration = self._running
        done = min(1.0, (time.monotonic() - start) / (duration * TIME_SCALE)) if duration else 1
        if unit.kind is Kind.FORWARD:
            d = done * unit.steps * STEP_M
            return (x + d * math.cos(yaw), y + d * math.sin(yaw), yaw)
        sign = 1.0 if unit.kind is Kind.TURN_LEFT else -1.0
        return (x, y, yaw + sign * done * unit.steps * STEP_RAD)


class UnicycleBase:
    """The VelocityRobot port: a unicycle integrated at 100 Hz of robot time by its own thread,
    accelerating toward the latest command within ``limits``; stale commands mean braking."""

    def __init__(self, limits: VelocityLimits, cmd_timeout_s: float = 0.5) -> None:
        self.limits, self._timeout = limits, cmd_timeout_s
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._state = [0.0, 0.0, 0.0, 0.0, 0.0]  # x, y, yaw, v, omega
        self._cmd, self._cmd_t = (0.0, 0.0), -math.inf
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    @property
    def cmd_timeout_s(self) -> float:
        return self._timeout

    def _t(self) -> float:
        return (time.monotonic() - self._t0) / TIME_SCALE  # the robot's clock

    def reset(self) -> None:
        with self._lock:
            self._state, self._cmd, self._cmd_t = [0.0] * 5, (0.0, 0.0), -math.inf

    def command(self, v: float, omega: float) -> None:
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.stop()
            raise ValueError(f"velocity command must be finite, got v={v}, omega={omega}")
        lim = self.limits
        with self._lock:
            self._cmd = (max(-lim.max_v, min(v, lim.max_v)),
                         max(-lim.max_omega, min(omega, lim.max_omega)))
            self._cmd_t = self._t()

    def stop(self) -> None:
        with self._lock:
            self._cmd = (0.0, 0.0)

    def odometry(self) -> Odometry:
        with self._lock:
            return Odometry(self._t(), *self._state)

    def sense(self) -> dict[str, Any]:
        odo = self.odometry()
        return {"pose": (odo.x, odo.y, odo.yaw)}

    def close(self) -> None:
        self._closing.set()
        self._thread.join()

    def _loop(self) -> None:
        last = self._t()
        while not self._closing.wait(0.01 * TIME_SCALE):
            with self._lock:
                now = self._t()
                dt, last = now - last, now
                x, y, yaw, v, w = self._state
                stale = now - self._cmd_t > self._timeout  # the watchdog: rest without commands
                (tv, tw), lim = ((0.0, 0.0) if stale else self._cmd), self.limits
                dv = (lim.estop_accel if stale else lim.max_accel) * dt
                dw = (lim.estop_alpha if stale else lim.max_alpha) * dt
                v, w = v + max(-dv, min(tv - v, dv)), w + max(-dw, min(tw - w, dw))
                self._state = [x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt,
                               yaw + w * dt, v, w]


def report(name: str, record: EpisodeRecord, pose: Any) -> None:
    m = continuity_metrics(record)
    x, y, yaw = pose
    outcome = record.outcome.value if record.outcome else None
    print(f"{name}: {outcome}, {len(record.units)} units, pose x={x:.2f} y={y:.2f} "
          f"yaw={math.degrees(yaw):.0f} deg")
    print(f"  T_episode {m['t_episode']:.2f} s = T_execution {m['t_execution']:.2f} s + "
          f"T_wait {m['t_wait']:.2f} s; misses {m['n_miss']:.0f}, halts {m['n_halt']:.0f}")


if __name__ == "__main__":
    robot = UnitRobot()
    prior = DurationPrior(forward_per_step_s=robot.duration_s(FORWARD),
                          turn_per_step_s=robot.duration_s(LEFT))
    runtime = Runtime(make_config("livevln", "streamvln", prior))
    record = RealtimeDriver(runtime, RouteNavigator(), robot, time_scale=TIME_SCALE).run()
    report("Robot port (UnitRobot)", record, robot.sense()["pose"])

    model = MotionModel(Controller.VELOCITY, control_hz=20.0, dispatch_s=0.0, settle_s=0.0,
                        forward=AxisLimits(0.5, 1.0), turn=AxisLimits(0.8, 1.6))
    base = UnicycleBase(velocity_limits(model))
    units = VelocityUnitRobot(base, model, MotionMode.CONTINUOUS, time_scale=TIME_SCALE)
    try:  # the core tells it what is committed, so it keeps speed across unit boundaries
        runtime = Runtime(make_config("livevln", "streamvln", prior))
        record = RealtimeDriver(runtime, RouteNavigator(), units, time_scale=TIME_SCALE).run()
    finally:
        units.close()
        base.close()
    report("VelocityRobot port (UnicycleBase, continuous)", record, base.sense()["pose"])
