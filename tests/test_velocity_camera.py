"""The velocity base's camera: the simulated base renders it on the server's side and sends it
with each ``/frame``, so that a navigator that reads images (here the OpenAI-compatible chat
navigator, against a fake vLLM server on loopback) drives ``--robot velocity-http`` end to end."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("PIL")

from PIL import Image
from test_openai_chat import ChatServer

from livevln.adapters.robots.velocity_http import HttpVelocityRobot, VelocityApiServer
from livevln.core.errors import RobotError

SCALE = 0.2  # wall seconds per robot second
INSTRUCTION = "turn around and look at the room"


def _image(jpeg: bytes) -> Image.Image:
    image = Image.open(io.BytesIO(jpeg))
    image.load()
    return image


@pytest.fixture()
def sim_api() -> Iterator[tuple[Any, VelocityApiServer]]:
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.velocity_sim import SimVelocityRobot
    from livevln.world.episodes import load_episodes
    from livevln.world.sim import World

    episode = load_episodes("val_unseen")[0]
    world = World.from_seed(episode.scene_seed, width=64, height=48)
    robot = SimVelocityRobot(world, episode.start, cmd_timeout_s=0.5, render=True)
    robot.start_realtime(SCALE)
    server = VelocityApiServer(robot, camera=True)
    server.serve_in_thread()
    try:
        yield robot, server
    finally:
        server.close()
        robot.close()
        world.close()


def test_a_base_with_a_camera_sends_a_jpeg_with_each_frame_that_follows_the_view(
        sim_api: tuple[Any, VelocityApiServer]) -> None:
    _, server = sim_api
    client = HttpVelocityRobot(server.url)
    assert client.camera is False  # not known before the reset reads /healthz
    client.reset()
    assert client.camera is True
    before = client.sense()
    assert _image(before["rgb_jpeg"]).size == (64, 48) and len(before["pose"]) == 3
    deadline = time.monotonic() + 5.0
    while abs(client.odometry().yaw - before["pose"][2]) < 1.0:  # turn in place ~60 degrees
        assert time.monotonic() < deadline, "the base did not turn"
        client.command(0.0, 1.0)
        time.sleep(0.05)
    client.stop()
    after = client.sense()
    assert after["pose"][:2] == pytest.approx(before["pose"][:2], abs=0.05)
    assert after["rgb_jpeg"] != before["rgb_jpeg"]  # another view, from the same place


def test_a_base_without_a_camera_says_so_and_sends_the_pose_only() -> None:
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.velocity_sim import SimVelocityRobot
    from livevln.world.episodes import load_episodes
    from livevln.world.sim import World

    episode = load_episodes("val_unseen")[0]
    world = World.from_seed(episode.scene_seed, width=64, height=48)
    try:
        robot = SimVelocityRobot(world, episode.start)
        with VelocityApiServer(robot) as server:
            server.serve_in_thread()
            client = HttpVelocityRobot(server.url)
            client.reset()
            assert client.camera is False and set(client.sense()) == {"pose", "bumped"}
    finally:
        world.close()


@pytest.mark.parametrize("value", ["not base64!", base64.b64encode(b"GIF89a").decode(), 7])
def test_a_frame_whose_image_is_not_a_base64_jpeg_is_a_robot_error(value: object) -> None:
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
    from threading import Thread

    body = json.dumps({"x": 0, "y": 0, "yaw": 0, "rgb_jpeg": value}).encode()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    Thread(target=http.serve_forever, daemon=True).start()
    try:
        with pytest.raises(RobotError, match="GET /frame: rgb_jpeg is not a base64 JPEG"):
            HttpVelocityRobot(f"http://127.0.0.1:{http.server_address[1]}").sense()
    finally:
        http.shutdown()
        http.server_close()


def test_the_camera_option_is_checked(capsys: pytest.CaptureFixture[str]) -> None:
    from livevln.adapters.robots.velocity_http import serve_main

    for bad in ("64", "0x48", "64x48x3", "big"):
        with pytest.raises(SystemExit) as caught:
            serve_main(["--camera", bad])
        assert caught.value.code == 2
        assert "expected WIDTHxHEIGHT" in capsys.readouterr().err


def test_livevln_run_drives_a_velocity_base_with_a_camera_through_a_chat_navigator(
        tmp_path: Path) -> None:
    """The whole way: the base in its own process renders its camera, ``livevln run --robot
    velocity-http`` sends each frame's JPEG to the chat server, and the base turns the way the
    model's answers say."""
    pytest.importorskip("mujoco")
    from livevln.cli.main import main

    chat = ChatServer(lambda prefix, n: " turn left 45 degree" if prefix else
                      "turn left 45 degree", instruction=INSTRUCTION)
    sizes: set[tuple[int, int]] = set()
    current: list[str] = []  # a digest of each request's current (last) frame
    check = chat._check

    def recording(body: dict[str, Any]) -> dict[str, Any]:
        for part in body["messages"][0]["content"]:
            if part["type"] == "image_url":
                data = base64.b64decode(part["image_url"]["url"].partition(",")[2])
                sizes.add(_image(data).size)
                last = hashlib.sha1(data).hexdigest()
        current.append(last)
        return check(body)

    chat._check = recording  # type: ignore[method-assign]
    base = subprocess.Popen([sys.executable, "-m", "livevln.adapters.robots.velocity_http",
                             "--time-scale", str(SCALE), "--camera", "64x48"],
                            stdout=subprocess.PIPE, text=True, stderr=subprocess.DEVNULL)
    try:
        assert base.stdout is not None
        found = re.fullmatch(r"listening on (\S+)\n", base.stdout.readline())
        assert found, "the velocity base did not start"
        out = tmp_path / "run"
        code = main(["run", "--server", chat.url(), "--robot", "velocity-http",
                     "--robot-url", found.group(1), "--instruction", INSTRUCTION,
                     "--runtimes", "livevln", "--step-limit", "12", "--time-scale", str(SCALE),
                     "--quiet", "--format", "json", "--out", str(out)])
    finally:
        base.terminate()
        base.wait(timeout=20)
        chat.close()
    assert code == 0 and not chat.violations, chat.violations
    doc = json.loads(next(out.glob("*.json")).read_text())
    (episode,) = doc["runtimes"]["livevln"]["episodes"]
    assert episode["outcome"] == "step_limit", episode["reason"]
    assert {row[3] for row in episode["units"]} == {"turn_left"}  # the model's every unit
    assert len(chat.seen) >= 3 and sizes == {(64, 48)}
    assert [s["images"] for s in chat.seen[:3]] == [1, 2, 3]  # the history grows
    # The camera turned with the base: the later rounds see other views than the first.
    assert len(set(current)) >= 2 and current[-1] != current[0]
    assert episode["metrics"]["path_length"] < 0.2  # in place
