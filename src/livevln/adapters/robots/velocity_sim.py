"""The simulated velocity robot: the MuJoCo world's agent as a unicycle behind the VelocityRobot
port, stepped in virtual time (``advance``) or by its own real-time thread."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from livevln.adapters.robots.watchdog import CommandWatchdog
from livevln.core.errors import ConfigError
from livevln.ports.velocity import Odometry, VelocityLimits

if TYPE_CHECKING:
    from livevln.world.sim import Pose, World

DEFAULT_LIMITS = VelocityLimits()
TRACE_STEP_M = 0.05  # the trajectory keeps a point every 5 cm (and where the robot stops)
_EPS = 1e-9  # float slack on time and speed comparisons, far below one physics step


def _approach(current: float, target: float, max_delta: float) -> float:
    """``current`` moved toward ``target`` by at most ``max_delta``."""
    delta = target - current
    if abs(delta) <= max_delta * (1 + _EPS):  # lands exactly on the target despite float sums
        return target
    return current + math.copysign(max_delta, delta)


class SimVelocityRobot:
    """The world's agent driven by (v, omega) commands with acceleration limits and a watchdog
    (stale commands: braking at the emergency decelerations of ``limits``).

    Robot time is ``steps / physics_hz``. ``advance(dt)`` runs the physics for ``dt`` seconds of
    virtual time; ``start_realtime(time_scale)`` runs it on a daemon thread against the clock
    (robot time = wall time / ``time_scale``) until ``close()``. Every public method is
    thread-safe; none holds the lock for longer than one physics step (``sense`` with ``render``
    renders outside it). ``trajectory`` and ``speeds`` grow while the physics runs: copy them
    or read them after ``close()``.
    """

    def __init__(self, world: World, start: Pose, limits: VelocityLimits = DEFAULT_LIMITS,
                 cmd_timeout_s: float = 0.5, physics_hz: float = 100.0,
                 clock: Callable[[], float] | None = None, render: bool = False) -> None:
        if not (math.isfinite(physics_hz) and physics_hz > 0):
            raise ConfigError(f"velocity_sim.physics_hz must be a finite number > 0, "
                              f"got {physics_hz}")
        self.world = world
        self.start = start
        self.limits = limits
        self.physics_hz = physics_hz
        self.render = render
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._watchdog = CommandWatchdog(cmd_timeout_s)
        self._steps = 0
        self._target = 0.0  # robot time that virtual time has reached (>= the state's time)
        self._scale: float | None = None  # set while the real-time thread runs
        self._wall0 = 0.0
        self._t0 = 0.0
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._error: BaseException | None = None
        self._v = self._omega = 0.0
        self._cmd = (0.0, 0.0)
        self._bumped = self._in_contact = False
        self.trajectory: list[tuple[float, float]] = []
        self.speeds: list[tuple[float, float, float]] = []
        self.rest_since: float | None = 0.0
        """Robot time the base last came to rest (to one physics step); None while it moves."""
        self.reset()

    # ---- the port ------------------------------------------------------------------------

    @property
    def cmd_timeout_s(self) -> float:
        return self._watchdog.timeout_s

    def reset(self) -> None:
        """At ``start``, at rest, no command in force. The robot's clock does not rewind."""
        with self._lock:
            self.world.place(self.start)
            self._v = self._omega = 0.0
            self._cmd = (0.0, 0.0)
            self._watchdog = CommandWatchdog(self._watchdog.timeout_s)
            self._bumped = self._in_contact = False
            self.trajectory = [(self.start.x, self.start.y)]
            self.speeds = []
            self.rest_since = self._steps / self.physics_hz

    def command(self, v: float, omega: float) -> None:
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.stop()
            raise ValueError(f"velocity command must be finite, got v={v}, omega={omega}")
        lim = self.limits
        with self._lock:
            self._cmd = (min(max(v, -lim.max_v), lim.max_v),
                         min(max(omega, -lim.max_omega), lim.max_omega))
            self._watchdog.feed(self._now())

    def stop(self) -> None:
        with self._lock:
            self._cmd = (0.0, 0.0)

    def odometry(self) -> Odometry:
        with self._lock:
            pose = self.world.pose
            return Odometry(self._steps / self.physics_hz, pose.x, pose.y, pose.yaw,
                            self._v, self._omega)

    def sense(self) -> dict[str, Any]:
        """The pose and whether the agent hit anything since the previous frame."""
        with self._lock:
            pose = self.world.pose
            bumped, self._bumped = self._bumped, False
        frame: dict[str, Any] = {"pose": pose, "bumped": bumped}
        if self.render:
            frame["rgb"], frame["depth"] = self.world.render(pose)
        return frame

    @property
    def commanded(self) -> tuple[float, float]:
        """The (v, omega) in force: the latest command, clipped, or zero once it went stale."""
        with self._lock:
            return self._cmd

    # ---- virtual time --------------------------------------------------------------------

    def advance(self, dt: float) -> None:
        """Run the physics for ``dt`` seconds of robot time (whole steps; the rest carries)."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"advance needs a finite dt >= 0, got {dt}")
        with self._lock:
            if self._scale is not None:
                raise RuntimeError("advance() while the real-time thread runs; close() first")
            self._target += dt
        while True:
            with self._lock:  # one hold per step, so that commands get in between
                if not self._due(self._target):
                    return
                self._step()

    # ---- real time -----------------------------------------------------------------------

    def start_realtime(self, time_scale: float = 1.0) -> None:
        """Step the physics on a daemon thread; ``time_scale`` wall seconds per robot second."""
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be a finite number > 0, got {time_scale}")
        with self._lock:
            if self._thread is not None:
                raise RuntimeError("the real-time thread already runs")
            self._scale = time_scale
            self._wall0 = self._clock()
            self._t0 = self._target
            self._closing.clear()
            self._error = None
            self._thread = threading.Thread(target=self._loop, args=(time_scale,),
                                            name="livevln-velocity-sim", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Command zero velocity and stop the real-time thread (if any); virtual time goes on
        from where it stopped. Re-raises a failure of the physics thread."""
        self.stop()
        thread = self._thread
        if thread is None:
            return
        self._closing.set()
        thread.join()
        with self._lock:
            self._thread = None
            self._scale = None
            self._target = self._steps / self.physics_hz
        if self._error is not None:
            raise RuntimeError("the velocity robot's physics thread failed") from self._error

    def _loop(self, time_scale: float) -> None:
        try:
            while not self._closing.is_set():
                self._closing.wait(self._catch_up(time_scale))
        except Exception as exc:  # kept for close(): a dead thread must not pass unnoticed
            self._error = exc

    def _catch_up(self, time_scale: float) -> float:
        """Run every step that is due, one lock hold each; return the wall seconds until the
        next one."""
        while not self._closing.is_set():
            with self._lock:
                if not self._due(self._now()):
                    next_t = (self._steps + 1) / self.physics_hz
                    wall = self._wall0 + (next_t - self._t0) * time_scale
                    return max(0.0, wall - self._clock())
                self._step()
        return 0.0

    # ---- physics (the caller holds the lock) ---------------------------------------------

    def _now(self) -> float:
        if self._scale is None:
            return self._target
        return self._t0 + (self._clock() - self._wall0) / self._scale

    def _due(self, now: float) -> bool:
        return (self._steps + 1) / self.physics_hz <= now + _EPS

    def _step(self) -> None:
        dt = 1.0 / self.physics_hz
        t = (self._steps + 1) / self.physics_hz
        lim = self.limits
        accel, alpha = lim.max_accel, lim.max_alpha
        if self._watchdog.expired(t):  # stale commands: an emergency stop
            self._cmd = (0.0, 0.0)
            accel, alpha = lim.estop_accel, lim.estop_alpha
        was_moving = self._v != 0.0 or self._omega != 0.0
        self._v = _approach(self._v, self._cmd[0], accel * dt)
        self._omega = _approach(self._omega, self._cmd[1], alpha * dt)
        self._integrate(dt)
        self._steps += 1
        self.speeds.append((t, self._v, self._omega))
        if was_moving and self._v == 0.0 and self._omega == 0.0:
            self.rest_since = t
        elif self._v != 0.0 or self._omega != 0.0:
            self.rest_since = None
        self._trace(was_moving)

    def _integrate(self, dt: float) -> None:
        pose = self.world.pose
        if self._v != 0.0:
            pose, hit = self.world.move(pose, self._v * dt)
            # One collision per contact (sliding along a wall is one), not one per physics step.
            self.world.collisions += int(hit and not self._in_contact)
            self._in_contact = hit
            self._bumped = self._bumped or hit
        if self._omega != 0.0:
            pose = pose.turned(self._omega * dt)
        self.world.pose = pose

    def _trace(self, was_moving: bool) -> None:
        x, y = self.world.pose.x, self.world.pose.y
        last_x, last_y = self.trajectory[-1]
        moved = math.hypot(x - last_x, y - last_y)
        stopped = was_moving and self._v == 0.0 and self._omega == 0.0
        if moved >= TRACE_STEP_M or (stopped and moved > 0.0):
            self.trajectory.append((x, y))
