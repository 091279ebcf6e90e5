"""The velocity robot behind a process boundary: the HTTP velocity API both ways on loopback,
its refusals, the client's deadlines, and a SIGKILLed client leaving the base at rest."""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import poll, stream_lines

from livevln.adapters.robots.trail import OdometryTrail
from livevln.adapters.robots.velocity_http import (
    MAX_BODY_BYTES,
    HttpVelocityRobot,
    VelocityApiServer,
    serve_main,
)
from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.core.errors import ConfigError, LiveVLNError, RemoteProtocolError, RobotError
from livevln.ports.velocity import Odometry, VelocityLimits, VelocityRobot
from livevln.world.episodes import load_episodes
from livevln.world.sim import World

LIMITS = VelocityLimits()
MODULE = "livevln.adapters.robots.velocity_http"
EPISODE = load_episodes("val_unseen")[0]  # what the command line serves by default


# ---- an in-process server on a real world, in virtual time -----------------------------------


@pytest.fixture(scope="module")
def world() -> Iterator[World]:
    pytest.importorskip("mujoco")
    w = World.from_seed(EPISODE.scene_seed, width=64, height=48)
    yield w
    w.close()


@pytest.fixture()
def sim(world: World) -> SimVelocityRobot:
    return SimVelocityRobot(world, EPISODE.start, cmd_timeout_s=0.5)


@pytest.fixture()
def api(sim: SimVelocityRobot) -> Iterator[VelocityApiServer]:
    server = VelocityApiServer(sim, info={"who": "test"})
    server.serve_in_thread()
    yield server
    server.close()


def _raw(port: int, method: str, path: str, body: bytes | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        reply = conn.getresponse()
        return reply.status, reply.read().decode()
    finally:
        conn.close()


def _assert_one_line_error(text: str) -> str:
    assert "Traceback" not in text and "<html" not in text.lower()
    assert text.endswith("\n") and text.count("\n") == 1, text
    body = json.loads(text)
    assert set(body) == {"error"} and body["error"], body
    return str(body["error"])


def test_client_implements_the_port_and_checks_health(api: VelocityApiServer) -> None:
    robot = HttpVelocityRobot(api.url)
    assert isinstance(robot, VelocityRobot)
    assert robot.cmd_timeout_s == 0.5
    robot.reset()
    status, text = _raw(api.port, "GET", "/healthz")
    assert status == 200
    assert json.loads(text) == {"who": "test", "ok": True, "cmd_timeout_s": 0.5,
                                "camera": False}
    assert robot.camera is False
    with pytest.raises(RobotError, match=r"GET /healthz: .*cmd_timeout_s is 0\.5"):
        HttpVelocityRobot(api.url, cmd_timeout_s=0.3).reset()


def test_command_then_odometry_shows_motion_and_stop_brings_it_to_rest(
        api: VelocityApiServer, sim: SimVelocityRobot) -> None:
    robot = HttpVelocityRobot(api.url)
    start = robot.odometry()
    assert (start.t, start.v, start.omega) == (0.0, 0.0, 0.0)
    assert (start.x, start.y, start.yaw) == (sim.start.x, sim.start.y, sim.start.yaw)
    robot.command(0.4, 0.0)
    assert api.last_command_t == 0.0 and api.commands == 1
    sim.advance(0.3)
    odo = robot.odometry()
    assert odo.t == pytest.approx(0.3) and odo.v == 0.4 and odo.omega == 0.0
    moved = math.hypot(odo.x - start.x, odo.y - start.y)
    # 0.16 s ramping up at 2.5 m/s^2, then 0.14 s at 0.4 m/s: 0.088 m, to a physics step.
    assert moved == pytest.approx(0.5 * 0.4 * 0.16 + 0.4 * 0.14, abs=0.005)
    frame = robot.sense()
    pose = sim.world.pose
    assert frame["pose"] == [pose.x, pose.y, pose.yaw] and frame["bumped"] is False

    robot.stop()
    assert sim.commanded == (0.0, 0.0)
    sim.advance(0.4 / LIMITS.max_accel + 0.01)
    rest = robot.odometry()
    assert (rest.v, rest.omega) == (0.0, 0.0)
    sim.advance(0.5)
    later = robot.odometry()
    assert (later.x, later.y, later.v) == (rest.x, rest.y, 0.0)


def test_the_watchdog_acts_over_http_in_robot_time(api: VelocityApiServer,
                                                   sim: SimVelocityRobot) -> None:
    robot = HttpVelocityRobot(api.url)
    robot.command(1.0, -2.0)  # clipped by the base to its limits
    sim.advance(0.5)  # exactly cmd_timeout_s after the command: still in force
    odo = robot.odometry()
    assert (odo.v, odo.omega) == (LIMITS.max_v, -LIMITS.max_omega)
    sim.advance(0.01)
    assert sim.commanded == (0.0, 0.0)
    sim.advance(max(LIMITS.max_v / LIMITS.max_accel, LIMITS.max_omega / LIMITS.max_alpha))
    odo = robot.odometry()
    assert (odo.v, odo.omega) == (0.0, 0.0)


def test_a_non_finite_command_raises_and_stops_the_base(api: VelocityApiServer,
                                                        sim: SimVelocityRobot) -> None:
    robot = HttpVelocityRobot(api.url)
    robot.command(0.4, 0.2)
    assert sim.commanded == (0.4, 0.2)
    with pytest.raises(ValueError, match="finite"):
        robot.command(float("nan"), 0.0)
    assert sim.commanded == (0.0, 0.0)


@pytest.mark.parametrize(("body", "message"), [
    (b"not json", "not JSON"),
    (b'{"v": NaN, "omega": 0}', "v must be a finite number"),
    (b'{"v": 0.1, "omega": Infinity}', "omega must be a finite number"),
    (b'{"v": 1e999, "omega": 0}', "v must be a finite number"),
    (b'{"v": 1' + b"0" * 400 + b', "omega": 0}', "v must be a finite number"),
    (b'{"v": "fast", "omega": 0}', "v must be a number"),
    (b'{"v": true, "omega": 0}', "v must be a number"),
    (b'{"v": 0.1}', "omega must be a number"),
    (b'{"v": 0.1, "omega": 0, "w": 1}', "unknown field"),
    (b"[0.1, 0.0]", "JSON object"),
    (b"[" * 2000 + b"]" * 2000, "not JSON"),  # nested past the recursion limit
    (b"\xff\xfe\x00", "not JSON"),
])
def test_bad_commands_are_refused_with_400_and_stop_the_base(
        api: VelocityApiServer, sim: SimVelocityRobot, body: bytes, message: str) -> None:
    sim.command(0.4, 0.0)
    status, text = _raw(api.port, "POST", "/cmd_vel", body,
                        {"Content-Type": "application/json"})
    assert status == 400
    assert message in _assert_one_line_error(text)
    assert sim.commanded == (0.0, 0.0)
    assert api.commands == 0


def test_oversized_and_malformed_requests_are_refused(api: VelocityApiServer,
                                                      sim: SimVelocityRobot) -> None:
    sim.command(0.4, 0.0)
    big = json.dumps({"v": 0.1, "omega": 0.0, "pad": "x" * MAX_BODY_BYTES}).encode()
    status, text = _raw(api.port, "POST", "/cmd_vel", big)
    assert status == 413 and "4096" in _assert_one_line_error(text)
    assert sim.commanded == (0.0, 0.0)
    status, text = _raw(api.port, "POST", "/stop", b"x" * 100_000)
    assert status == 413
    _assert_one_line_error(text)
    status, text = _raw(api.port, "POST", "/cmd_vel", b"{}",
                        {"Content-Length": "abc"})
    assert status == 400 and "Content-Length" in _assert_one_line_error(text)

    # Chunked bodies, unknown methods and broken request lines get JSON too, not HTML.
    with socket.create_connection(("127.0.0.1", api.port), timeout=5) as sock:
        sock.sendall(b"POST /cmd_vel HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
                     b"0\r\n\r\n")
        reply = sock.makefile("rb").read().decode()
    assert reply.startswith("HTTP/1.0 411")
    _assert_one_line_error(reply.split("\r\n\r\n", 1)[1])
    for request in (b"PUT /odom HTTP/1.1\r\n\r\n", b"GET /odom HTTP/9\r\n\r\n"):
        with socket.create_connection(("127.0.0.1", api.port), timeout=5) as sock:
            sock.sendall(request)
            reply = sock.makefile("rb").read().decode()
        # An unreadable request line gets an HTTP/0.9 answer: the body alone.
        assert reply.startswith(("HTTP/1.0 501", '{"error": "Bad request version')), reply
        _assert_one_line_error(reply.split("\r\n\r\n", 1)[-1])


class _BrokenRobot:
    """A VelocityRobot whose odometry is NaN and whose frames fail or carry no pose."""

    cmd_timeout_s = 0.5

    def __init__(self) -> None:
        self.frame: Any = {"rgb": None}

    def reset(self) -> None:
        pass

    def command(self, v: float, omega: float) -> None:
        raise ValueError("this base refuses every command")

    def odometry(self) -> Odometry:
        return Odometry(0.0, math.nan, 0.0, 0.0, 0.0, 0.0)

    def stop(self) -> None:
        pass

    def sense(self) -> Any:
        if isinstance(self.frame, Exception):
            raise self.frame
        return self.frame


def test_a_failing_robot_gets_json_errors_and_no_traceback() -> None:
    robot = _BrokenRobot()
    with VelocityApiServer(robot) as server:
        server.serve_in_thread()
        status, text = _raw(server.port, "GET", "/odom")
        assert status == 500 and "non-finite" in _assert_one_line_error(text)
        status, text = _raw(server.port, "GET", "/frame")
        assert status == 501 and "no pose" in _assert_one_line_error(text)
        robot.frame = RuntimeError("camera\nunplugged")
        status, text = _raw(server.port, "GET", "/frame")
        assert status == 500
        assert _assert_one_line_error(text) == "internal error (RuntimeError)"
        status, text = _raw(server.port, "POST", "/cmd_vel", b'{"v": 0.1, "omega": 0}')
        assert status == 400 and "refuses" in _assert_one_line_error(text)
        with pytest.raises(RobotError, match=r"GET /odom: HTTP 500: internal error"):
            HttpVelocityRobot(server.url).odometry()


def test_unknown_paths_404_and_wrong_methods_405(api: VelocityApiServer) -> None:
    for method, path in (("GET", "/nope"), ("POST", "/nope"), ("GET", "/")):
        status, text = _raw(api.port, method, path, b"" if method == "POST" else None)
        assert status == 404 and "no such endpoint" in _assert_one_line_error(text)
    for method, path in (("GET", "/cmd_vel"), ("POST", "/odom")):
        status, text = _raw(api.port, method, path, b"" if method == "POST" else None)
        assert status == 405
        _assert_one_line_error(text)
    status, text = _raw(api.port, "GET", "/odom?verbose=1")
    assert status == 200 and set(json.loads(text)) == {"t", "x", "y", "yaw", "v", "omega"}


def test_the_client_reports_http_errors_with_the_endpoint(api: VelocityApiServer) -> None:
    robot = HttpVelocityRobot(api.url + "/nowhere")
    with pytest.raises(RobotError, match=r"GET /odom: HTTP 404: no such endpoint"):
        robot.odometry()


def test_client_configuration_is_checked() -> None:
    for url in ("ftp://127.0.0.1:1", "127.0.0.1:8000", "http://:80", "http://h:99999"):
        with pytest.raises(ConfigError, match="base_url"):
            HttpVelocityRobot(url)
    with pytest.raises(ConfigError, match="timeout_s"):
        HttpVelocityRobot("http://127.0.0.1:1", timeout_s=0.0)
    with pytest.raises(ConfigError, match="cmd_timeout_s"):
        HttpVelocityRobot("http://127.0.0.1:1", cmd_timeout_s=float("nan"))


# ---- the client against misbehaving peers -----------------------------------------------------


class _Peer:
    """A loopback peer that reads a request and then runs ``answer`` on the connection."""

    def __init__(self, answer: Callable[[socket.socket], None]) -> None:
        self._sock = socket.create_server(("127.0.0.1", 0))
        self.port = self._sock.getsockname()[1]
        self._answer = answer
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self._sock.settimeout(0.1)
        while not self._closing.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn, contextlib.suppress(OSError):
                conn.settimeout(5)
                conn.recv(65536)
                self._answer(conn)

    def close(self) -> None:
        self._closing.set()
        self._thread.join(5)
        self._sock.close()


def _drip(conn: socket.socket) -> None:
    """Answers one byte every 50 ms: each read is quick, the whole answer never ends."""
    for byte in b"HTTP/1.0 200 OK\r\nX-Slow: " + b"x" * 200:
        conn.sendall(bytes([byte]))
        time.sleep(0.05)


def _silent(conn: socket.socket) -> None:
    time.sleep(2.0)


def _reply(body: bytes) -> Callable[[socket.socket], None]:
    def answer(conn: socket.socket) -> None:
        conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Type: application/json\r\nContent-Length: "
                     + str(len(body)).encode() + b"\r\n\r\n" + body)
    return answer


@pytest.mark.parametrize("answer", [_drip, _silent], ids=["drip", "silent"])
def test_the_deadline_bounds_the_whole_call(answer: Callable[[socket.socket], None]) -> None:
    peer = _Peer(answer)
    try:
        robot = HttpVelocityRobot(f"http://127.0.0.1:{peer.port}", timeout_s=0.3)
        began = time.monotonic()
        with pytest.raises(RobotError, match=r"GET /odom: no answer within 0\.3 s"):
            robot.odometry()
        elapsed = time.monotonic() - began
        assert 0.29 <= elapsed < 0.3 + 0.2, elapsed
    finally:
        peer.close()


@pytest.mark.parametrize(("body", "endpoint"), [
    (b'{"t": 0, "x": 0, "y": 0, "yaw": 0, "v": "fast", "omega": 0}', "GET /odom: bad odometry"),
    (b'{"t": 0, "x": 0}', "GET /odom: bad odometry"),
    (b"<html>", "GET /odom: answer is not JSON"),
])
def test_bad_answers_raise_with_the_endpoint(body: bytes, endpoint: str) -> None:
    peer = _Peer(_reply(body))
    try:
        with pytest.raises(RobotError, match=endpoint):
            HttpVelocityRobot(f"http://127.0.0.1:{peer.port}").odometry()
    finally:
        peer.close()


def test_a_base_that_is_gone_raises_with_the_endpoint() -> None:
    with socket.create_server(("127.0.0.1", 0)) as sock:
        port = sock.getsockname()[1]
    robot = HttpVelocityRobot(f"http://127.0.0.1:{port}")
    with pytest.raises(RobotError, match=r"POST /cmd_vel: ConnectionRefusedError"):
        robot.command(0.1, 0.0)
    with pytest.raises(RobotError, match=r"POST /stop"):
        robot.stop()


def test_robot_failures_are_core_robot_errors() -> None:
    """One RobotError for every robot adapter, in core/errors.py; the HTTP adapter's name for it
    still works."""
    from livevln.adapters.robots import http

    assert http.RobotError is RobotError and issubclass(RobotError, LiveVLNError)
    assert not issubclass(RobotError, RemoteProtocolError)
    with socket.create_server(("127.0.0.1", 0)) as sock:
        port = sock.getsockname()[1]
    with pytest.raises(RobotError) as exc_info:
        HttpVelocityRobot(f"http://127.0.0.1:{port}").odometry()
    assert type(exc_info.value) is RobotError
    assert str(exc_info.value).startswith("GET /odom: ConnectionRefusedError")


def test_a_trail_whose_base_is_gone_keeps_no_path_of_the_previous_episode(
        sim: SimVelocityRobot) -> None:
    server = VelocityApiServer(sim)
    server.serve_in_thread()
    trail = OdometryTrail(HttpVelocityRobot(server.url))
    try:
        trail.reset()  # the first episode: the base answers and moves
        for _ in range(5):
            trail.command(0.4, 0.0)
            sim.advance(0.2)
            trail.odometry()
        assert len(trail.trajectory) > 3 and len(trail.speeds) > 3
    finally:
        server.close()  # the robot computer is gone before the next episode
    with pytest.raises(RobotError, match=r"GET /healthz: ConnectionRefusedError"):
        trail.reset()
    assert trail.trajectory == [] and trail.speeds == []  # not the first episode's path


def test_the_client_imports_without_heavy_packages() -> None:
    code = (f"import sys; import {MODULE}; "
            "print(sorted({'mujoco', 'numpy', 'matplotlib', 'torch'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "[]"


# ---- the command line ---------------------------------------------------------------------


def test_help_answers_the_questions(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        serve_main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for needle in ("--scene-seed", "--episode", "--port", "--time-scale", "--cmd-timeout",
                   "--max-v", "--max-omega", "--max-accel", "--max-alpha", "--trace",
                   "POST /cmd_vel", "GET  /odom", "last_command_t", "SIGTERM", "--camera",
                   "rgb_jpeg"):
        assert needle in out, needle


@pytest.mark.parametrize(("argv", "message"), [
    (["--episode", "100000"], "--episode must be in"),
    (["--scene-seed", "5"], "is in scene 1000, not 5"),
    (["--time-scale", "0"], "expected a finite number > 0"),
    (["--cmd-timeout", "nan"], "expected a finite number > 0"),
    (["--port", "70000"], "--port must be in"),
])
def test_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str], argv: list[str],
                                   message: str) -> None:
    with pytest.raises(SystemExit) as exit_:
        serve_main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_a_port_in_use_exits_1_and_restores_the_signal_handlers(
        capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("mujoco")
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with socket.create_server(("127.0.0.1", 0)) as taken:
        assert serve_main(["--port", str(taken.getsockname()[1])]) == 1
    assert "cannot listen on 127.0.0.1:" in capsys.readouterr().err
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_the_server_process_exits_0_on_sigint() -> None:
    pytest.importorskip("mujoco")
    server = subprocess.Popen([sys.executable, "-m", MODULE, "--time-scale", "0.5"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        listening = stream_lines(server.stdout).get(timeout=60)
        assert listening.startswith("listening on http://127.0.0.1:"), listening
        url = listening.split()[-1]
        assert HttpVelocityRobot(url, timeout_s=2.0).odometry().v == 0.0
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=30) == 0
        assert server.stderr is not None and server.stderr.read() == ""
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(timeout=10)


# ---- the SIGKILL test: the robot computer and its client as two processes ---------------------

SCALE = 0.2  # wall seconds per robot second: five robot seconds per wall second
CMD_TIMEOUT = 0.5
SPEED = 0.4
CONTROL_PERIOD = 0.1  # the client streams at 10 Hz of robot time; the trace samples at 10 Hz

CLIENT = textwrap.dedent("""
    import sys, time
    from livevln.adapters.robots.velocity_http import HttpVelocityRobot
    from livevln.core.errors import RobotError

    url, scale, speed = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    robot = HttpVelocityRobot(url)
    robot.reset()
    print("streaming", flush=True)
    period = 0.1 * scale  # 10 Hz of robot time, in wall seconds
    tick = time.monotonic()
    while True:
        try:
            robot.command(speed, 0.0)
        except RobotError as exc:
            print(exc, file=sys.stderr, flush=True)
        tick = max(tick + period, time.monotonic())
        time.sleep(max(0.0, tick - time.monotonic()))
""")


def _trace(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]


def test_a_sigkilled_client_leaves_the_robot_at_rest(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    trace_path = tmp_path / "trace.jsonl"
    server_err = (tmp_path / "server.err").open("w")
    client_err = (tmp_path / "client.err").open("w")
    server = subprocess.Popen(
        [sys.executable, "-m", MODULE, "--time-scale", str(SCALE), "--cmd-timeout",
         str(CMD_TIMEOUT), "--trace", str(trace_path)],
        stdout=subprocess.PIPE, stderr=server_err, text=True)
    client: subprocess.Popen[str] | None = None
    try:
        assert server.stdout is not None
        listening = stream_lines(server.stdout).get(timeout=60)
        match = re.fullmatch(r"listening on (http://127\.0\.0\.1:\d+)\n", listening)
        assert match, (listening, (tmp_path / "server.err").read_text())
        url = match.group(1)
        observer = HttpVelocityRobot(url, timeout_s=2.0)

        client = subprocess.Popen([sys.executable, "-c", CLIENT, url, str(SCALE), str(SPEED)],
                                  stdout=subprocess.PIPE, stderr=client_err, text=True)
        assert client.stdout is not None
        assert stream_lines(client.stdout).get(timeout=60) == "streaming\n"
        moving = poll(observer.odometry, lambda o: o.v == SPEED, 30, "the robot to move")
        # Stream a while at speed (longer than the watchdog's timeout), then kill mid-motion.
        poll(observer.odometry, lambda o: o.t >= moving.t + 2 * CMD_TIMEOUT, 30,
              "a second of streaming")
        client.send_signal(signal.SIGKILL)
        client.wait(timeout=10)
        killed = observer.odometry()
        rest = poll(observer.odometry, lambda o: o.v == 0.0 and o.omega == 0.0, 30,
                     "the robot to come to rest")
        poll(lambda: _trace(trace_path), lambda tr: bool(tr) and tr[-1]["t"] > rest.t + 0.2,
              10, "the trace to show the rest")
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
    finally:
        for proc in (client, server):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        server_err.close()
        client_err.close()

    trace = _trace(trace_path)
    last_command = trace[-1]["last_command_t"]
    assert last_command is not None and last_command <= killed.t
    in_motion = [i for i, s in enumerate(trace) if s["v"] != 0.0 or s["omega"] != 0.0]
    assert in_motion, "the trace never saw the robot move"
    assert trace[in_motion[-1]]["t"] > last_command  # it kept moving after the last command ...
    assert all(s["v"] == 0.0 and s["omega"] == 0.0 for s in trace[in_motion[-1] + 1:])
    rest_since = trace[-1]["rest_since"]  # ... and came to rest at this robot time (10 ms steps)
    assert rest_since is not None and rest_since > last_command
    # The watchdog fires on the first 10 ms physics step past the timeout, and the base then
    # brakes at its emergency deceleration: SPEED / estop_accel = 0.04 s, inside one period.
    measured = rest_since - last_command
    braking = SPEED / LIMITS.estop_accel
    assert braking <= CONTROL_PERIOD
    bound = CMD_TIMEOUT + CONTROL_PERIOD
    print(f"\nSIGKILL -> rest over HTTP: last command at robot t={last_command:.3f} s, "
          f"client killed by t={killed.t:.2f} s, at rest at t={rest_since:.3f} s: "
          f"{measured:.3f} robot s from the last command to rest (watchdog {CMD_TIMEOUT} + "
          f"emergency braking {braking:.2f}; asserted {CMD_TIMEOUT + braking - 0.01:.2f}.."
          f"{bound:.2f} = cmd_timeout_s + one control period); "
          f"{(rest_since - killed.t):.2f} robot s from the kill")
    assert CMD_TIMEOUT + braking - 0.01 - 1e-9 <= measured <= bound, measured
