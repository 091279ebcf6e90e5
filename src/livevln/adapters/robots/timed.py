"""A real-time robot from a simulated one: units take their profile duration, sensing sees it."""

from __future__ import annotations

import threading
import time
from typing import Any, Protocol

from livevln.core.units import ActionUnit
from livevln.ports.robot import InProgress
from livevln.ports.timing import TimingModel


class _VirtualRobot(Protocol):
    def reset(self) -> None: ...
    def sense(self, in_progress: InProgress | None = None) -> Any: ...
    def execute(self, unit: ActionUnit) -> None: ...
    def halt(self) -> None: ...


class TimedRobot:
    """Wraps a virtual-time robot (RouteRobot, SimRobot) for the real-time driver.

    ``execute`` blocks for the unit's duration from ``timing`` (times ``time_scale``) and then
    applies it; ``sense`` may be called from another thread meanwhile and reports the pose
    part-way through the running unit, after the profile's capture time. ``halt`` stops a
    running unit at once (it is then applied only as far as it got).
    """

    def __init__(self, inner: _VirtualRobot, timing: TimingModel, time_scale: float = 1.0) -> None:
        self.inner = inner
        self.timing = timing
        self.time_scale = time_scale
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._running: tuple[ActionUnit, float, float] | None = None
        self.halts = 0
        self.moving = False

    def reset(self) -> None:
        with self._lock:
            self.inner.reset()
            self._running = None

    def execute(self, unit: ActionUnit) -> None:
        duration = self.timing.unit_s(unit) * self.time_scale
        self._halt.clear()
        with self._lock:
            self._running = (unit, time.monotonic(), duration)
            self.moving = True
        halted = self._halt.wait(duration)
        with self._lock:
            self._running = None
            self.moving = False
            if not halted:
                self.inner.execute(unit)

    def sense(self, in_progress: InProgress | None = None) -> Any:
        with self._lock:
            running = self._running
            now = time.monotonic()
            progress = None
            if running is not None:
                unit, started, duration = running
                fraction = min(1.0, (now - started) / duration) if duration > 0 else 1.0
                progress = InProgress(unit, fraction)
            frame = self.inner.sense(progress)
        time.sleep(self.timing.sense_s() * self.time_scale)  # capture, encode, post
        return frame

    def halt(self) -> None:
        self._halt.set()
        self.halts += 1
        self.inner.halt()
