"""The ROS 2 adapter against a real ROS 2 node, and as one: ROS 2 Jazzy's rclpy from PyPI on Fast
DDS (rmw_fastrtps_cpp) in the ROS 2 venv (``LIVEVLN_ROS2_VENV``, default ``.venv-ros2``; ``make
ros2-install``), across vendors from Cyclone DDS, on loopback.

- ``livevln run --robot ros2`` drives ``tests/rclpy_robot.py`` (an rclpy node: a unicycle
  behind ``cmd_vel``, odometry, a JPEG camera) with both backends (rclpy, from the ROS 2 venv;
  dds, from the ``[robot]``-only venv) and both message types; the robot reports the commands
  it received, its path, and what the ROS 2 graph API showed of the client's endpoints.
- the robot SIGKILLed mid-episode: the client exits 1 (a robot fault), promptly.
- the faults of ``tests/test_ros2.py`` for both backends, the adapter in the ROS 2 venv
  (``tests/ros2_driver.py``) and a Cyclone DDS peer here playing the base.
- the rclpy backend as a node: read-only parameters, its own QoS, ``use_sim_time`` on /clock.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import queue
import re
import signal
import subprocess
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import hang_guard, loopback_dds, null_server, poll, stream_lines

from livevln.adapters.robots.ros2 import loopback_dds_config
from livevln.core.errors import ConfigError, RobotError

ROOT = Path(__file__).resolve().parents[1]
ROS2_VENV = Path(os.environ.get("LIVEVLN_ROS2_VENV", ROOT / ".venv-ros2"))
ROS2_PYTHON = ROS2_VENV / "bin" / "python"
# `make robot-install`: the [robot] extra alone, no rclpy
ROBOT_VENV = Path(os.environ.get("LIVEVLN_ROBOT_VENV", ROOT / ".venv-robot"))
SCALE = 0.4  # wall seconds per robot second
STEPS = 6  # forward units per episode (the null navigator only goes forward)
BACKENDS = ("dds", "rclpy")
# A domain per test from 220..232, spread by pid (tests/test_ros2.py uses 100..219); the topics
# carry a prefix unique to the test and the process, so two runs that share a domain never meet.
_SERIAL = itertools.count()

# Skipped only where nobody asked for the venv: `make test` names it, and then it must be there.
needs_ros2 = pytest.mark.skipif(
    not ROS2_PYTHON.exists() and "LIVEVLN_ROS2_VENV" not in os.environ,
    reason=f"no ROS 2 venv at {ROS2_VENV} (make ros2-install, or set LIVEVLN_ROS2_VENV)")


def _place() -> tuple[int, str]:
    """(domain, topic prefix) for one test."""
    n = next(_SERIAL)
    return 220 + (os.getpid() * 7 + n) % 13, f"t{os.getpid()}x{n}"


def ros_env(tmp: Path, **extra: str) -> dict[str, str]:
    """The environment of a ROS 2 process: everything on loopback. Cyclone by its
    configuration; Fast DDS by ROS 2 Jazzy's discovery range (no multicast, localhost as its
    initial peer). The wheels' bootstrapper sets LD_LIBRARY_PATH by re-executing the venv's
    Python; its done-flag is dropped so that it runs for this venv, whatever ran before."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_DOMAIN_ID", "_ROS_WHEELS_BOOTSTRAP_COMPLETE", "ROS_LOCALHOST_ONLY")}
    env.update({"CYCLONEDDS_URI": loopback_dds_config(),
                "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "ROS_LOG_DIR": str(tmp / "ros-log"),
                "PYTHONUNBUFFERED": "1", **extra})
    return env


@pytest.fixture(autouse=True)
def _guard() -> Iterator[None]:
    """Every test ends within 120 s: a hang is a failure, not a stuck run."""
    yield from hang_guard(120)


@pytest.fixture(scope="module", autouse=True)
def _loopback() -> Iterator[None]:
    """Cyclone DDS on 127.0.0.1 in this process too (the fake bases)."""
    yield from loopback_dds()


# ---- configuration, and rclpy imported only when used ------------------------------------------


def test_backend_options_are_checked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("PIL")  # livevln run --robot ros2 asks for it first
    from livevln.adapters.robots import ros2
    from livevln.cli.main import main

    with pytest.raises(ConfigError, match=r"ros2\.backend must be one of rclpy, dds, got 'ros'"):
        ros2.Ros2Config(backend="ros")
    with pytest.raises(ConfigError, match=r"ros2\.node_name must be a ROS 2 node name"):
        ros2.Ros2Config(backend="dds", node_name="2robots")
    with pytest.raises(ConfigError, match=r"ros2\.use_sim_time needs the rclpy backend"):
        ros2.Ros2Config(backend="dds", use_sim_time=True)
    monkeypatch.setattr(ros2, "rclpy_import_error", lambda: "is not installed")
    assert ros2.default_backend() == "dds"
    assert ros2.Ros2Config().backend == "dds"
    with pytest.raises(ConfigError, match=r"ros2\.backend rclpy needs rclpy, which is not "
                                          r"installed: pip install 'livevln\[ros2\]'"):
        ros2.Ros2Config(backend="rclpy")
    # The CLI says so before it connects anywhere (nothing listens on port 9).
    code = main(["run", "--server", "ws://127.0.0.1:9", "--robot", "ros2", "--ros2-backend",
                 "rclpy", "--instruction", "go", "--out", str(tmp_path / "run")])
    assert code == 2
    err = capsys.readouterr().err
    assert "rclpy needs rclpy, which is not installed" in err and "--ros2-backend dds" in err


@needs_ros2
def test_the_rclpy_backend_imports_rclpy_only_when_built(tmp_path: Path) -> None:
    code = textwrap.dedent("""
        import sys
        sys.modules["rclpy"] = None  # as if the ros2 extra were not installed
        from livevln.adapters.robots import ros2, ros2_rclpy
        print(ros2.Ros2Config().backend, "rclpy" in sys.modules and sys.modules["rclpy"])
        try:
            ros2_rclpy.RclpyVelocityRobot(ros2.Ros2Config(backend="dds"))
        except ros2.ConfigError as exc:
            print(exc)
    """)
    out = subprocess.run([str(ROS2_PYTHON), "-c", code], capture_output=True, text=True,
                         timeout=60, env=ros_env(tmp_path))
    lines = out.stdout.splitlines()
    assert lines[0] == "dds None", out.stderr
    assert lines[1].startswith("ros2: the rclpy backend needs rclpy, which is not installed: "
                               "pip install 'livevln[ros2]'"), lines


@needs_ros2
def test_a_middleware_that_is_not_installed_is_refused_not_fatal(tmp_path: Path) -> None:
    """rcl ends the process (exit 102) when RMW_IMPLEMENTATION names a middleware it cannot
    load, on ``import rclpy``: the adapter checks first, falls back to dds by default, and
    says why when rclpy is asked for."""
    code = textwrap.dedent("""
        from livevln.adapters.robots.ros2 import ConfigError, Ros2Config
        print(Ros2Config().backend)
        try:
            Ros2Config(backend="rclpy")
        except ConfigError as exc:
            print(exc)
    """)
    out = subprocess.run([str(ROS2_PYTHON), "-c", code], capture_output=True, text=True,
                         timeout=60, env=ros_env(tmp_path, RMW_IMPLEMENTATION="rmw_nonesuch"))
    assert out.returncode == 0, (out.returncode, out.stderr)
    lines = out.stdout.splitlines()
    assert lines[0] == "dds"
    assert lines[1].startswith("ros2.backend rclpy needs rclpy, which cannot load "
                               "RMW_IMPLEMENTATION=rmw_nonesuch (no librmw_nonesuch.so"), lines


# ---- the adapter in the ROS 2 venv, driven from here --------------------------------------------


class Driver:
    """``tests/ros2_driver.py`` in the ROS 2 venv: robots of either backend, called over a
    pipe."""

    def __init__(self, tmp: Path) -> None:
        self.proc = subprocess.Popen([str(ROS2_PYTHON), str(ROOT / "tests" / "ros2_driver.py")],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=ros_env(tmp))
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._out = stream_lines(self.proc.stdout)
        self._err = stream_lines(self.proc.stderr)
        self._answer(60)  # {"ready": ...}

    def _answer(self, timeout: float) -> dict[str, Any]:
        try:
            line = self._out.get(timeout=timeout)
        except queue.Empty:
            line = ""
        if not line:
            raise AssertionError(f"the driver did not answer: {self.stderr()[-3000:]}")
        answer: dict[str, Any] = json.loads(line)
        return answer

    def stderr(self) -> str:
        lines = []
        while not self._err.empty():
            lines.append(self._err.get())
        return "".join(lines)

    def ask(self, request: dict[str, Any], timeout: float = 30) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return self._answer(timeout)

    def open(self, **config: Any) -> Remote:
        answer = self.ask({"op": "open", "config": config})
        if "raise" in answer:
            raise AssertionError(answer)
        return Remote(self, answer["ok"], config["backend"])

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class Remote:
    """One robot in the driver: ``call`` returns the method's value or raises its error."""

    def __init__(self, driver: Driver, robot_id: int, backend: str) -> None:
        self.driver, self.id, self.backend = driver, robot_id, backend
        self.elapsed = 0.0  # the last call's wall time, in the driver

    def call(self, name: str, *args: Any) -> Any:
        answer = self.driver.ask({"op": "call", "id": self.id, "name": name, "args": args})
        self.elapsed = answer["elapsed"]
        if "raise" in answer:
            kind = {"RobotError": RobotError, "ValueError": ValueError,
                    "ConfigError": ConfigError}[answer["raise"]]
            raise kind(answer["message"])
        return answer["ok"]

    def get(self, name: str) -> Any:
        return self.driver.ask({"op": "get", "id": self.id, "name": name})["ok"]

    def attempt(self, name: str) -> Callable[[], Any]:
        """``call(name)``, None on RobotError."""
        def attempt() -> Any:
            try:
                return self.call(name)
            except RobotError:
                return None

        return attempt

    def error(self, name: str) -> Callable[[], str | None]:
        """``call(name)``'s RobotError as text, None when it returns."""
        def error() -> str | None:
            try:
                self.call(name)
            except RobotError as exc:
                return str(exc)
            return None

        return error

    def topic(self, name: str) -> str:
        """A topic as this backend's messages name it (``rt/p/odom`` or ``/p/odom``)."""
        return re.escape(("rt/" if self.backend == "dds" else "/") + name)


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Driver]:
    pytest.importorskip("cyclonedds")
    proc = Driver(tmp_path_factory.mktemp("driver"))
    yield proc
    proc.close()


def _base(domain: int, prefix: str, cmd_vel: bool = True) -> Any:
    from test_ros2 import FakeBase

    return FakeBase(domain, prefix, cmd_vel=cmd_vel)


def _fields(backend: str, domain: int, prefix: str, **fields: Any) -> dict[str, Any]:
    return {"backend": backend, "domain_id": domain, "cmd_vel_topic": f"{prefix}/cmd_vel",
            "odom_topic": f"{prefix}/odom", "image_topic": f"{prefix}/image",
            "node_name": f"livevln_{prefix}", **fields}


@needs_ros2
@pytest.mark.parametrize("backend", BACKENDS)
def test_commands_on_the_wire_and_a_refused_one(driver: Driver, backend: str) -> None:
    domain, prefix = _place()
    base = _base(domain, prefix)
    base.stream_odom()
    robot = driver.open(**_fields(backend, domain, prefix, image_topic="", max_v=0.4,
                                  max_omega=1.0))
    try:
        assert robot.get("type") == {"dds": "DdsVelocityRobot",
                                     "rclpy": "RclpyVelocityRobot"}[backend]
        poll(lambda: robot.call("cmd_vel_subscribers"), lambda n: n == 1, 20,
              "the base's cmd_vel reader")
        poll(base.cmd_vel_writers, lambda n: n == 1, 20, "the client's writer, at the base")
        robot.call("reset")
        robot.call("command", 0.3, -0.2)
        robot.call("command", 2.0, -5.0)  # clipped to max_v, max_omega
        with pytest.raises(ValueError, match="velocity command must be finite"):
            robot.call("command", math.nan, 0.0)  # refused, after a zero Twist
        wire = poll(base.twists, lambda tw: len(tw) >= 4, 10, "four twists")
        assert wire == [(0.0, 0.0), (0.3, -0.2), (0.4, -1.0), (0.0, 0.0)]
        assert robot.get("commands") == 4
    finally:
        robot.call("close")
        base.close()


@needs_ros2
@pytest.mark.parametrize("backend", BACKENDS)
def test_odometry_stamps_that_stop_or_go_back(driver: Driver, backend: str) -> None:
    domain, prefix = _place()
    base = _base(domain, prefix)
    base.stream_odom(t=0.0, step=0.0)  # a bridge that leaves header.stamp at 0
    robot = driver.open(**_fields(backend, domain, prefix, image_topic="", odom_timeout_s=0.3,
                                  connect_timeout_s=10.0))
    odom = robot.topic(f"{prefix}/odom")
    try:
        first = poll(robot.attempt("odometry"), lambda o: o is not None, 20, "odometry")
        assert first["t"] == 0.0
        error = poll(robot.error("odometry"), lambda e: e is not None, 5, "constant stamps")
        assert error is not None and re.fullmatch(
            rf"ros2: the odometry stamps on {odom} do not advance: samples keep arriving, but "
            r"header\.stamp has stayed at 0\.000 s for \d\.\d\d s \(odom_timeout_s 0\.3\); does "
            r"the base stamp its odometry \(a bridge that leaves the stamp 0, a paused /clock\)\?",
            error), error
        assert robot.get("odom_count") > 10  # samples kept coming: not stale odometry

        base.restamp(10.0)  # the stamps advance again
        odo = poll(robot.attempt("odometry"), lambda o: o is not None, 5, "advancing stamps")
        assert odo["t"] >= 10.0
        base.restamp(1.0)  # the clock jumps back
        error = poll(robot.error("odometry"), lambda e: e is not None, 5, "the jump back")
        assert error is not None and re.fullmatch(
            rf"ros2: the odometry stamps on {odom} went backwards, from 10\.\d{{3}} s to "
            r"1\.000 s of the base's clock \(it jumped back: a restarted simulator or "
            r"/clock\?\); reset\(\) accepts the new clock", error), error
        robot.call("reset")  # a new episode on the new clock
        assert 1.0 <= robot.call("odometry")["t"] < 10.0  # the new clock, not the old one
    finally:
        robot.call("close")
        base.close()


@needs_ros2
@pytest.mark.parametrize("backend", BACKENDS)
def test_no_image_then_a_dead_base(driver: Driver, backend: str) -> None:
    domain, prefix = _place()
    base = _base(domain, prefix)
    base.stream_odom()
    robot = driver.open(**_fields(backend, domain, prefix, odom_timeout_s=0.5,
                                  connect_timeout_s=2.5))
    try:
        with pytest.raises(RobotError) as no_image:
            robot.call("reset")
        assert re.fullmatch(
            rf"ros2: no image on {robot.topic(prefix + '/image')} within connect_timeout_s "
            r"2\.5 s of starting: is the base publishing on DDS domain \d+ \(ROS_DOMAIN_ID\), "
            r".*, with compatible QoS\?", str(no_image.value)), no_image.value
        assert robot.call("odometry")["x"] == 1.0  # odometry flows all the same
        base.close()  # the base dies
        killed = time.monotonic()
        error = poll(robot.error("odometry"), lambda e: e is not None, 10, "stale odometry")
        noticed = time.monotonic() - killed
        assert error is not None and re.fullmatch(
            rf"ros2: odometry on {robot.topic(prefix + '/odom')} is stale: the latest arrived "
            r"\d\.\d\d s ago \(odom_timeout_s 0\.5\); the base or its driver stopped publishing",
            error), error
        assert robot.elapsed < 0.5  # a check, not a wait
        print(f"\n{backend}: base gone -> stale odometry noticed after {noticed:.2f} s "
              f"(odom_timeout_s 0.5; polled over a pipe)")
    finally:
        robot.call("close")
        base.close()


@needs_ros2
@pytest.mark.parametrize("backend", BACKENDS)
def test_no_cmd_vel_subscriber_at_reset(driver: Driver, backend: str) -> None:
    from cyclonedds.core import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from livevln.adapters.robots import ros2_msgs as m

    domain, prefix = _place()
    base = _base(domain, prefix, cmd_vel=False)
    # The only cmd_vel reader wants QoS that the adapter's writer does not offer.
    picky = DataReader(base.dp, Topic(base.dp, f"rt/{prefix}/cmd_vel", m.Twist_),
                       qos=Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal))
    base.stream_odom()
    robot = driver.open(**_fields(backend, domain, prefix, image_topic="",
                                  connect_timeout_s=2.5))
    try:
        with pytest.raises(RobotError) as exc:
            robot.call("reset")
        assert re.fullmatch(
            rf"ros2: nothing subscribes to {robot.topic(prefix + '/cmd_vel')} \(Twist\) on DDS "
            r"domain \d+ within connect_timeout_s 2\.5 s; 1 subscriber\(s\) asked for QoS this "
            r"writer does not offer \(reliable, volatile, keep-last 10; (DDS policy id 2|policy "
            r"DURABILITY)\): is the base's controller running \(and does it want TwistStamped "
            r"instead: cmd_vel_stamped\)\?", str(exc.value)), exc.value
        assert robot.elapsed >= 2.4
    finally:
        robot.call("close")
        del picky
        base.close()


@needs_ros2
def test_the_rclpy_backend_is_a_node_with_parameters_and_sim_time(driver: Driver) -> None:
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from ros2_clock import Clock_

    from livevln.adapters.robots import ros2_msgs as m
    from livevln.adapters.robots.ros2 import qos

    domain, prefix = _place()
    base = _base(domain, prefix)
    stamped = DataReader(base.dp, Topic(base.dp, f"rt/{prefix}/cmd_vel_s", m.TwistStamped_),
                         qos=qos("reliable", 10))
    clock = DataWriter(base.dp, Topic(base.dp, "rt/clock", Clock_),
                       qos=qos("reliable", 1, writer=True))
    robot = driver.open(**_fields("rclpy", domain, prefix, cmd_vel_topic=f"{prefix}/cmd_vel_s",
                                  cmd_vel_stamped=True, use_sim_time=True, max_v=0.4))
    try:
        params = robot.get("parameters")
        assert params["use_sim_time"] is True and params["max_v"] == 0.4
        assert params["cmd_vel_topic"] == f"{prefix}/cmd_vel_s" and params["odom_qos"] == (
            "best_effort")
        assert {"cmd_vel_stamped", "odom_timeout_s", "connect_timeout_s"} <= set(params)
        assert robot.get("qos") == {
            f"/{prefix}/cmd_vel_s": {"reliability": "RELIABLE", "durability": "VOLATILE",
                                     "history": "KEEP_LAST", "depth": 10},
            f"/{prefix}/odom": {"reliability": "BEST_EFFORT", "durability": "VOLATILE",
                                "history": "KEEP_LAST", "depth": 10},
            f"/{prefix}/image": {"reliability": "BEST_EFFORT", "durability": "VOLATILE",
                                 "history": "KEEP_LAST", "depth": 5},
            "/clock": {"reliability": "BEST_EFFORT", "durability": "VOLATILE",
                       "history": "KEEP_LAST", "depth": 1},
        }

        def tick() -> float:  # /clock at 1234.5 s, from Cyclone DDS
            clock.write(Clock_(m.Time_(1234, 500_000_000)))
            return float(robot.get("clock"))

        poll(tick, lambda t: t == 1234.5, 20, "the node's clock on /clock")
        poll(lambda: robot.call("cmd_vel_subscribers"), lambda n: n == 1, 20, "the reader")
        poll(lambda: len(stamped.get_matched_publications()), lambda n: n == 1, 20,
             "the client's writer, at the reader")
        robot.call("command", 0.2, 0.1)
        got = poll(lambda: [s for s in stamped.take(10) if s.sample_info.valid_data], bool, 10,
                    "a TwistStamped")
        sample = got[-1]
        assert (sample.header.stamp.sec, sample.header.stamp.nanosec) == (1234, 500_000_000)
        assert (sample.twist.linear.x, sample.twist.angular.z) == (0.2, 0.1)
        assert sample.header.frame_id == "base_link"
    finally:
        robot.call("close")
        base.close()


# ---- livevln run against the rclpy robot --------------------------------------------------------


class RclpyRobot:
    """``tests/rclpy_robot.py`` in the ROS 2 venv, once it printed its ready line."""

    def __init__(self, tmp: Path, domain: int, prefix: str, stamped: bool) -> None:
        self.report_path = tmp / f"{prefix}-robot.json"
        args = [str(ROS2_PYTHON), str(ROOT / "tests" / "rclpy_robot.py"), "--domain-id",
                str(domain), "--node-name", f"robot_{prefix}", "--cmd-vel-topic",
                f"{prefix}/cmd_vel", "--odom-topic", f"{prefix}/odom", "--image-topic",
                f"{prefix}/image", "--time-scale", str(SCALE), "--odom-hz", "20",
                "--image-hz", "5", "--cmd-timeout", "0.5", "--report", str(self.report_path),
                *(["--stamped"] if stamped else [])]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=ros_env(tmp))
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._out = stream_lines(self.proc.stdout)
        self._err = stream_lines(self.proc.stderr)
        try:
            line = self._out.get(timeout=60)
        except queue.Empty:
            line = ""
        if not line.startswith("ready"):
            self.kill()
            raise AssertionError(f"the rclpy robot did not get ready ({line!r}): "
                                 f"{self.stderr()}")
        self.ready_line = line.strip()

    def stderr(self) -> str:
        lines = []
        while not self._err.empty():
            lines.append(self._err.get())
        return "".join(lines)

    def report(self) -> dict[str, Any]:
        """The robot's latest report file (written every half second)."""
        try:
            doc: dict[str, Any] = json.loads(self.report_path.read_text())
        except (OSError, ValueError):
            return {}
        return doc

    def stop(self) -> dict[str, Any]:
        """SIGTERM; its final report (exit 0 required)."""
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=20) == 0, self.stderr()
        while True:
            line = self._out.get(timeout=10)
            assert line, "the robot printed no report"
            if line.startswith("report: "):
                doc: dict[str, Any] = json.loads(line[len("report: "):])
                return doc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=20)


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    yield from null_server(SCALE)


def _client(backend: str) -> tuple[Path, list[str]]:
    """The client's interpreter and backend option: rclpy from the ROS 2 venv (its default
    there, so no option); dds from the [robot]-only venv when it is built, else the ROS 2
    venv's."""
    if backend == "rclpy":
        return ROS2_PYTHON, []
    if (ROBOT_VENV / "bin" / "python").exists():
        return ROBOT_VENV / "bin" / "python", ["--ros2-backend", "dds"]
    return ROS2_PYTHON, ["--ros2-backend", "dds"]


def _run_args(server: str, domain: int, prefix: str, backend: str, stamped: bool, steps: int,
              out: Path) -> tuple[list[str], Path]:
    python, option = _client(backend)
    return [str(python), "-m", "livevln.cli.main", "run", "--server", server, "--robot", "ros2",
            *option, "--ros2-domain", str(domain), "--ros2-cmd-vel", f"{prefix}/cmd_vel",
            "--ros2-odom", f"{prefix}/odom", "--ros2-image", f"{prefix}/image",
            *(["--ros2-stamped"] if stamped else []), "--motion", "continuous",
            "--time-scale", str(SCALE), "--step-limit", str(steps), "--instruction",
            "go down the corridor and stop", "--quiet", "--out", str(out)], python


def _mine(report: dict[str, Any], topic: str, kind: str, node: str) -> dict[str, Any]:
    found = [e for e in report["endpoints"]
             if e["topic"] == topic and e["kind"] == kind and e["node"] == node]
    assert len(found) == 1, (topic, kind, node, report["endpoints"])
    return found[0]


@needs_ros2
@pytest.mark.parametrize("stamped", [False, True], ids=["Twist", "TwistStamped"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_run_drives_the_rclpy_robot(server: str, tmp_path: Path, backend: str,
                                    stamped: bool) -> None:
    domain, prefix = _place()
    robot = RclpyRobot(tmp_path, domain, prefix, stamped)
    try:
        args, python = _run_args(server, domain, prefix, backend, stamped, STEPS,
                                 tmp_path / "run")
        started = time.monotonic()
        done = subprocess.run(args, capture_output=True, text=True, timeout=100,
                              env=ros_env(tmp_path))
        wall = time.monotonic() - started
        time.sleep(1.0)  # one more graph look: two GRAPH_PERIOD_S
    finally:
        report = robot.stop()
    assert done.returncode == 0, done.stderr[-3000:]
    episode = json.loads((tmp_path / "run" / "navida-g1.json").read_text())[
        "runtimes"]["livevln"]["episodes"][0]
    assert episode["outcome"] == "step_limit" and episode["robot_faults"] == []
    client_path = episode["metrics"]["path_length"]
    # Six 0.25 m units, as the client's odometry and the robot's own integration saw them.
    assert report["commands"] > 20 and report["refused"] == 0
    assert report["path_length"] == pytest.approx(STEPS * 0.25, abs=0.1)
    assert client_path == pytest.approx(report["path_length"], abs=0.1)
    assert report["velocity"] == [0.0, 0.0] and report["images_published"] > 0
    if stamped:  # stamped with the client's clock: the same clock as the robot's, here
        lag = report["stamp_lag_s"]
        assert lag["n"] == report["commands"] and abs(lag["median"]) < 1.0
    # What ROS 2's graph API (`ros2 topic info -v`, `ros2 node list`) shows of the client.
    kind = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
    node = "livevln" if backend == "rclpy" else "_CREATED_BY_BARE_DDS_APP_"
    if backend == "rclpy":
        assert "/livevln" in report["nodes"]
    else:
        assert not any(n.endswith("/livevln") for n in report["nodes"])
    seen = {
        "cmd_vel": _mine(report, f"/{prefix}/cmd_vel", "publisher", node),
        "odom": _mine(report, f"/{prefix}/odom", "subscription", node),
        "image": _mine(report, f"/{prefix}/image", "subscription", node),
    }
    # DDS discovery carries reliability and durability, not history: the graph says UNKNOWN
    # (depth 0) for every endpoint, the robot's own included.
    want = {"cmd_vel": (kind, "RELIABLE"), "odom": ("nav_msgs/msg/Odometry", "BEST_EFFORT"),
            "image": ("sensor_msgs/msg/CompressedImage", "BEST_EFFORT")}
    for key, (type_name, reliability) in want.items():
        e = seen[key]
        assert (e["type"], e["reliability"], e["durability"], e["history"], e["depth"]) == (
            type_name, reliability, "VOLATILE", "UNKNOWN", 0), e
        # Jazzy's type hash travels in USER_DATA, which only an rmw writes.
        assert e["type_hash"].startswith("RIHS01_") == (backend == "rclpy"), e
    lag = report["stamp_lag_s"]
    print(f"\n{backend} {kind.rsplit('/', 1)[1]} (client {Path(python).parent.parent.name}): "
          f"exit {done.returncode} in {wall:.1f} s; robot got {report['commands']} commands, "
          f"path {report['path_length']:.3f} m (client's odometry {client_path:.3f} m)"
          + (f"; stamp lag median {lag['median'] * 1000:.1f} ms, max {lag['max'] * 1000:.1f} ms"
             if stamped else "") + f"; graph: {json.dumps(seen)}; nodes {report['nodes']}")


@needs_ros2
@pytest.mark.parametrize("backend", BACKENDS)
def test_the_client_exits_1_when_the_robot_is_killed(server: str, tmp_path: Path,
                                                      backend: str) -> None:
    domain, prefix = _place()
    robot = RclpyRobot(tmp_path, domain, prefix, stamped=False)
    args, _ = _run_args(server, domain, prefix, backend, False, 400, tmp_path / "run")
    client = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ros_env(tmp_path))
    try:
        moving = poll(robot.report, lambda r: r.get("commands", 0) > 20
                       and r["velocity"][0] > 0, 60, "the robot to move")
        robot.kill()  # SIGKILL, mid-episode
        killed = time.monotonic()
        _, err = client.communicate(timeout=60)
        exited = time.monotonic() - killed
    finally:
        robot.kill()
        if client.poll() is None:
            client.kill()
            client.wait()
    assert client.returncode == 1, err[-3000:]
    assert re.search(rf"livevln run: episode 1 \('go down the corridor and stop'\) ended in "
                     rf"error: .*ros2: odometry on {'/' if backend == 'rclpy' else 'rt/'}"
                     rf"{prefix}/odom is stale", err), err[-3000:]
    assert exited < 30, exited  # a guard against a hang, not a timing claim
    doc = json.loads((tmp_path / "run" / "navida-g1.json").read_text())
    assert doc["runtimes"]["livevln"]["episodes"][0]["outcome"] == "error"
    print(f"\n{backend}: rclpy robot SIGKILLed after {moving['commands']} commands, "
          f"{moving['path_length']:.2f} m -> client exit {client.returncode} after "
          f"{exited:.2f} s: {err.strip().splitlines()[-2] if err.strip() else ''}")


# `livevln ...` with Python's Ctrl-C handler, which a child started from a background job
# would not get (SIGINT ignored there, and Python then keeps it ignored).
CTRL_C_CLIENT = textwrap.dedent("""
    import runpy, signal, sys
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv[0] = "livevln"
    runpy.run_module("livevln.cli.main", run_name="__main__")
""")


@needs_ros2
def test_ctrl_c_halts_the_robot_and_exits_130(server: str, tmp_path: Path) -> None:
    """rclpy's own signal handlers are left out: SIGINT is livevln run's, which halts the base
    (a zero Twist, not the robot's watchdog) and exits 130."""
    domain, prefix = _place()
    robot = RclpyRobot(tmp_path, domain, prefix, stamped=False)
    args, _ = _run_args(server, domain, prefix, "rclpy", False, 400, tmp_path / "run")
    assert args[1:3] == ["-m", "livevln.cli.main"]
    args[1:3] = ["-c", CTRL_C_CLIENT]
    client = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=ros_env(tmp_path))
    try:
        poll(robot.report, lambda r: r.get("commands", 0) > 20 and r["velocity"][0] > 0, 60,
              "the robot to move")
        client.send_signal(signal.SIGINT)
        interrupted = time.monotonic()
        _, err = client.communicate(timeout=60)
        exited = time.monotonic() - interrupted
        rest = poll(robot.report, lambda r: r["velocity"] == [0.0, 0.0], 10, "rest")
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
        report = robot.stop()
    assert client.returncode == 130 and "livevln: interrupted" in err, err[-3000:]
    assert report["watchdog_stops"] == 0  # the client's zero Twist stopped it
    print(f"\nrclpy: SIGINT -> exit {client.returncode} after {exited:.2f} s; the robot at rest "
          f"after {rest['commands']} commands, {rest['path_length']:.2f} m, by the client's stop")
