"""Wrappers that record a robot for an MCAP recording: every frame sensed (pose and camera),
every velocity command and odometry reading, stamped on the monotonic clock."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from livevln.core.units import ActionUnit
from livevln.ports.robot import InProgress, Robot
from livevln.ports.velocity import Odometry, VelocityRobot

PoseSample = tuple[float, float, float, float]  # (t, x, y, yaw)


def pose_of(frame: Any) -> tuple[float, float, float] | None:
    """A frame's pose as (x, y, yaw): a ``Pose`` (the simulated robots) or the [x, y, yaw] a
    real robot's frame carries; None when it has none."""
    pose = frame.get("pose") if isinstance(frame, dict) else None
    if pose is None:
        return None
    if hasattr(pose, "yaw"):
        values = (pose.x, pose.y, pose.yaw)
    elif isinstance(pose, list | tuple) and len(pose) == 3:
        values = tuple(pose)
    else:
        return None
    try:
        x, y, yaw = (float(v) for v in values)
    except (TypeError, ValueError):
        return None
    return (x, y, yaw) if all(math.isfinite(v) for v in (x, y, yaw)) else None


@dataclass(slots=True)
class Recording:
    """What the wrappers saw, on the clock's time (thread-safe appends)."""

    poses: list[PoseSample] = field(default_factory=list)  # sensed or read from odometry
    frames: list[tuple[float, Any]] = field(default_factory=list)  # (t, HxWx3 uint8 RGB)
    sensed: list[PoseSample] = field(default_factory=list)  # the pose of every frame sensed
    speeds: list[tuple[float, float, float]] = field(default_factory=list)  # odometry's v, w
    commands: list[tuple[float, float, float]] = field(default_factory=list)  # commanded
    lock: threading.Lock = field(default_factory=threading.Lock)

    def clear(self) -> None:
        with self.lock:
            for samples in (self.poses, self.frames, self.sensed, self.speeds, self.commands):
                samples.clear()


class RecordingRobot:
    """The ``Robot`` port around ``robot``, keeping the pose and camera frame of every
    ``sense`` in ``recording``; everything else (``commit``, ``close``, ...) is the robot's."""

    def __init__(self, robot: Robot, recording: Recording,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.robot = robot
        self.recording = recording
        self.clock = clock

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)

    def reset(self) -> None:
        self.recording.clear()
        self.robot.reset()

    def sense(self, in_progress: InProgress | None = None) -> Any:
        frame = self.robot.sense() if in_progress is None else self.robot.sense(in_progress)
        t = self.clock()
        pose = pose_of(frame)
        rgb = frame.get("rgb") if isinstance(frame, dict) else None
        with self.recording.lock:
            if pose is not None:
                self.recording.sensed.append((t, *pose))
                self.recording.poses.append((t, *pose))
            if rgb is not None:
                self.recording.frames.append((t, rgb))
        return frame

    def execute(self, unit: ActionUnit) -> None:
        self.robot.execute(unit)

    def halt(self) -> None:
        self.robot.halt()


class RecordingBase:
    """The ``VelocityRobot`` port around ``base``, keeping every command sent and, at most
    every ``sample_s`` of the clock (wall seconds: a run at a time scale passes the scaled
    interval), the odometry read (pose and measured speeds)."""

    def __init__(self, base: VelocityRobot, recording: Recording, sample_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.base = base
        self.recording = recording
        self.sample_s = sample_s
        self.clock = clock

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    @property
    def cmd_timeout_s(self) -> float:
        return self.base.cmd_timeout_s

    def reset(self) -> None:
        self.base.reset()

    def command(self, v: float, omega: float) -> None:
        self.base.command(v, omega)
        with self.recording.lock:
            self.recording.commands.append((self.clock(), v, omega))

    def stop(self) -> None:
        self.base.stop()
        with self.recording.lock:
            self.recording.commands.append((self.clock(), 0.0, 0.0))

    def sense(self) -> Any:
        return self.base.sense()

    def odometry(self) -> Odometry:
        odo = self.base.odometry()
        t = self.clock()
        with self.recording.lock:
            speeds = self.recording.speeds
            if not speeds or t - speeds[-1][0] >= self.sample_s - 1e-9:
                speeds.append((t, odo.v, odo.omega))
                self.recording.poses.append((t, odo.x, odo.y, odo.yaw))
        return odo
