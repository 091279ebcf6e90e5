"""The velocity robot behind a process boundary: an HTTP velocity API, its server for any
VelocityRobot, a client that implements the port over it, and a command line that serves the
simulated base in real time, the way a robot computer serves a real one.

The API (JSON bodies and replies, one line each; every error is ``{"error": "..."}``):

- ``POST /cmd_vel`` ``{"v": m/s, "omega": rad/s}``: the latest command wins, the base clips it
  to its limits and brings itself to rest once commands stop for ``cmd_timeout_s`` (robot
  time). A command that is refused (not JSON, not two finite numbers, too big) stops the base,
  as a non-finite command does on the port, and answers 400 (413 for a body over 4 KiB);
- ``POST /stop``: zero velocity now, the base decelerates at its limits;
- ``GET /odom``: ``{"t", "x", "y", "yaw", "v", "omega"}`` on the robot's clock;
- ``GET /frame``: the current frame's pose ``{"x", "y", "yaw"}`` (and ``bumped`` where the
  frame says it), and ``rgb_jpeg``, the camera's image as base64 JPEG, where the robot has a
  camera (its frames carry ``rgb``): what a navigator that reads images needs;
- ``GET /healthz``: ``{"ok": true, "cmd_timeout_s": ..., "camera": true|false}`` plus what the
  server was told (``camera``: whether ``/frame`` carries an image).

The simulated base (the command line below) renders its camera on the server's side, from the
MuJoCo world, when a frame is asked for; the client stays free of MuJoCo.

The server listens on 127.0.0.1 only: the API has no authentication.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import contextlib
import http.client
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TextIO
from urllib.parse import urlsplit

from livevln.adapters.robots.base_cli import (
    add_base_options,
    limits_from,
)
from livevln.adapters.robots.deadline_http import deadline_request
from livevln.core.errors import ConfigError, RobotError
from livevln.ports.velocity import Odometry, VelocityRobot

if TYPE_CHECKING:

    from livevln.adapters.robots.velocity_sim import SimVelocityRobot

log = logging.getLogger("livevln.velocity_http")

HOST = "127.0.0.1"
MAX_BODY_BYTES = 4096  # requests: a command is some 40 bytes
MAX_REPLY_BYTES = 65536  # replies, as the client reads them
MAX_FRAME_BYTES = 8 << 20  # a /frame reply with its base64 image (a 640x480 JPEG is ~70 KB)
JPEG_START = b"\xff\xd8"
_DRAIN_BYTES = 1 << 20  # an oversized body up to this size is read away after the 413
REQUEST_TIMEOUT_S = 2.0  # a client that stalls mid-request loses its connection after this
TRACE_PERIOD_S = 0.1  # the --trace file has one line per 0.1 s of robot time
_ODOM_FIELDS = ("t", "x", "y", "yaw", "v", "omega")
_GET_PATHS = frozenset({"/odom", "/frame", "/healthz"})
_POST_PATHS = frozenset({"/cmd_vel", "/stop"})


# ---- the server ---------------------------------------------------------------------------


class _HttpError(Exception):
    """An answer other than 200, with its one-line message."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _number(body: Mapping[str, Any], name: str) -> float:
    """``body[name]`` as a finite float, or ValueError saying what it is instead (both sides)."""
    value = body.get(name) if isinstance(body, Mapping) else None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {json.dumps(value)[:40]}")
    try:
        number = float(value)
    except OverflowError:  # an integer too big for a float
        number = math.inf
    if not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {str(value)[:40]}")
    return number


def _parse_command(data: bytes) -> tuple[float, float]:
    """(v, omega) from a ``/cmd_vel`` body, or ``_HttpError(400)`` saying what is wrong."""
    try:
        body = json.loads(data)
    except (ValueError, RecursionError):  # JSONDecodeError and UnicodeDecodeError are both
        raise _HttpError(400, 'body is not JSON; send {"v": m/s, "omega": rad/s}') from None
    if not isinstance(body, dict):
        raise _HttpError(400, 'body must be a JSON object {"v": m/s, "omega": rad/s}')
    unknown = sorted(set(body) - {"v", "omega"})
    if unknown:
        raise _HttpError(400, f"unknown field(s) {', '.join(unknown)[:80]}; send v and omega")
    try:
        return _number(body, "v"), _number(body, "omega")
    except ValueError as exc:
        raise _HttpError(400, str(exc)) from None


class _Httpd(ThreadingHTTPServer):
    daemon_threads = True  # a stalled client must not hold up close()
    allow_reuse_address = True

    def __init__(self, api: VelocityApiServer, port: int) -> None:
        self.api = api
        super().__init__((HOST, port), _Handler)

    def handle_error(self, request: Any, client_address: Any) -> None:
        # A client that went away mid-request (killed, timed out): one line, no traceback.
        exc = sys.exc_info()[1]
        log.debug("request from %s failed: %r", client_address, exc)


class _Handler(BaseHTTPRequestHandler):
    server: _Httpd
    timeout = REQUEST_TIMEOUT_S
    server_version = "livevln-velocity"
    _oversized = 0  # the Content-Length of a body refused with 413

    def version_string(self) -> str:
        return self.server_version

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None
                   ) -> None:
        # The base class answers malformed requests and unknown methods with an HTML page.
        self.close_connection = True
        self._reply(code, {"error": message or HTTPStatus(code).phrase})

    def _reply(self, code: int, body: Mapping[str, Any]) -> None:
        try:
            data = json.dumps(body, allow_nan=False).encode() + b"\n"
        except ValueError:  # a NaN or an infinity from the robot: the contract wants numbers
            log.error("%s %s: the answer has a non-finite value: %s", self.command, self.path,
                      body)
            code, data = 500, b'{"error": "internal error (non-finite value)"}\n'
        try:
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except OSError:  # the client is gone; nobody to tell
            self.close_connection = True

    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding"):
            raise _HttpError(411, "send the body with a Content-Length")
        raw = self.headers.get("Content-Length")
        if raw is None:
            return b""
        try:
            length = int(raw)
            if length < 0:
                raise ValueError(raw)
        except ValueError:
            raise _HttpError(400, f"bad Content-Length {raw[:20]!r}") from None
        if length > MAX_BODY_BYTES:
            self._oversized = length
            raise _HttpError(413, f"body of {length} bytes is over {MAX_BODY_BYTES}")
        data = self.rfile.read(length)
        if len(data) != length:
            raise _HttpError(400, "body shorter than its Content-Length")
        return data

    def _drain(self) -> None:
        """Read away an oversized body so that closing does not reset the connection before
        the client has read the 413."""
        left = min(self._oversized, _DRAIN_BYTES)
        with contextlib.suppress(OSError):
            self.connection.settimeout(0.5)
            while left > 0:
                chunk = self.rfile.read1(min(left, 65536))
                if not chunk:
                    break
                left -= len(chunk)

    def _dispatch(self, routes: Mapping[str, Callable[[], Mapping[str, Any]]],
                  other_method: frozenset[str]) -> None:
        path = urlsplit(self.path).path
        try:
            route = routes.get(path)
            if route is None:
                if path in other_method:
                    raise _HttpError(405, f"{self.command} {path} is not allowed")
                raise _HttpError(404, f"no such endpoint: {self.command} {path[:80]}")
            body = route()
        except _HttpError as exc:
            self.close_connection = True
            self._reply(exc.code, {"error": exc.message.replace("\n", " ")})
            if exc.code == 413:
                self._drain()
            return
        except Exception as exc:  # never a traceback to the client; the log has it
            log.error("%s %s failed", self.command, path, exc_info=True)
            self._reply(500, {"error": f"internal error ({type(exc).__name__})"})
            return
        self._reply(200, body)

    def do_GET(self) -> None:
        api = self.server.api
        self._dispatch({"/odom": api._odom, "/frame": api._frame, "/healthz": api._healthz},
                       _POST_PATHS)

    def do_POST(self) -> None:
        api = self.server.api
        self._dispatch({"/cmd_vel": lambda: api._cmd_vel(self), "/stop": lambda: api._stop(self)},
                       _GET_PATHS)


class VelocityApiServer:
    """Serves a ``VelocityRobot`` over the HTTP velocity API on 127.0.0.1.

    ``port`` 0 picks a free one (read ``.port``). ``clock`` stamps each command's arrival on
    the robot's clock (``last_command_t``; default: the odometry's time, which may lag by a
    physics step). ``info`` is added to the ``/healthz`` answer. ``camera``: whether the
    robot's frames carry an ``rgb`` image, sent with ``/frame`` as JPEG (``/healthz`` says so).
    Use as a context manager or call ``close()``; the robot itself is not closed.
    """

    def __init__(self, robot: VelocityRobot, port: int = 0,
                 clock: Callable[[], float] | None = None,
                 info: Mapping[str, Any] | None = None, camera: bool = False) -> None:
        self.robot = robot
        self._clock = clock or (lambda: robot.odometry().t)
        self._info = dict(info or {})
        self.camera = camera
        self._lock = threading.Lock()
        self._last_command_t: float | None = None
        self._commands = 0
        self._httpd = _Httpd(self, port)
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}"

    @property
    def last_command_t(self) -> float | None:
        """Robot time at which the latest accepted command arrived (None before the first)."""
        with self._lock:
            return self._last_command_t

    @property
    def commands(self) -> int:
        """Commands accepted so far."""
        with self._lock:
            return self._commands

    def serve_in_thread(self) -> None:
        """Answer requests on a daemon thread until ``close()``."""
        if self._thread is not None:
            raise RuntimeError("the server already runs")
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={
            "poll_interval": 0.1}, name="livevln-velocity-http", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join()
            self._thread = None
        self._httpd.server_close()

    def __enter__(self) -> VelocityApiServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- endpoints (called on the request's thread) ------------------------------------

    def _cmd_vel(self, handler: _Handler) -> Mapping[str, Any]:
        try:
            v, omega = _parse_command(handler._body())
        except _HttpError:
            self.robot.stop()  # a command that cannot be read is no licence to keep moving
            raise
        stamp = self._clock()  # arrival, before the robot feeds its watchdog
        try:
            self.robot.command(v, omega)
        except ValueError as exc:  # the robot refused it itself (and stopped, as the port says)
            raise _HttpError(400, str(exc).replace("\n", " ")[:200]) from None
        with self._lock:
            self._last_command_t = stamp
            self._commands += 1
        return {"ok": True}

    def _stop(self, handler: _Handler) -> Mapping[str, Any]:
        handler._body()  # read (and bound) whatever came with it
        self.robot.stop()
        return {"ok": True}

    def _odom(self) -> Mapping[str, Any]:
        odo = self.robot.odometry()
        return {name: float(getattr(odo, name)) for name in _ODOM_FIELDS}

    def _frame(self) -> Mapping[str, Any]:
        frame = self.robot.sense()
        pose = frame.get("pose") if isinstance(frame, Mapping) else None
        if pose is None:
            raise _HttpError(501, "this robot's frames carry no pose")
        body: dict[str, Any] = {"x": float(pose.x), "y": float(pose.y), "yaw": float(pose.yaw)}
        bumped = frame.get("bumped") if isinstance(frame, Mapping) else None
        if isinstance(bumped, bool):
            body["bumped"] = bumped
        rgb = frame.get("rgb") if isinstance(frame, Mapping) else None
        if self.camera:
            if rgb is None:
                raise _HttpError(500, "the camera gave no image")
            from livevln.adapters.transport.codec import jpeg_encode

            body["rgb_jpeg"] = base64.b64encode(jpeg_encode(rgb)).decode("ascii")
        return body

    def _healthz(self) -> Mapping[str, Any]:
        return {**self._info, "ok": True, "cmd_timeout_s": float(self.robot.cmd_timeout_s),
                "camera": self.camera}


# ---- the client ---------------------------------------------------------------------------


class HttpVelocityRobot:
    """The VelocityRobot port over the HTTP velocity API of ``base_url`` (``http://HOST:PORT``).

    Every call is one request with a deadline on its whole duration (connect, send, answer):
    ``timeout_s`` wall seconds, so ``command``, ``stop`` and ``odometry`` return within that;
    ``sense`` within ``frame_timeout_s`` (the base may render and encode its camera).
    Failures, refusals and late answers raise ``RobotError`` naming the endpoint.
    ``cmd_timeout_s`` is what this client states the base's watchdog to be; ``reset`` checks
    it against the base's ``/healthz`` and reads whether it has a ``camera`` (False until
    then). Thread-safe: each call has its own connection.
    """

    def __init__(self, base_url: str, timeout_s: float = 0.5, cmd_timeout_s: float = 0.5,
                 frame_timeout_s: float = 2.0) -> None:
        for name, value in (("timeout_s", timeout_s), ("cmd_timeout_s", cmd_timeout_s),
                            ("frame_timeout_s", frame_timeout_s)):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"velocity_http.{name} must be a finite number > 0, "
                                  f"got {value}")
        parts = urlsplit(base_url)
        try:
            port = parts.port or 80
        except ValueError:
            port = -1
        if parts.scheme != "http" or not parts.hostname or port < 0:
            raise ConfigError(f"velocity_http.base_url must be http://HOST:PORT, "
                              f"got {base_url!r}")
        self.base_url = base_url
        self.timeout_s = timeout_s
        self.frame_timeout_s = frame_timeout_s  # a frame may carry a camera image to encode
        self._cmd_timeout_s = cmd_timeout_s
        self._host = parts.hostname
        self._port = port
        self._prefix = parts.path.rstrip("/")
        self.camera = False  # what the base's /healthz said at the last reset

    def _call(self, method: str, path: str, body: Mapping[str, Any] | None = None,
              limit: int = MAX_REPLY_BYTES, timeout_s: float | None = None) -> Any:
        """One request within ``timeout_s`` (default ``self.timeout_s``); the parsed JSON
        answer of a 200 (of at most ``limit`` bytes), else ``RobotError``."""
        where = f"{method} {path}"
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        data = None if body is None else json.dumps(body, allow_nan=False).encode()
        headers = {} if data is None else {"Content-Type": "application/json"}
        try:
            status, raw = deadline_request(self._host, self._port, method, self._prefix + path,
                                           data, headers, deadline, limit + 1)
        except TimeoutError:
            raise RobotError(f"{where}: no answer within {timeout_s:g} s "
                             f"from {self.base_url}") from None
        except (OSError, http.client.HTTPException) as exc:
            raise RobotError(f"{where}: {type(exc).__name__}: {exc} "
                             f"({self.base_url})") from None
        if len(raw) > limit:
            raise RobotError(f"{where}: answer over {limit} bytes")
        if status != 200:
            raise RobotError(f"{where}: HTTP {status}: {_error_text(raw)}")
        try:
            return json.loads(raw)
        except ValueError:
            raise RobotError(f"{where}: answer is not JSON: {raw[:80]!r}") from None

    # ---- the VelocityRobot port --------------------------------------------------------

    @property
    def cmd_timeout_s(self) -> float:
        return self._cmd_timeout_s

    def reset(self) -> None:
        """Check that the base answers and agrees on the watchdog, then command zero velocity.
        The base is not moved back to a start pose: the API has no reset."""
        health = self._call("GET", "/healthz")
        if not (isinstance(health, dict) and health.get("ok") is True):
            raise RobotError(f"GET /healthz: the base is not ok: {str(health)[:80]}")
        theirs = health.get("cmd_timeout_s")
        if isinstance(theirs, int | float) and abs(theirs - self._cmd_timeout_s) > 1e-9:
            raise RobotError(f"GET /healthz: the base's cmd_timeout_s is {theirs}, "
                             f"this client was told {self._cmd_timeout_s}")
        self.camera = health.get("camera") is True
        self.stop()

    def command(self, v: float, omega: float) -> None:
        if not (math.isfinite(v) and math.isfinite(omega)):
            with contextlib.suppress(RobotError):  # the watchdog stops it otherwise
                self.stop()
            raise ValueError(f"velocity command must be finite, got v={v}, omega={omega}")
        self._call("POST", "/cmd_vel", {"v": float(v), "omega": float(omega)})

    def odometry(self) -> Odometry:
        body = self._call("GET", "/odom")
        try:
            return Odometry(*(_number(body, name) for name in _ODOM_FIELDS))
        except ValueError as exc:
            raise RobotError(f"GET /odom: bad odometry {str(body)[:80]}: {exc}") from None

    def stop(self) -> None:
        self._call("POST", "/stop", {})

    def sense(self) -> dict[str, Any]:
        """``{"pose": [x, y, yaw]}`` (and ``"bumped"`` where the base says it), with the
        camera's JPEG as ``"rgb_jpeg"`` bytes where the base sends one."""
        body = self._call("GET", "/frame", limit=MAX_FRAME_BYTES,
                          timeout_s=self.frame_timeout_s)
        try:
            frame: dict[str, Any] = {
                "pose": [_number(body, name) for name in ("x", "y", "yaw")]}
        except ValueError as exc:
            raise RobotError(f"GET /frame: bad frame {str(body)[:80]}: {exc}") from None
        if isinstance(body.get("bumped"), bool):
            frame["bumped"] = body["bumped"]
        if "rgb_jpeg" in body:
            frame["rgb_jpeg"] = _jpeg(body["rgb_jpeg"])
        return frame


def _jpeg(text: Any) -> bytes:
    """A ``/frame``'s ``rgb_jpeg`` (base64 text) as JPEG bytes, or ``RobotError``."""
    try:
        data = base64.b64decode(text, validate=True) if isinstance(text, str) else b""
    except (binascii.Error, ValueError):
        data = b""
    if not data.startswith(JPEG_START):
        raise RobotError(f"GET /frame: rgb_jpeg is not a base64 JPEG: {str(text)[:40]!r}")
    return data


def _error_text(raw: bytes) -> str:
    try:
        body = json.loads(raw)
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        return str(body["error"])[:200]
    return repr(raw[:80])


# ---- the command line: the simulated base as a robot computer -----------------------------


class _Trace:
    """Appends one JSON line per ``TRACE_PERIOD_S`` of robot time to ``path``:
    ``{"t", "x", "y", "yaw", "v", "omega", "last_command_t", "rest_since"}``, on the robot's
    clock."""

    def __init__(self, path: Path, robot: SimVelocityRobot, server: VelocityApiServer,
                 time_scale: float) -> None:
        self._file: TextIO = path.open("a", encoding="utf-8")
        self._robot = robot
        self._server = server
        self._scale = time_scale
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="livevln-velocity-trace",
                                        daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        next_t = self._robot.odometry().t
        try:
            while not self._closing.is_set():
                odo = self._robot.odometry()
                if odo.t + 1e-9 < next_t:
                    self._closing.wait(max((next_t - odo.t) * self._scale, 1e-4))
                    continue
                line = {name: getattr(odo, name) for name in _ODOM_FIELDS}
                line["last_command_t"] = self._server.last_command_t
                line["rest_since"] = self._robot.rest_since
                self._file.write(json.dumps(line) + "\n")
                self._file.flush()
                # The next multiple of the period; a late sample skips the ones it missed.
                next_t = (math.floor(odo.t / TRACE_PERIOD_S + 1e-6) + 1) * TRACE_PERIOD_S
        except OSError as exc:
            log.error("the trace stopped: %s", exc)

    def close(self) -> None:
        self._closing.set()
        self._thread.join()
        self._file.close()



def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m livevln.adapters.robots.velocity_http",
        description=(
            "Serve the simulated velocity base (the MuJoCo world's agent under acceleration\n"
            "limits, with a command watchdog) over the HTTP velocity API on 127.0.0.1, in real\n"
            "time, until SIGINT or SIGTERM (exit 0). A client such as HttpVelocityRobot\n"
            "streams commands to it from another process, as to a real robot computer."),
        epilog=(
            "endpoints (JSON):\n"
            "  POST /cmd_vel {\"v\": m/s, \"omega\": rad/s}  latest wins; clipped to the limits;\n"
            "                                  a refused command stops the base (400/413)\n"
            "  POST /stop                      zero velocity now (decelerates at the limits)\n"
            "  GET  /odom                      {t, x, y, yaw, v, omega}, t in robot seconds\n"
            "  GET  /frame                     {x, y, yaw, bumped, rgb_jpeg}: rgb_jpeg is the\n"
            "                                  camera's image, base64 JPEG (not with\n"
            "                                  --camera none)\n"
            "  GET  /healthz                   {ok, cmd_timeout_s, camera, time_scale, ...}\n"
            "\n"
            "time: robot time runs at 1/--time-scale of the wall clock (0.2: five robot seconds "
            "per\nwall second). --cmd-timeout, speeds and accelerations are in robot time; a "
            "client\nre-sends its command faster than --cmd-timeout or the base comes to "
            "rest.\n"
            "\n"
            "watchdog: with no command for --cmd-timeout the base brakes at its emergency\n"
            "deceleration (--estop-accel, --estop-alpha) to rest.\n"
            "\n"
            "trace: --trace PATH appends one JSON line per 0.1 s of robot time:\n"
            "  {\"t\", \"x\", \"y\", \"yaw\", \"v\", \"omega\", \"last_command_t\", "
            "\"rest_since\"}\n"
            "where last_command_t is the robot time the latest command arrived (null before "
            "one)\nand rest_since the robot time the base came to rest, to one 10 ms physics "
            "step\n(null while it moves).\n"
            "\n"
            "example:\n"
            "  python -m livevln.adapters.robots.velocity_http --episode 3 --time-scale 0.5 "
            "--trace run.jsonl"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--episode", type=int, default=0, metavar="N",
                        help="index into the shipped val_unseen split; the base starts at that "
                             "episode's start pose (default: 0)")
    parser.add_argument("--scene-seed", type=int, default=None, metavar="SEED",
                        help="scene to build (default: the episode's own scene; another seed "
                             "is refused, the start pose belongs to that scene)")
    parser.add_argument("--camera", type=camera_size, default=(64, 48), metavar="WxH",
                        help="the camera's image size, rendered from the MuJoCo world at each "
                             "GET /frame (about 3 ms at 64x48); 'none': frames carry the pose "
                             "only (default: 64x48)")
    parser.add_argument("--port", type=int, default=0,
                        help="port on 127.0.0.1; 0 picks a free one (default: 0). The address "
                             "is printed as 'listening on http://127.0.0.1:PORT'")
    add_base_options(parser)
    return parser


def camera_size(text: str) -> tuple[int, int] | None:
    """``--camera``: ``WIDTHxHEIGHT`` (8 to 1024 each) or ``none``."""
    if text == "none":
        return None
    width, x, height = text.partition("x")
    if not (x and width.isdigit() and height.isdigit()
            and 8 <= int(width) <= 1024 and 8 <= int(height) <= 1024):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (8 to 1024 each, e.g. 64x48) "
                                         f"or none, got {text!r}")
    return int(width), int(height)


def serve_main(argv: list[str] | None = None) -> int:
    """Serve the simulated base until SIGINT or SIGTERM; 0 then, 1 when it cannot start."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    try:
        limits = limits_from(args)
    except ConfigError as exc:
        parser.error(str(exc))

    from livevln.adapters.robots.velocity_sim import SimVelocityRobot
    from livevln.world.episodes import load_episodes
    from livevln.world.sim import World

    episodes = load_episodes("val_unseen")
    if not 0 <= args.episode < len(episodes):
        parser.error(f"--episode must be in 0..{len(episodes) - 1}, got {args.episode}")
    episode = episodes[args.episode]
    seed = episode.scene_seed if args.scene_seed is None else args.scene_seed
    if seed != episode.scene_seed:
        parser.error(f"episode {args.episode} of val_unseen is in scene {episode.scene_seed}, "
                     f"not {seed}: leave out --scene-seed or pick an episode of that scene")
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")

    scale = float(args.time_scale)
    stopping = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stopping.set()

    with contextlib.ExitStack() as stack:  # unwinds: trace, server, robot, world, signals
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.signal(sig, on_signal)
                if previous is not None:
                    stack.callback(signal.signal, sig, previous)
        width, height = args.camera or (64, 48)
        world = World.from_seed(seed, width=width, height=height)
        stack.callback(world.close)
        robot = SimVelocityRobot(world, episode.start, limits, cmd_timeout_s=args.cmd_timeout,
                                 render=args.camera is not None)
        if args.camera is not None:
            robot.sense()  # the renderer's first frame builds its GL context: not on a request
        t0, wall0 = robot.odometry().t, time.monotonic()
        robot.start_realtime(scale)
        stack.callback(robot.close)

        def robot_clock() -> float:  # the robot's own clock, read at any instant
            return t0 + (time.monotonic() - wall0) / scale

        info = {"time_scale": scale, "scene_seed": seed, "episode": episode.episode_id,
                "limits": {"max_v": limits.max_v, "max_omega": limits.max_omega,
                           "max_accel": limits.max_accel, "max_alpha": limits.max_alpha,
                           "estop_accel": limits.estop_accel,
                           "estop_alpha": limits.estop_alpha}}
        try:
            server = VelocityApiServer(robot, port=args.port, clock=robot_clock, info=info,
                                       camera=args.camera is not None)
        except OSError as exc:
            print(f"cannot listen on {HOST}:{args.port}: {exc}", file=sys.stderr)
            return 1
        stack.callback(server.close)
        if args.trace is not None:
            try:
                trace = _Trace(args.trace, robot, server, scale)
            except OSError as exc:
                print(f"cannot open the trace {args.trace}: {exc}", file=sys.stderr)
                return 1
            stack.callback(trace.close)
        server.serve_in_thread()
        print(f"listening on {server.url}", flush=True)
        while not stopping.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(serve_main())
