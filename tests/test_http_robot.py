"""The HTTP motion API robot, against a small server implementing that API on loopback."""

from __future__ import annotations

import io
import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

import livevln.eval.served  # noqa: F401  (registers the oracle with build_factory)
from livevln.adapters.navigators.served import build_factory
from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig, RobotError
from livevln.adapters.timemodel import load_profile
from livevln.adapters.transport.server import (
    NavigatorServer,
    ServerConfig,
    ServerThread,
)
from livevln.core.units import FORWARD, LEFT, ActionUnit, Kind
from livevln.eval.realtime import RunConfig, run_realtime
from livevln.world.episodes import load_episodes
from livevln.world.sim import Noise, World

EPISODE = load_episodes("val_unseen")[1]
SECONDS_PER_METRE = 0.4  # a fast robot: 0.1 s per 25 cm step
SECONDS_PER_DEGREE = 0.1 / 15


class FakeMotionApi:
    """A robot behind the documented motion API, moving a MuJoCo world's agent."""

    def __init__(self) -> None:
        self.world = World.from_seed(EPISODE.scene_seed, width=32, height=24,
                                     noise=Noise(0.0, 0.0, 0.0))
        self.world.place(EPISODE.start)
        self.stop = threading.Event()
        self.calls: list[str] = []
        self.fail_forward = False
        self.nan_pose = False
        api = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def _json(self, body: object, code: int = 200) -> None:
                data = json.dumps(body).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self) -> None:
                api.calls.append(f"GET {self.path}")
                if self.path == "/pose":
                    p = api.world.pose
                    self._json({"x": math.nan if api.nan_pose else p.x, "y": p.y, "yaw": p.yaw})
                elif self.path == "/frame":
                    from PIL import Image

                    buf = io.BytesIO()
                    Image.fromarray(np.full((24, 32, 3), 128, np.uint8)).save(buf, "JPEG")
                    data = buf.getvalue()
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                else:
                    self._json({"error": "no such endpoint"}, 404)

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length", "0"))
                body = json.loads(self.rfile.read(length) or b"{}")
                api.calls.append(f"POST {self.path} {json.dumps(body)}")
                if self.path == "/stop":
                    api.stop.set()
                    self._json({"ok": True})
                    return
                if self.path == "/forward":
                    if api.fail_forward:
                        self._json({"error": "motor fault"}, 500)
                        return
                    api.stop.clear()
                    d = float(body["distance_m"])
                    stopped = api.stop.wait(d * SECONDS_PER_METRE)
                    if not stopped:
                        api.world.pose, _ = api.world.move(api.world.pose, d)
                    self._json({"ok": not stopped})
                elif self.path == "/rotate":
                    api.stop.clear()
                    a = float(body["angle_deg"])
                    if not api.stop.wait(abs(a) * SECONDS_PER_DEGREE):
                        api.world.pose = api.world.pose.turned(math.radians(a))
                    self._json({"ok": True})
                else:
                    self._json({"error": "no such endpoint"}, 404)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.world.close()


@pytest.fixture()
def api():
    fake = FakeMotionApi()
    yield fake
    fake.close()


def test_units_become_motion_calls_and_sensing_reads_frame_and_pose(api: FakeMotionApi) -> None:
    robot = HttpRobot(HttpRobotConfig(api.url))
    robot.reset()
    start = api.world.pose
    robot.execute(ActionUnit(Kind.FORWARD, 2))
    robot.execute(LEFT)
    assert 'POST /forward {"distance_m": 0.5}' in api.calls
    assert 'POST /rotate {"angle_deg": 15.0}' in api.calls
    frame = robot.sense()
    assert frame["rgb"].shape == (24, 32, 3)
    assert frame["pose"][2] == pytest.approx(start.yaw + math.radians(15), abs=1e-6)
    assert len(robot.trajectory) == 3


def test_halt_interrupts_a_move_and_errors_are_clear(api: FakeMotionApi) -> None:
    robot = HttpRobot(HttpRobotConfig(api.url))
    worker = threading.Thread(target=robot.execute, args=(ActionUnit(Kind.FORWARD, 3),))
    started = time.monotonic()
    worker.start()
    time.sleep(0.05)
    robot.halt()
    worker.join(timeout=5)
    assert time.monotonic() - started < 0.25  # well before the 0.3 s the move would take
    assert "POST /stop {}" in api.calls
    api.fail_forward = True
    with pytest.raises(RobotError, match="HTTP 500"):
        robot.execute(FORWARD)
    dead = HttpRobot(HttpRobotConfig("http://127.0.0.1:9", frame_timeout_s=0.5))
    with pytest.raises(RobotError, match="GET /frame"):
        dead.sense()
    with pytest.raises(RobotError, match="POST /stop"):  # an unconfirmed stop is a fault
        dead.halt()


def test_a_non_finite_pose_is_a_robot_fault_not_a_crash(api: FakeMotionApi) -> None:
    """The review: NaN odometry crashed the run after the robot had stopped."""
    robot = HttpRobot(HttpRobotConfig(api.url))
    api.nan_pose = True  # json.dumps writes NaN, which Python's json reads back
    with pytest.raises(RobotError, match=r"GET /pose: non-finite pose"):
        robot.sense()


def test_runtime_drives_the_http_robot_through_an_episode(api: FakeMotionApi, tmp_path: Path
                                                         ) -> None:
    preset, factory = build_factory("oracle", "navida")
    with ServerThread(NavigatorServer(ServerConfig("oracle", preset, factory, port=0))) as srv:
        doc = run_realtime(RunConfig(server=srv.url, runtimes=("livevln",),
                                     profile=load_profile("navida-g1"), episodes=(EPISODE,),
                                     time_scale=1.0, out=tmp_path, robot="http",
                                     robot_url=api.url))
    entry = doc["runtimes"]["livevln"]["episodes"][0]
    assert entry["outcome"] == "stopped"
    assert entry["metrics"]["sr"] in (0.0, 1.0) and len(entry["trajectory"]) > 5
    assert any(c.startswith("POST /forward") for c in api.calls)
