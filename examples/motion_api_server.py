"""A robot that is not the simulator: the unit-level HTTP motion API that ``HttpRobot`` drives.

A pure-Python unicycle behind a small HTTP server (standard library and Pillow only; it imports
nothing of livevln, so it runs where only ``pip install '.[robot]'`` was done):

- ``GET /frame``: the current camera frame, a small JPEG (a gray gradient with the pose drawn);
- ``GET /pose``: odometry ``{"x": m, "y": m, "yaw": rad}`` (yaw positive = left), part-way
  through a running motion included;
- ``POST /forward {"distance_m": d}`` and ``POST /rotate {"angle_deg": a}`` (positive turns
  left): move at ``--speed`` / ``--turn-rate`` and answer once the motion is done (or stopped):
  ``{"completed": bool, "x", "y", "yaw"}``; a motion while another runs answers 409;
- ``POST /stop``: ends a running motion at once (that motion's call then answers);
- ``GET /healthz``: ``{"ok": true}``.

Motions take their robot time times ``--time-scale`` of wall time (as livevln's own
``--time-scale``: 0.1 runs them 10 times faster). Faults for tests: ``--fail ENDPOINT:N`` (the
N-th and every later call answers HTTP 500), ``--trickle ENDPOINT:N`` (the N-th answer comes a
byte a second), ``--hang ENDPOINT:N`` (the N-th call never
answers), ``--bad-jpeg`` (frames that are not images). SIGINT or SIGTERM: exit 0.

Run: ``python examples/motion_api_server.py --port 8080``, then ``livevln run --server
ws://GPU:8765 --robot http --robot-url http://127.0.0.1:8080 --instruction "walk to the door"``.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from PIL import Image, ImageDraw

ENDPOINTS = ("frame", "pose", "forward", "rotate", "stop")
FRAME_SIZE = (64, 48)
log = logging.getLogger("motion_api")


@dataclass(slots=True)
class _Motion:
    kind: str  # "forward" or "rotate"
    amount: float  # metres or radians, signed
    start: tuple[float, float, float]
    t0: float  # monotonic wall time
    wall_s: float  # how long it takes
    stopped: threading.Event = field(default_factory=threading.Event)


class Unicycle:
    """The base: one motion at a time at constant speed; the pose is exact at every moment."""

    def __init__(self, speed: float, turn_rate: float, time_scale: float) -> None:
        self.speed, self.turn_rate, self.time_scale = speed, turn_rate, time_scale
        self._lock = threading.Lock()
        self._pose = (0.0, 0.0, 0.0)
        self._motion: _Motion | None = None

    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            return self._pose_now()

    def move(self, kind: str, amount: float) -> tuple[bool, tuple[float, float, float]]:
        """Run one motion; blocks until it is done (True) or stopped (False)."""
        rate = self.speed if kind == "forward" else self.turn_rate
        with self._lock:
            if self._motion is not None:
                raise BusyError("a motion is already running; POST /stop first")
            motion = _Motion(kind, amount, self._pose, time.monotonic(),
                             abs(amount) / rate * self.time_scale)
            self._motion = motion
        stopped = motion.stopped.wait(motion.wall_s)
        with self._lock:
            self._pose = self._pose_now()
            self._motion = None
            return not stopped, self._pose

    def stop(self) -> None:
        with self._lock:
            if self._motion is not None:
                self._motion.stopped.set()

    def _pose_now(self) -> tuple[float, float, float]:
        m = self._motion
        if m is None:
            return self._pose
        done = 1.0 if m.wall_s == 0 else min(1.0, (time.monotonic() - m.t0) / m.wall_s)
        x, y, yaw = m.start
        if m.kind == "forward":
            d = done * m.amount
            return (x + d * math.cos(yaw), y + d * math.sin(yaw), yaw)
        return (x, y, math.remainder(yaw + done * m.amount, math.tau))


class BusyError(Exception):
    """A motion was requested while another runs."""


def frame_jpeg(pose: tuple[float, float, float]) -> bytes:
    """A gray gradient (brighter to the right) with the robot drawn: a dot and its heading."""
    w, h = FRAME_SIZE
    image = Image.linear_gradient("L").rotate(90).resize(FRAME_SIZE).convert("RGB")
    draw = ImageDraw.Draw(image)
    x, y, yaw = pose
    cx, cy = w / 2 + 8 * x, h / 2 - 8 * y  # 8 pixels per metre, +y up
    draw.ellipse((cx - 3, cy - 3, cx + 3, cy + 3), fill=(255, 255, 255))
    draw.line((cx, cy, cx + 8 * math.cos(yaw), cy - 8 * math.sin(yaw)), fill=(0, 0, 0))
    buf = io.BytesIO()
    image.save(buf, "JPEG", quality=85)
    return buf.getvalue()


class Faults:
    """Per-endpoint call counters and the injected faults."""

    def __init__(self, fail: dict[str, int], hang: dict[str, int], bad_jpeg: bool,
                 trickle: dict[str, int] | None = None) -> None:
        self.fail, self.hang, self.bad_jpeg = fail, hang, bad_jpeg
        self.trickle = trickle or {}
        self.calls = dict.fromkeys(ENDPOINTS, 0)
        self.released = threading.Event()  # set at shutdown: hung calls end with the server
        self._lock = threading.Lock()

    def count(self, endpoint: str) -> int:
        with self._lock:
            self.calls[endpoint] += 1
            return self.calls[endpoint]


def make_handler(base: Unicycle, faults: Faults) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:
            log.info("%s %s", self.address_string(), format % args)

        def _send(self, code: int, body: bytes, content_type: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, body: dict[str, Any]) -> None:
            self._send(code, json.dumps(body).encode(), "application/json")

        def _pose_json(self, pose: tuple[float, float, float]) -> dict[str, float]:
            return {"x": pose[0], "y": pose[1], "yaw": pose[2]}

        def _faulted(self, endpoint: str) -> bool:
            """Count the call; answer it with an injected fault (True) or not at all."""
            n = faults.count(endpoint)
            if faults.hang.get(endpoint) == n:
                log.warning("hanging %s call %d", endpoint, n)
                faults.released.wait()
                self.close_connection = True
                return True
            if n >= faults.fail.get(endpoint, math.inf):
                self._json(500, {"error": f"injected fault: {endpoint} call {n}"})
                return True
            if faults.trickle.get(endpoint) == n:
                log.warning("trickling %s call %d, a byte a second", endpoint, n)
                body = json.dumps({"ok": True, "note": "a slow answer" * 8}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                for byte in body:
                    if faults.released.wait(1.0):
                        break
                    try:
                        self.wfile.write(bytes([byte]))
                        self.wfile.flush()
                    except OSError:  # the client gave up: what a deadline is for
                        break
                self.close_connection = True
                return True
            return False

        def do_GET(self) -> None:
            endpoint = self.path.strip("/")
            if endpoint == "healthz":
                self._json(200, {"ok": True})
            elif endpoint not in ("frame", "pose"):
                self._json(404, {"error": f"no such endpoint: GET {self.path}"})
            elif self._faulted(endpoint):
                return
            elif endpoint == "pose":
                self._json(200, self._pose_json(base.pose()))
            else:
                body = b"not a jpeg" if faults.bad_jpeg else frame_jpeg(base.pose())
                self._send(200, body, "image/jpeg")

        def do_POST(self) -> None:
            endpoint = self.path.strip("/")
            length = int(self.headers.get("Content-Length") or 0)
            raw = self.rfile.read(length) if length > 0 else b""
            if endpoint not in ("forward", "rotate", "stop"):
                self._json(404, {"error": f"no such endpoint: POST {self.path}"})
                return
            if self._faulted(endpoint):
                return
            if endpoint == "stop":
                base.stop()
                self._json(200, {"ok": True, **self._pose_json(base.pose())})
                return
            key = "distance_m" if endpoint == "forward" else "angle_deg"
            try:
                amount = float(json.loads(raw or b"{}")[key])
                if not math.isfinite(amount):
                    raise ValueError(f"{key} must be finite")
            except (ValueError, KeyError, TypeError) as exc:
                self._json(400, {"error": f"POST {self.path} needs a number {key}: {exc}"})
                return
            try:
                done, pose = base.move(endpoint, amount if key == "distance_m"
                                       else math.radians(amount))
            except BusyError as exc:
                self._json(409, {"error": str(exc)})
                return
            self._json(200, {"completed": done, **self._pose_json(pose)})

    return Handler


def _fault(spec: str) -> tuple[str, int]:
    endpoint, _, n = spec.partition(":")
    if endpoint not in ENDPOINTS or not n.isdigit() or int(n) < 1:
        raise argparse.ArgumentTypeError(
            f"expected ENDPOINT:N with ENDPOINT one of {', '.join(ENDPOINTS)} and N >= 1, "
            f"got {spec!r}")
    return endpoint, int(n)


def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="A unicycle robot behind livevln's unit-level HTTP motion API (the API "
                    "HttpRobot drives): GET /frame, GET /pose, POST /forward, POST /rotate, "
                    "POST /stop, GET /healthz.")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8080,
                        help="port to listen on; 0 picks a free one (default 8080). The "
                             "server prints 'listening on http://HOST:PORT' once it listens")
    parser.add_argument("--speed", type=_positive, default=0.5,
                        help="forward speed in m/s of robot time (default 0.5)")
    parser.add_argument("--turn-rate", type=_positive, default=0.8,
                        help="turn rate in rad/s of robot time (default 0.8)")
    parser.add_argument("--time-scale", type=_positive, default=1.0,
                        help="wall seconds per robot second, as livevln's --time-scale "
                             "(default 1.0; 0.1 runs every motion 10 times faster)")
    parser.add_argument("--fail", type=_fault, action="append", default=[],
                        metavar="ENDPOINT:N",
                        help="the N-th and every later call to ENDPOINT (frame, pose, forward, "
                             "rotate, stop) answers HTTP 500; repeatable")
    parser.add_argument("--hang", type=_fault, action="append", default=[],
                        metavar="ENDPOINT:N",
                        help="the N-th call to ENDPOINT never answers (to test client "
                             "deadlines); repeatable")
    parser.add_argument("--trickle", type=_fault, action="append", default=[],
                        metavar="ENDPOINT:N",
                        help="the N-th call to ENDPOINT answers 200 but sends its body a byte "
                             "a second (a per-read timeout never fires); repeatable")
    parser.add_argument("--bad-jpeg", action="store_true",
                        help="answer GET /frame with bytes that are not a JPEG")
    parser.add_argument("--verbose", action="store_true",
                        help="log every request to stderr")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    base = Unicycle(args.speed, args.turn_rate, args.time_scale)
    faults = Faults(dict(args.fail), dict(args.hang), args.bad_jpeg, dict(args.trickle))
    server = ThreadingHTTPServer((args.host, args.port), make_handler(base, faults))
    server.daemon_threads = True
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    thread = threading.Thread(target=server.serve_forever, name="motion-api", daemon=True)
    thread.start()
    print(f"listening on http://{args.host}:{server.server_port}", flush=True)
    while not done.wait(0.5):
        pass
    base.stop()
    faults.released.set()
    server.shutdown()
    server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
