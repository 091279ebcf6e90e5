"""A robot behind an HTTP motion API (the paper's G1 setup): frame, forward, rotate, stop."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Any

from livevln.core.errors import LiveVLNError, RemoteProtocolError
from livevln.core.units import ActionUnit, Kind, StepSizes
from livevln.core.validation import require_finite
from livevln.ports.robot import InProgress


class RobotError(LiveVLNError):
    """The motion API failed or did not answer in time; the episode ends, the robot halted."""


@dataclass(frozen=True, slots=True)
class HttpRobotConfig:
    """Where the motion API lives and how big a step is. Paths are joined to ``base_url``.

    - ``GET frame_path`` answers the current RGB frame as a JPEG body;
    - ``GET pose_path`` (optional, "" to skip) answers odometry ``{"x", "y", "yaw"}``, sent to
      the navigator as the frame's ``"pose": [x, y, yaw]``;
    - ``POST forward_path`` with ``{"distance_m": d}`` and ``POST rotate_path`` with
      ``{"angle_deg": a}`` (positive turns left) answer once the motion is done;
    - ``POST stop_path`` stops all motion at once.
    """

    base_url: str
    frame_path: str = "/frame"
    pose_path: str = "/pose"
    forward_path: str = "/forward"
    rotate_path: str = "/rotate"
    stop_path: str = "/stop"
    steps: StepSizes = field(default_factory=StepSizes)
    frame_timeout_s: float = 2.0
    motion_timeout_s: float = 15.0  # one unit, including the robot's own settling

    def __post_init__(self) -> None:
        require_finite(self, "robot")


class HttpRobot:
    """The Robot port over an HTTP motion API. ``execute`` blocks until the API says the move
    is done; ``sense`` may run at the same time from the inference thread."""

    def __init__(self, config: HttpRobotConfig) -> None:
        self.config = config
        self.trajectory: list[tuple[float, float]] = []
        self.halts = 0
        self._lock = threading.Lock()

    def _url(self, path: str) -> str:
        return self.config.base_url.rstrip("/") + path

    def _call(self, method: str, path: str, body: dict[str, Any] | None, timeout: float
              ) -> bytes:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self._url(path), data=data, method=method,
                                         headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=timeout) as reply:
                return bytes(reply.read())
        except urllib.error.HTTPError as exc:
            raise RobotError(f"{method} {path}: HTTP {exc.code} {exc.reason}") from None
        except (urllib.error.URLError, TimeoutError, OSError) as exc:
            raise RobotError(f"{method} {path}: {exc}") from None

    def _pose(self) -> tuple[float, float, float] | None:
        if not self.config.pose_path:
            return None
        raw = self._call("GET", self.config.pose_path, None, self.config.frame_timeout_s)
        try:
            p = json.loads(raw)
            return (float(p["x"]), float(p["y"]), float(p["yaw"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise RobotError(f"GET {self.config.pose_path}: bad pose {raw[:80]!r}: {exc}") from None

    # ---- the Robot port ------------------------------------------------------------------

    def reset(self) -> None:
        self.trajectory = []
        pose = self._pose()
        if pose is not None:
            self.trajectory.append((pose[0], pose[1]))

    def sense(self, in_progress: InProgress | None = None) -> dict[str, Any]:
        from livevln.adapters.transport.codec import jpeg_decode

        jpeg = self._call("GET", self.config.frame_path, None, self.config.frame_timeout_s)
        try:
            frame: dict[str, Any] = {"rgb": jpeg_decode(jpeg)}
        except RemoteProtocolError as exc:
            raise RobotError(f"GET {self.config.frame_path}: {exc}") from None
        pose = self._pose()
        if pose is not None:
            frame["pose"] = list(pose)
        return frame

    def execute(self, unit: ActionUnit) -> None:
        if unit.kind is Kind.FORWARD:
            self._call("POST", self.config.forward_path,
                       {"distance_m": unit.magnitude(self.config.steps)},
                       self.config.motion_timeout_s)
        elif unit.kind in (Kind.TURN_LEFT, Kind.TURN_RIGHT):
            sign = 1.0 if unit.kind is Kind.TURN_LEFT else -1.0
            self._call("POST", self.config.rotate_path,
                       {"angle_deg": sign * unit.magnitude(self.config.steps)},
                       self.config.motion_timeout_s)
        pose = self._pose()
        if pose is not None:
            with self._lock:
                self.trajectory.append((pose[0], pose[1]))

    def halt(self) -> None:
        """``POST stop_path``; raises ``RobotError`` when the API did not confirm the stop (the
        robot may still be moving: the driver ends the episode and says so)."""
        self.halts += 1
        self._call("POST", self.config.stop_path, {}, self.config.frame_timeout_s)
