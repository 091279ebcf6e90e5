"""The examples run as documented: the core driven by hand, the two robot ports, and the motion
API server checked with the real HttpRobot over loopback HTTP (faults and deadlines included)."""

from __future__ import annotations

import ast
import contextlib
import importlib.util
import math
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig, RobotError
from livevln.core.units import FORWARD, LEFT, RIGHT, ActionUnit, Kind

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SERVER = EXAMPLES / "motion_api_server.py"
METRICS = re.compile(r"T_episode ([\d.]+) s = T_execution ([\d.]+) s \+ T_wait ([\d.]+) s")


def run_example(name: str, timeout: float = 30.0) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr
    return done.stdout


def load_example(name: str) -> Any:
    """The example as a module (its ``__main__`` block does not run)."""
    spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), EXAMPLES / name)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sums(out: str) -> list[tuple[float, float, float]]:
    """Every printed metrics line, checked: T_episode = T_execution + T_wait (to 0.01)."""
    found = []
    for match in METRICS.finditer(out):
        t_episode, t_execution, t_wait = (float(x) for x in match.groups())
        assert t_episode == pytest.approx(t_execution + t_wait, abs=0.011)
        found.append((t_episode, t_execution, t_wait))
    return found


# ---- drive_the_core.py ------------------------------------------------------------------------


def test_drive_the_core_traces_an_episode_and_its_metrics() -> None:
    out = run_example("drive_the_core.py")
    trace = out.splitlines()
    assert trace[0].split() == ["0.00", "Sense", "round", "0,", "continue", "after", "[-]"]
    assert any("End      stopped: navigator reached STOP" in line for line in trace)
    # The late round 3 (3.0 s behind a 1 s guard): at the guard's end its request is already
    # as old as the longest plausible latency (0.8 s + delta 0.2 s), so no backup covers the
    # overrun: a halt until its reply. Round 8, still due, is covered by a backup.
    sense = next(i for i, line in enumerate(trace) if "Sense    round 3" in line)
    assert "Halt" in trace[sense + 1] and "reply    round 3" in trace[sense + 2]
    backup = next(i for i, line in enumerate(trace) if "(backup, round 7)" in line)
    assert "reply    round 8" in trace[backup + 1]
    executed = next(line for line in trace if line.startswith("executed:")).split()[1:]
    assert [s.rstrip("*") for s in executed] == [*"FFFFLLFFFFFRFFFF", "STOP"]
    lines = [line for line in trace if line.startswith("metrics ")]
    assert [line.split()[1].rstrip(":") for line in lines] == ["livevln", "blocking"]
    (live_ep, live_exec, live_wait), (blk_ep, blk_exec, blk_wait) = sums(out)
    assert live_exec == blk_exec == 16.0  # the same 16 one-second steps
    assert live_wait < blk_wait and live_ep < blk_ep


# ---- robot_port.py ----------------------------------------------------------------------------


def test_robot_port_runs_both_ports_under_the_realtime_driver() -> None:
    out = run_example("robot_port.py")
    units, velocity = (line for line in out.splitlines() if " port (" in line)
    assert units.startswith("Robot port (UnitRobot): stopped, 15 units, pose x=1.00 y=1.00 "
                            "yaw=90 deg")
    pose = dict(re.findall(r"(x|y|yaw)=(-?[\d.]+)", velocity))
    assert "stopped, 15 units" in velocity
    assert float(pose["x"]) == pytest.approx(1.0, abs=0.05)
    assert float(pose["y"]) == pytest.approx(1.0, abs=0.05)
    assert float(pose["yaw"]) == pytest.approx(90.0, abs=3.0)
    assert len(sums(out)) == 2


def test_unit_robot_keeps_the_threading_contract() -> None:
    example = load_example("robot_port.py")
    example.TIME_SCALE = 1.0  # a 1.5 s unit: room for a sense and a halt mid-way
    robot = example.UnitRobot()
    robot.reset()
    robot.halt()  # a halt while nothing runs cancels nothing that comes later
    worker = threading.Thread(target=robot.execute, args=(ActionUnit(Kind.FORWARD, 3),))
    started = time.monotonic()
    worker.start()
    time.sleep(0.2)
    x_mid = robot.sense()["pose"][0]  # from another thread, while execute runs
    robot.halt()
    worker.join(timeout=5)
    assert not worker.is_alive() and time.monotonic() - started < 1.0
    x, y, yaw = robot.sense()["pose"]
    assert 0.0 < x_mid <= x < 0.75 and y == 0.0 and yaw == 0.0
    example.TIME_SCALE = 0.01
    robot.execute(LEFT)  # runs to its end after the earlier halt
    assert robot.sense()["pose"][2] == pytest.approx(math.radians(15))


def test_unicycle_base_rests_when_commands_stop() -> None:
    example = load_example("robot_port.py")
    example.TIME_SCALE = 0.5  # robot seconds of the base's clock: 0.75 s of wall below
    from livevln.ports.velocity import VelocityLimits, VelocityRobot

    base = example.UnicycleBase(VelocityLimits(max_v=0.5), cmd_timeout_s=0.5)
    try:
        conforms = isinstance(base, VelocityRobot)  # the runtime-checkable port
        assert conforms
        base.command(9.0, 0.0)  # clipped to max_v
        deadline = time.monotonic() + 5
        while base.odometry().t < 1.5 and time.monotonic() < deadline:  # robot seconds
            time.sleep(0.01)
        odo = base.odometry()
        # About 0.21 m: 0.5 s at up to 0.5 m/s until the watchdog, then an emergency stop
        # (0.75 m if it never fired).
        assert odo.v == 0.0 and 0.1 < odo.x < 0.4
        with pytest.raises(ValueError, match="finite"):
            base.command(math.nan, 0.0)
    finally:
        base.close()


# ---- motion_api_server.py ---------------------------------------------------------------------


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline() if proc.stdout
                                                         else ""), daemon=True)
    reader.start()
    reader.join(timeout)
    assert line, "the server printed nothing"
    return line[0].strip()


@contextlib.contextmanager
def motion_api(*args: str, stop: signal.Signals = signal.SIGTERM) -> Iterator[str]:
    """The example server on a free port (``--time-scale 0.2`` unless given); yields its URL
    and checks that ``stop`` ends it with exit status 0."""
    scale = [] if "--time-scale" in args else ["--time-scale", "0.2"]
    proc = subprocess.Popen([sys.executable, str(SERVER), "--port", "0", *scale, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = _readline(proc, timeout=15)
        assert re.fullmatch(r"listening on http://127\.0\.0\.1:\d+", line), line
        yield line.removeprefix("listening on ")
        proc.send_signal(stop)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def robot(url: str, timeout_s: float = 5.0) -> HttpRobot:
    return HttpRobot(HttpRobotConfig(url, frame_timeout_s=timeout_s, motion_timeout_s=timeout_s))


def test_server_moves_turns_and_senses() -> None:
    pytest.importorskip("PIL")
    with motion_api() as url:
        r = robot(url)
        r.reset()
        started = time.monotonic()
        r.execute(ActionUnit(Kind.FORWARD, 2))  # 0.5 m at 0.5 m/s: 1 robot s, 0.2 s of wall
        assert time.monotonic() - started >= 0.18
        x, y, yaw = r.sense()["pose"]
        assert (x, y, yaw) == pytest.approx((0.5, 0.0, 0.0), abs=1e-9)
        r.execute(ActionUnit(Kind.TURN_LEFT, 3))
        r.execute(RIGHT)
        r.execute(FORWARD)
        frame = r.sense()
        x, y, yaw = frame["pose"]
        assert yaw == pytest.approx(math.radians(30), abs=1e-9)
        assert (x, y) == pytest.approx((0.5 + 0.25 * math.cos(yaw), 0.25 * math.sin(yaw)))
        rgb = frame["rgb"]
        assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
        assert rgb[:, :8].mean() < rgb[:, -8:].mean()  # the gradient: brighter to the right
        assert len(r.trajectory) == 5


def test_stop_interrupts_a_motion_and_a_second_motion_is_refused() -> None:
    pytest.importorskip("PIL")
    with motion_api("--speed", "0.1", stop=signal.SIGINT) as url:
        r = robot(url)
        worker = threading.Thread(target=r.execute, args=(ActionUnit(Kind.FORWARD, 3),))
        started = time.monotonic()
        worker.start()  # 0.75 m at 0.1 m/s: 7.5 robot s, 1.5 s of wall
        time.sleep(0.2)
        with pytest.raises(RobotError, match="POST /forward: HTTP 409"):
            r.execute(FORWARD)
        r.halt()
        worker.join(timeout=5)
        assert not worker.is_alive() and time.monotonic() - started < 1.0
        x = r.sense()["pose"][0]
        assert 0.0 < x < 0.75


def test_injected_faults_name_the_endpoint() -> None:
    pytest.importorskip("PIL")
    with motion_api("--fail", "forward:2", "--hang", "frame:1") as url:
        r = robot(url, timeout_s=0.3)
        started = time.monotonic()
        with pytest.raises(RobotError, match="GET /frame"):
            r.sense()  # the first frame never comes: the client's deadline ends the call
        assert 0.25 < time.monotonic() - started < 3.0
        assert r.sense()["rgb"].shape == (48, 64, 3)  # only the first call hangs
        r.execute(FORWARD)
        for _ in range(2):  # the second and every later call fails
            with pytest.raises(RobotError, match="POST /forward: HTTP 500"):
                r.execute(FORWARD)
        r.execute(LEFT)  # the other endpoints still work


def test_a_bad_jpeg_is_a_robot_error() -> None:
    pytest.importorskip("PIL")
    with motion_api("--bad-jpeg") as url, pytest.raises(RobotError, match="GET /frame"):
        robot(url).sense()


def test_server_refuses_bad_options_and_imports_nothing_of_livevln() -> None:
    done = subprocess.run([sys.executable, str(SERVER), "--fail", "wheels:1"],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "ENDPOINT:N" in done.stderr
    tree = ast.parse(SERVER.read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    assert imported - set(sys.stdlib_module_names) == {"PIL"}
