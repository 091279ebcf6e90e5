"""A robot behind an HTTP motion API (the paper's G1 setup): frame, forward, rotate, stop."""

from __future__ import annotations

import http.client
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from livevln.adapters.robots.deadline_http import deadline_request
from livevln.core.errors import ConfigError, RemoteProtocolError
from livevln.core.errors import RobotError as RobotError  # re-exported: it used to live here
from livevln.core.units import ActionUnit, Kind, StepSizes
from livevln.core.validation import require_finite
from livevln.ports.robot import InProgress

log = logging.getLogger("livevln.robot")

MAX_BODY_BYTES = 16 * 1024 * 1024  # a camera frame (JPEG) or a pose, as the client reads them
STOP_TRIES = 3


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
    stop_timeout_s: float = 2.0  # every try of a stop together

    def __post_init__(self) -> None:
        require_finite(self, "robot")
        for name in ("frame_timeout_s", "motion_timeout_s", "stop_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"robot.{name} must be > 0, got {getattr(self, name)}")
        parts = urlsplit(self.base_url)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.scheme != "http" or not parts.hostname:
            raise ConfigError(f"robot.base_url must be http://HOST[:PORT], got "
                              f"{self.base_url!r}")
        if port is None and parts.netloc.rpartition(":")[2] not in ("", parts.hostname):
            raise ConfigError(f"robot.base_url has a bad port: {self.base_url!r}")


class HttpRobot:
    """The Robot port over an HTTP motion API. ``execute`` blocks until the API says the move
    is done; ``sense`` may run at the same time from the inference thread."""

    def __init__(self, config: HttpRobotConfig) -> None:
        self.config = config
        parts = urlsplit(config.base_url)
        self._host = parts.hostname or ""
        self._port = parts.port or 80
        self._prefix = parts.path.rstrip("/")
        self.trajectory: list[tuple[float, float]] = []
        self.halts = 0
        self._lock = threading.Lock()

    def _call(self, method: str, path: str, body: dict[str, Any] | None, timeout: float
              ) -> bytes:
        """One request whose whole duration (connect, send, the answer to its last byte) is
        bounded by ``timeout``; a 200's body, else ``RobotError`` naming the endpoint."""
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        where = f"{method} {path}"
        try:
            status, raw = deadline_request(self._host, self._port, method, self._prefix + path,
                                           data, headers, time.monotonic() + timeout,
                                           MAX_BODY_BYTES + 1)
        except TimeoutError:
            raise RobotError(f"{where}: no complete answer within {timeout:.3g} s") from None
        except (OSError, http.client.HTTPException) as exc:
            raise RobotError(f"{where}: {type(exc).__name__}: {exc}") from None
        if status != 200:
            reason = http.client.responses.get(status, "")
            raise RobotError(f"{where}: HTTP {status} {reason}".rstrip())
        if len(raw) > MAX_BODY_BYTES:
            raise RobotError(f"{where}: answer over {MAX_BODY_BYTES} bytes")
        return raw

    def _pose(self) -> tuple[float, float, float] | None:
        if not self.config.pose_path:
            return None
        raw = self._call("GET", self.config.pose_path, None, self.config.frame_timeout_s)
        try:
            p = json.loads(raw)
            pose = (float(p["x"]), float(p["y"]), float(p["yaw"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise RobotError(f"GET {self.config.pose_path}: bad pose {raw[:80]!r}: {exc}") from None
        if not all(math.isfinite(v) for v in pose):
            raise RobotError(f"GET {self.config.pose_path}: non-finite pose {raw[:80]!r}")
        return pose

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
        """``POST stop_path``, tried ``STOP_TRIES`` times within ``stop_timeout_s`` in all;
        raises ``RobotError`` when the API never confirmed the stop (the robot may still be
        moving: the driver ends the episode and says so)."""
        self.halts += 1
        deadline = time.monotonic() + self.config.stop_timeout_s
        failures: list[str] = []
        for tried in range(STOP_TRIES):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:  # each try gets its share of what is left: an unanswered one leaves room
                self._call("POST", self.config.stop_path, {}, left / (STOP_TRIES - tried))
                if failures:
                    log.warning("stop confirmed after %d failed tries: %s", len(failures),
                                "; ".join(failures))
                return
            except RobotError as exc:
                failures.append(str(exc))
        raise RobotError(f"the stop was not confirmed ({len(failures)} tries in "
                         f"{self.config.stop_timeout_s:g} s): {failures[-1] if failures else ''}")
