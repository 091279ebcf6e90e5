"""The velocity base's camera: the simulated base renders it on the server's side and sends it
with each ``/frame``, so that a navigator that reads images (here the OpenAI-compatible chat
navigator, against a fake vLLM server on loopback) drives ``--robot velocity-http`` end to end."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import html
import io
import json
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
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


class _AnyUrl(str):
    def __eq__(self, other: object) -> bool:
        return isinstance(other, str) and other.startswith(("http://", "navida+openai://"))

    __hash__ = str.__hash__


ANY_URL = _AnyUrl("a URL")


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


@dataclass
class FieldRun:
    out: Path
    code: int
    stdout: str
    seen: list[dict[str, Any]]  # the chat server's record of each request
    sizes: set[tuple[int, int]]  # the sizes of every image it got
    current: list[str]  # a digest of each request's current (last) frame


@pytest.fixture(scope="module")
def field_run(tmp_path_factory: pytest.TempPathFactory) -> FieldRun:
    """``livevln run --robot velocity-http`` with blocking and livevln: the base in its own
    process renders its camera, the model is a fake vLLM server on loopback that answers left
    turns."""
    pytest.importorskip("mujoco")
    from livevln.cli.main import main

    chat = ChatServer(lambda prefix, n: " turn left 45 degree" if prefix else
                      "turn left 45 degree", instruction=INSTRUCTION)
    sizes: set[tuple[int, int]] = set()
    current: list[str] = []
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
    out = tmp_path_factory.mktemp("field") / "run"
    printed = io.StringIO()
    try:
        assert base.stdout is not None
        found = re.fullmatch(r"listening on (\S+)\n", base.stdout.readline())
        assert found, "the velocity base did not start"
        with contextlib.redirect_stdout(printed):
            code = main(["run", "--server", chat.url(), "--robot", "velocity-http",
                         "--robot-url", found.group(1), "--instruction", INSTRUCTION,
                         "--runtimes", "blocking,livevln", "--step-limit", "12",
                         "--time-scale", str(SCALE), "--quiet", "--format", "json",
                         "--out", str(out)])
    finally:
        base.terminate()
        base.wait(timeout=20)
        chat.close()
    assert not chat.violations, chat.violations
    return FieldRun(out, code, printed.getvalue(), chat.seen, sizes, current)


def test_livevln_run_drives_a_velocity_base_with_a_camera_through_a_chat_navigator(
        field_run: FieldRun) -> None:
    """The whole way: ``livevln run --robot velocity-http`` sends each frame's JPEG to the
    chat server, and the base turns the way the model's answers say."""
    assert field_run.code == 0
    doc = json.loads(next(field_run.out.glob("*.json")).read_text())
    (episode,) = doc["runtimes"]["livevln"]["episodes"]
    assert episode["outcome"] == "step_limit", episode["reason"]
    assert {row[3] for row in episode["units"]} == {"turn_left"}  # the model's every unit
    assert len(field_run.seen) >= 6 and field_run.sizes == {(64, 48)}
    assert [s["images"] for s in field_run.seen[:3]] == [1, 2, 3]  # the history grows
    # The camera turned with the base: the later rounds see other views than the first.
    assert len(set(field_run.current)) >= 3
    assert episode["metrics"]["path_length"] < 0.2  # in place


def test_the_field_runs_report_is_the_runs_with_its_verdict_and_no_paper_rows(
        field_run: FieldRun, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    from livevln.cli.main import main
    from livevln.eval.plots import WAITING_TITLE

    printed = json.loads(field_run.stdout)  # the tables run printed: the verdict first
    assert printed[0]["title"].startswith("Verdict, profile navida-g1 (measured in real time "
                                          "on the velocity-http robot): ")
    assert any(t["title"].startswith("Motion of the base") for t in printed)
    assert not any(row[0].startswith("paper ") for t in printed for row in t["rows"])
    assert main(["report", str(field_run.out)]) == 0
    page = (field_run.out / "report.html").read_text()
    assert "<title>livevln run</title>" in page and "<h1>livevln run</h1>" in page
    manifest = json.loads((field_run.out / "manifest.json").read_text())
    assert shlex.split(manifest["command"])[1:] == [
        "run", "--server", ANY_URL, "--robot", "velocity-http", "--robot-url", ANY_URL,
        "--instruction", INSTRUCTION, "--runtimes", "blocking,livevln", "--step-limit", "12",
        "--time-scale", str(SCALE), "--quiet", "--format", "json", "--out",
        str(field_run.out)]
    assert html.escape(f"--instruction '{INSTRUCTION}'") in page  # its quotes kept
    assert "livevln 0.1.0; navida-g1: measured in real time on the velocity-http robot." in page
    assert page.index("<h2>Verdict</h2>") < page.index("Waiting ratio") < page.index(
        "<h2>Profile")
    assert page.count("Verdict, profile navida-g1 (") == 1  # once, at the top
    assert "paper navida" not in page and "Unitree G1" not in page
    assert "Motion of the base" in page and "lower is better" in page
    assert "lower is better" in WAITING_TITLE
    tables = (field_run.out / "tables.md").read_text()
    assert tables.startswith("# livevln run tables") and "paper navida" not in tables
