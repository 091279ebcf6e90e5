"""A velocity base that remembers where it went: the trajectory and speeds its odometry showed."""

from __future__ import annotations

import math
import threading
from typing import Any

from livevln.ports.velocity import Odometry, VelocityRobot

STEP_M = 0.05  # a trajectory point every 5 cm of travel


class OdometryTrail:
    """The ``VelocityRobot`` port around ``base``, keeping what every ``odometry()`` read showed.

    On a real robot no world knows the path: the controller reads odometry at its control rate,
    and this keeps a point every ``STEP_M`` of travel (``trajectory``) and (t, v, omega) at most
    every ``sample_s`` of robot time (``speeds``). ``reset`` starts both afresh (before it resets
    the base). Thread-safe.
    """

    def __init__(self, base: VelocityRobot, sample_s: float = 0.05) -> None:
        self.base = base
        self.sample_s = sample_s
        self.trajectory: list[tuple[float, float]] = []
        self.speeds: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()

    @property
    def cmd_timeout_s(self) -> float:
        return self.base.cmd_timeout_s

    def reset(self) -> None:
        """Start the trail afresh, then reset the base: an episode whose reset fails reports
        no path rather than the previous episode's."""
        with self._lock:
            self.trajectory = []
            self.speeds = []
        self.base.reset()
        self.odometry()

    def command(self, v: float, omega: float) -> None:
        self.base.command(v, omega)

    def stop(self) -> None:
        self.base.stop()

    def sense(self) -> Any:
        return self.base.sense()

    def odometry(self) -> Odometry:
        odo = self.base.odometry()
        with self._lock:
            if not self.trajectory or math.hypot(odo.x - self.trajectory[-1][0],
                                                 odo.y - self.trajectory[-1][1]) >= STEP_M:
                self.trajectory.append((odo.x, odo.y))
            if not self.speeds or odo.t - self.speeds[-1][0] >= self.sample_s - 1e-9:
                self.speeds.append((odo.t, odo.v, odo.omega))
        return odo

    def mark(self) -> None:
        """Keep the base's current position as a point, however little it moved since the last
        one (where an episode ended)."""
        odo = self.odometry()
        with self._lock:
            if self.trajectory[-1] != (odo.x, odo.y):
                self.trajectory.append((odo.x, odo.y))

    def close(self) -> None:
        """Close the base if it has anything to close (a DDS participant, a thread)."""
        close = getattr(self.base, "close", None)
        if callable(close):
            close()
