"""`livevln run` on a real robot: an instruction, no world, every robot failure a clean end.

The robot is examples/motion_api_server.py (a unicycle behind the unit-level HTTP motion API, not
the simulator) and the navigator a real `livevln serve` on loopback; every run is a subprocess
with a deadline, so that a hang fails the test instead of stalling the suite.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import null_server

from livevln.cli.deploy import start_server_process

ROOT = Path(__file__).resolve().parents[1]
MOTION_API = ROOT / "examples" / "motion_api_server.py"
SCALE = 0.2  # wall seconds per robot second
HEAVY = {"mujoco", "skfmm", "matplotlib", "torch", "transformers", "scipy"}

# The client in its own interpreter, reporting what it imported after the run.
CLIENT = """
import json, sys
from livevln.cli.main import main
code = main(sys.argv[1:])
heavy = sorted({name.split(".")[0] for name in sys.modules} & set(HEAVY_MODULES))
print("IMPORTED-HEAVY " + json.dumps(heavy))
sys.exit(code)
"""


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    yield from null_server(SCALE)


def _motion_api(*options: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, str(MOTION_API), "--port", "0", "--time-scale",
                             str(SCALE), *options], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    match = re.fullmatch(r"listening on (http://127\.0\.0\.1:\d+)\n", line)
    if not match:
        proc.kill()
        raise AssertionError(f"motion API did not start: {line!r} {proc.stderr.read()!r}")
    return proc, match.group(1)


def _run(server: str, robot_url: str, out: Path, *extra: str, timeout: float = 60.0
         ) -> tuple[int, str, str, float]:
    argv = ["run", "--server", server, "--robot", "http", "--robot-url", robot_url,
            "--instruction", "walk down the hall and stop at the door", "--step-limit", "8",
            "--time-scale", str(SCALE), "--out", str(out), *extra]
    started = time.monotonic()
    code = CLIENT.replace("HEAVY_MODULES", repr(sorted(HEAVY)))
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          timeout=timeout)
    return done.returncode, done.stdout, done.stderr, time.monotonic() - started


def _calls(api: subprocess.Popen[str]) -> str:
    api.terminate()
    _, err = api.communicate(timeout=10)
    return err


def test_a_real_robot_follows_an_instruction_without_a_world(server: str, tmp_path: Path
                                                             ) -> None:
    api, url = _motion_api("--verbose")
    try:
        code, out, err, _ = _run(server, url, tmp_path / "run")
    finally:
        calls = _calls(api)
    assert code == 0, err
    assert "IMPORTED-HEAVY []" in out  # no simulator, report or ML package on the robot side
    doc = json.loads((tmp_path / "run" / "navida-g1.json").read_text())
    episode = doc["runtimes"]["livevln"]["episodes"][0]
    assert doc["config"]["scenario"] == "field"
    assert episode["instruction"] == "walk down the hall and stop at the door"
    assert episode["outcome"] == "step_limit"  # the null navigator never says STOP
    metrics = episode["metrics"]
    assert "sr" not in metrics and "spl" not in metrics  # nothing knows the goal
    assert metrics["n_round"] >= 2 and metrics["t_episode"] > 0
    # The null navigator answers forward steps: the odometry trajectory is the 8 steps, 2 m.
    assert metrics["path_length"] == pytest.approx(8 * 0.25, abs=0.02)
    assert "POST /forward" in calls and "POST /stop" in calls
    log = (tmp_path / "run" / "logs" / "navida-g1_livevln_ep0.jsonl").read_text()
    assert log.splitlines()[0].startswith("{") and "walk down the hall" in log
    # The report draws the odometry alone: no world is built for a real robot's run.
    report = subprocess.run([sys.executable, "-c", CLIENT.replace(
        "HEAVY_MODULES", repr(["mujoco", "skfmm"])), "report", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert "IMPORTED-HEAVY []" in report.stdout
    assert (tmp_path / "run" / "img" / "trajectory_navida-g1_ep0.png").stat().st_size > 1000


@pytest.mark.parametrize(("fault", "call", "words"), [
    ("frame:2", "sense", "GET /frame: HTTP 500"),
    ("forward:2", "execute", "POST /forward: HTTP 500"),
    ("pose:4", "odometry", "GET /pose: HTTP 500"),
    ("stop:1", "stop", "halt failed: RobotError: the stop was not confirmed (3 tries"),
])
def test_every_robot_failure_ends_the_run_with_the_reason(server: str, tmp_path: Path,
                                                          fault: str, call: str,
                                                          words: str) -> None:
    api, url = _motion_api("--fail", fault, "--verbose")
    try:
        code, out, err, took = _run(server, url, tmp_path / "run", timeout=60)
    finally:
        calls = _calls(api)
    assert code == 1, (call, out, err)
    assert words in err and "Traceback" not in err, err
    assert "IMPORTED-HEAVY []" in out
    doc = json.loads((tmp_path / "run" / "navida-g1.json").read_text())
    episode = doc["runtimes"]["livevln"]["episodes"][0]
    reason = " ".join([episode["reason"] or "", *episode["robot_faults"]])
    assert words in reason
    # The robot was told to stop after the fault (for a failing stop: it was tried).
    assert "POST /stop" in calls
    # The fault ends the run at once, not at a deadline: well under the run's 60 s.
    print(f"\n{call} fault -> exit {code} in {took:.2f} s: {err.strip().splitlines()[-1]}")
    assert took < 30


def test_a_trickled_answer_meets_the_whole_call_deadline() -> None:
    """A motion API that sends its answer a byte a second never trips a per-read timeout
    (urllib's): the HTTP robot's deadline covers the whole call."""
    from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig, RobotError
    from livevln.core.units import FORWARD

    api, url = _motion_api("--trickle", "forward:1")
    try:
        robot = HttpRobot(HttpRobotConfig(url, motion_timeout_s=1.0))
        started = time.monotonic()
        with pytest.raises(RobotError, match=r"POST /forward: no complete answer within 1 s"):
            robot.execute(FORWARD)
        took = time.monotonic() - started
    finally:
        _calls(api)
    assert took < 2.0, took


def test_a_stop_that_goes_unanswered_is_tried_again() -> None:
    from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig

    api, url = _motion_api("--hang", "stop:1", "--verbose")
    try:
        robot = HttpRobot(HttpRobotConfig(url, stop_timeout_s=1.5))
        started = time.monotonic()
        robot.halt()  # the first try meets its share of the budget, the second is answered
        took = time.monotonic() - started
    finally:
        calls = _calls(api)
    assert "hanging stop call 1" in calls and "POST /stop" in calls, calls  # then answered
    assert 0.4 < took < 1.5, took


# ---- the same over ROS 2 / DDS: the simulated base as a DDS node in its own process ------------


def _dds_run(server: str, out: Path, domain: int, env: dict[str, str], *extra: str,
             timeout: float = 60.0) -> subprocess.Popen[str]:
    argv = ["run", "--server", server, "--robot", "ros2", "--ros2-domain", str(domain),
            "--instruction", "follow the corridor", "--step-limit", "40", "--time-scale",
            str(SCALE), "--motion", "continuous", "--out", str(out), *extra]
    code = CLIENT.replace("HEAVY_MODULES", repr(sorted(HEAVY)))
    return subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


@pytest.fixture
def dds_env() -> tuple[int, dict[str, str]]:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("mujoco")
    import os

    from livevln.adapters.robots.ros2 import loopback_dds_config

    domain = 100 + (os.getpid() + time.monotonic_ns()) % 100
    return domain, {**os.environ, "CYCLONEDDS_URI": loopback_dds_config()}


def test_a_dds_node_killed_mid_episode_ends_it_with_the_reason(
        server: str, tmp_path: Path, dds_env: tuple[int, dict[str, str]]) -> None:
    from livevln.adapters.robots.ros2_node import NodeProcess

    domain, env = dds_env
    node = NodeProcess(["--time-scale", str(SCALE), "--domain-id", str(domain), "--images"],
                       env={"CYCLONEDDS_URI": env["CYCLONEDDS_URI"]})
    client = _dds_run(server, tmp_path / "run", domain, env)
    try:
        time.sleep(2.0)  # a few units into the episode (40 steps take longer than this)
        assert client.poll() is None, client.communicate()
        node.proc.kill()  # the robot computer dies: no more odometry
        killed = time.monotonic()
        out, err = client.communicate(timeout=60)
        took = time.monotonic() - killed
    finally:
        node.kill()
        if client.poll() is None:
            client.kill()
    assert client.returncode == 1, (out, err)
    assert "odometry" in err and "Traceback" not in err, err
    assert "IMPORTED-HEAVY []" in out
    print(f"\nDDS node killed -> client exit 1 in {took:.2f} s: {err.strip().splitlines()[-1]}")
    assert took < 10


def test_a_dds_robot_without_a_camera_is_refused_at_reset(
        server: str, tmp_path: Path, dds_env: tuple[int, dict[str, str]]) -> None:
    from livevln.adapters.robots.ros2_node import NodeProcess

    domain, env = dds_env
    # The node publishes its camera on another topic: nothing on the one the client reads.
    with NodeProcess(["--time-scale", str(SCALE), "--domain-id", str(domain),
                      "--image-topic", "elsewhere/compressed"],
                     env={"CYCLONEDDS_URI": env["CYCLONEDDS_URI"]}):
        client = _dds_run(server, tmp_path / "run", domain, env)
        started = time.monotonic()
        out, err = client.communicate(timeout=60)
        took = time.monotonic() - started
    assert client.returncode == 2, (out, err)  # before any episode: as a bad input
    assert "first reset" in err and "image" in err and "Traceback" not in err, err
    print(f"\nno camera -> exit 2 in {took:.2f} s: {err.strip().splitlines()[-1]}")


# ---- what stops a run between episodes: results kept, the reason said, exit 1 ----------------


class _KillAfterFirstEpisode:
    """Follows the run (the live status's place) and kills a process when episode 1 ends."""

    def __init__(self, proc: subprocess.Popen[bytes] | subprocess.Popen[str]) -> None:
        self.proc = proc

    def start_episode(self, label: str, source: object) -> None:
        pass

    def connection(self, state: str, detail: str) -> None:
        pass

    def end_episode(self, record: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def _field_config(server: str, robot: str, url: str, out: Path, observer: object,
                  instructions: tuple[str, ...]):  # type: ignore[no-untyped-def]
    from livevln.adapters.timemodel import load_profile
    from livevln.deploy.field import FieldConfig

    return FieldConfig(server=server, runtimes=("livevln",), profile=load_profile("navida-g1"),
                       instructions=instructions, robot=robot, robot_url=url, out=out,
                       time_scale=SCALE, step_limit=4, observer=observer)  # type: ignore[arg-type]


def test_a_server_lost_between_episodes_stops_the_run_and_keeps_the_first(tmp_path: Path
                                                                          ) -> None:
    from livevln.deploy.field import run_field

    proc, port = start_server_process("navida-g1", SCALE, navigator="null")
    api, url = _motion_api()
    try:
        doc = run_field(_field_config(f"ws://127.0.0.1:{port}", "http", url, tmp_path,
                                      _KillAfterFirstEpisode(proc), ("go", "come back")))
    finally:
        _calls(api)
        if proc.poll() is None:
            proc.kill()
    assert [e["instruction"] for e in doc["runtimes"]["livevln"]["episodes"]] == ["go"]
    assert len(doc["faults"]) == 1 and "episode 2 did not start: the server" in doc["faults"][0]
    assert json.loads((tmp_path / "navida-g1.json").read_text())["faults"] == doc["faults"]


def _velocity_base(*options: str) -> tuple[subprocess.Popen[str], str]:
    base = subprocess.Popen([sys.executable, "-m", "livevln.adapters.robots.velocity_http",
                             "--time-scale", str(SCALE), *options], stdout=subprocess.PIPE,
                            text=True, stderr=subprocess.DEVNULL)
    assert base.stdout is not None
    url = re.fullmatch(r"listening on (\S+)\n", base.stdout.readline())
    if not url:
        base.kill()
        raise AssertionError("the velocity base did not start")
    return base, url.group(1)


def test_a_velocity_base_gone_at_the_end_is_a_fault_not_a_crash(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from livevln.adapters.navigators.served import build_factory
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
    from livevln.deploy.field import failed, run_field

    # A navigator that reads the pose only: what a velocity base without a camera can serve.
    preset, factory = build_factory("null", "navida")
    navigator = NavigatorServer(ServerConfig("null", preset, factory, port=0, inputs=("pose",)))
    base, url = _velocity_base()
    try:
        with ServerThread(navigator) as running:
            doc = run_field(_field_config(running.url, "velocity-http", url, tmp_path,
                                          _KillAfterFirstEpisode(base), ("go",)))
    finally:
        if base.poll() is None:
            base.kill()
    (episode,) = doc["runtimes"]["livevln"]["episodes"]
    assert episode["outcome"] == "step_limit"  # the episode itself ran to its end, then
    assert failed(episode)  # its last odometry read found the base gone
    assert any("closing the robot failed" in f and "POST /stop" in f for f in doc["faults"])


def test_a_navigator_that_needs_frames_is_refused_for_a_robot_without_a_camera(
        server: str, tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from livevln.core.errors import ConfigError
    from livevln.deploy.field import run_field

    base, url = _velocity_base("--camera", "none")
    try:
        with pytest.raises(ConfigError, match="needs camera frames and --robot velocity-http"):
            run_field(_field_config(server, "velocity-http", url, tmp_path,
                                    _KillAfterFirstEpisode(base), ("go",)))
    finally:
        base.kill()
