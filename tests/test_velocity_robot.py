"""The velocity port, the command watchdog and the simulated velocity robot on the real world."""

from __future__ import annotations

import math
import time

import pytest

from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.adapters.robots.watchdog import CommandWatchdog
from livevln.core.errors import ConfigError
from livevln.ports.velocity import VelocityLimits, VelocityRobot
from livevln.world.sim import Pose, World

LIMITS = VelocityLimits()
HZ = 100.0
PERIOD = 1 / HZ
EPS = 1e-9


def _clearance(world: World, x: float, y: float, yaw: float, limit: float = 6.0) -> float:
    """How far the agent can go straight from (x, y) along ``yaw`` (5 cm resolution)."""
    d = 0.0
    while d < limit and world.grid.is_free(x + d * math.cos(yaw), y + d * math.sin(yaw)):
        d += 0.05
    return d


def _open_start(world: World) -> Pose:
    """A free pose in the first room, facing its longest free straight run."""
    cx, cy = world.scene.rooms[0].centre
    spots = [(cx + dx, cy + dy) for dx in (0.0, 0.3, -0.3, 0.6, -0.6) for dy in (0.0, 0.3, -0.3)]
    x, y = next(p for p in spots if world.grid.is_free(*p))
    yaw = max((k * math.pi / 4 for k in range(8)), key=lambda a: _clearance(world, x, y, a))
    return Pose(x, y, yaw)


def _robot(world: World, render: bool = False) -> SimVelocityRobot:
    return SimVelocityRobot(world, _open_start(world), physics_hz=HZ, render=render)


def _first_rest_after(robot: SimVelocityRobot, after: float) -> float:
    return next(t for t, v, w in robot.speeds if t > after and v == 0.0 and w == 0.0)


# ---- the port and its configuration ----------------------------------------------------------


def test_sim_robot_implements_the_port(world: World) -> None:
    robot = _robot(world)
    assert isinstance(robot, VelocityRobot)
    assert robot.cmd_timeout_s == 0.5
    odo = robot.odometry()
    assert (odo.t, odo.v, odo.omega) == (0.0, 0.0, 0.0)
    assert (odo.x, odo.y, odo.yaw) == (robot.start.x, robot.start.y, robot.start.yaw)
    frame = robot.sense()
    assert frame == {"pose": world.pose, "bumped": False}


def test_limits_refuse_non_finite_and_non_positive_values() -> None:
    with pytest.raises(ConfigError, match=r"velocity\.max_v"):
        VelocityLimits(max_v=float("nan"))
    with pytest.raises(ConfigError, match=r"velocity\.max_accel"):
        VelocityLimits(max_accel=0.0)
    with pytest.raises(ConfigError, match=r"velocity\.max_alpha"):
        VelocityLimits(max_alpha=-1.0)
    with pytest.raises(ConfigError, match=r"velocity\.max_omega"):
        VelocityLimits(max_omega=float("inf"))


# ---- the watchdog ----------------------------------------------------------------------------


def test_watchdog_is_expired_before_the_first_feed() -> None:
    dog = CommandWatchdog()
    assert dog.timeout_s == 0.5 and dog.last is None
    assert dog.expired(0.0) and dog.expired(1e6)


def test_watchdog_expires_strictly_after_the_timeout() -> None:
    dog = CommandWatchdog(0.5)
    dog.feed(1.0)
    assert dog.last == 1.0
    assert not dog.expired(1.0)
    assert not dog.expired(1.25)
    assert not dog.expired(1.5)  # exactly the timeout is still in time
    assert dog.expired(1.5 + 1e-9)
    dog.feed(2.0)
    assert not dog.expired(2.5) and dog.expired(2.75)


def test_watchdog_refuses_a_bad_timeout() -> None:
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=r"watchdog\.timeout_s"):
            CommandWatchdog(bad)


# ---- kinematics ------------------------------------------------------------------------------


def test_speed_ramps_at_max_accel_up_to_max_v(world: World) -> None:
    robot = _robot(world)
    robot.command(0.5, 0.0)
    for k in range(1, 31):
        robot.advance(PERIOD)
        odo = robot.odometry()
        assert odo.t == pytest.approx(k * PERIOD)
        assert odo.v == pytest.approx(min(k * LIMITS.max_accel / HZ, LIMITS.max_v), abs=EPS)
        assert odo.omega == 0.0
    assert robot.odometry().v == LIMITS.max_v  # lands exactly on the target


def test_yaw_rate_ramps_at_max_alpha_up_to_max_omega(world: World) -> None:
    robot = _robot(world)
    robot.command(0.0, 1.2)
    yaw0 = robot.odometry().yaw
    for k in range(1, 46):
        robot.advance(PERIOD)
        expected = min(k * LIMITS.max_alpha / HZ, LIMITS.max_omega)
        assert robot.odometry().omega == pytest.approx(expected, abs=EPS)
    assert robot.odometry().omega == LIMITS.max_omega
    turned = math.remainder(robot.odometry().yaw - yaw0, 2 * math.pi)
    assert turned == pytest.approx(sum(w for _, _, w in robot.speeds) * PERIOD)
    assert robot.odometry().v == 0.0


def test_commands_beyond_the_limits_are_clipped(world: World) -> None:
    robot = _robot(world)
    robot.command(5.0, -9.0)
    assert robot.commanded == (LIMITS.max_v, -LIMITS.max_omega)
    robot.advance(0.45)
    odo = robot.odometry()
    assert (odo.v, odo.omega) == (LIMITS.max_v, -LIMITS.max_omega)
    assert max(abs(v) for _, v, _ in robot.speeds) <= LIMITS.max_v
    robot.command(-3.0, 4.0)
    assert robot.commanded == (-LIMITS.max_v, LIMITS.max_omega)


def test_a_nan_command_raises_and_the_robot_comes_to_rest(world: World) -> None:
    robot = _robot(world)
    robot.command(0.5, 0.4)
    robot.advance(0.3)
    assert robot.odometry().v == LIMITS.max_v
    with pytest.raises(ValueError, match="finite"):
        robot.command(float("nan"), 0.0)
    assert robot.commanded == (0.0, 0.0)
    robot.advance(LIMITS.max_v / LIMITS.max_accel + PERIOD)
    odo = robot.odometry()
    assert (odo.v, odo.omega) == (0.0, 0.0)
    with pytest.raises(ValueError):
        robot.command(0.1, float("inf"))


def test_stop_decelerates_at_the_limit(world: World) -> None:
    robot = _robot(world)
    robot.command(0.5, 0.0)
    robot.advance(0.3)
    robot.stop()
    robot.advance(PERIOD)
    assert robot.odometry().v == pytest.approx(LIMITS.max_v - LIMITS.max_accel * PERIOD)
    robot.advance(0.2)
    assert robot.odometry().v == 0.0
    x, y = robot.trajectory[-1]
    assert (x, y) == (world.pose.x, world.pose.y)  # the rest point is on the trajectory


def test_virtual_time_carries_partial_steps(world: World) -> None:
    robot = _robot(world)
    robot.advance(0.004)
    assert robot.odometry().t == 0.0 and robot.speeds == []
    robot.advance(0.006)
    assert robot.odometry().t == pytest.approx(PERIOD)
    with pytest.raises(ValueError):
        robot.advance(float("nan"))


# ---- the watchdog on the robot ---------------------------------------------------------------


def test_watchdog_in_virtual_time_brings_the_robot_to_rest(world: World) -> None:
    robot = _robot(world)
    robot.command(0.5, 0.0)  # the last command, at t = 0
    robot.advance(0.2)
    assert robot.odometry().v == LIMITS.max_v
    robot.advance(robot.cmd_timeout_s - 0.2)
    assert robot.commanded == (0.5, 0.0)  # exactly cmd_timeout_s old: still in force
    assert robot.odometry().v == LIMITS.max_v
    robot.advance(PERIOD)
    assert robot.commanded == (0.0, 0.0)
    # An emergency stop: the first step past the timeout brakes at estop_accel, not max_accel.
    assert robot.odometry().v == pytest.approx(LIMITS.max_v - LIMITS.estop_accel * PERIOD)
    robot.advance(1.0)
    rest = _first_rest_after(robot, 0.0)
    assert rest <= robot.cmd_timeout_s + LIMITS.max_v / LIMITS.estop_accel + PERIOD + EPS
    assert rest > robot.cmd_timeout_s
    assert robot.rest_since == pytest.approx(rest)
    assert robot.odometry().v == 0.0


def test_the_emergency_deceleration_is_at_least_the_driving_one() -> None:
    with pytest.raises(ConfigError, match=r"velocity\.estop_accel must be >= "
                                          r"velocity\.max_accel"):
        VelocityLimits(max_accel=3.0, estop_accel=2.0)
    with pytest.raises(ConfigError, match=r"velocity\.estop_alpha"):
        VelocityLimits(max_alpha=30.0)


def test_a_robot_fed_every_100ms_keeps_moving(world: World) -> None:
    robot = _robot(world)
    for _ in range(20):
        robot.command(0.5, 0.0)
        robot.advance(0.1)
    assert all(v == LIMITS.max_v for t, v, _ in robot.speeds if t >= 0.2)
    assert robot.commanded == (0.5, 0.0)


def test_watchdog_in_real_time_brings_the_robot_to_rest(world: World) -> None:
    scale = 0.2  # robot seconds run 5x faster than wall seconds
    robot = _robot(world)
    robot.start_realtime(time_scale=scale)
    try:
        for _ in range(15):  # 10 Hz of robot time for 1.5 robot-seconds
            robot.command(0.5, 0.0)
            time.sleep(0.1 * scale)
        robot.command(0.5, 0.0)
        last = robot.odometry()  # its t is at most the command's stamp
        assert last.v > 0.0
        deadline = time.monotonic() + 2.0
        odo = robot.odometry()
        while (odo.v, odo.omega) != (0.0, 0.0) and time.monotonic() < deadline:
            time.sleep(0.001)
            odo = robot.odometry()
    finally:
        robot.close()
    assert (odo.v, odo.omega) == (0.0, 0.0)
    waited = odo.t - last.t
    tolerance = 1.0  # robot-seconds (0.2 s of wall time) for a loaded 2-core machine
    assert robot.cmd_timeout_s <= waited
    assert waited <= robot.cmd_timeout_s + LIMITS.max_v / LIMITS.estop_accel + tolerance
    # Once closed, virtual time goes on from where the thread left it.
    t = robot.odometry().t
    robot.advance(0.1)
    assert robot.odometry().t == pytest.approx(t + 0.1)


# ---- the world -------------------------------------------------------------------------------


def test_driving_into_a_wall_slides_and_counts_collisions(world: World) -> None:
    start = _open_start(world)
    # Aim obliquely at the nearest obstacle so that the agent hits it and slides.
    yaw = min((start.yaw + 0.4 + k * math.pi / 2 for k in range(4)),
              key=lambda a: _clearance(world, start.x, start.y, a))
    robot = SimVelocityRobot(world, Pose(start.x, start.y, yaw), physics_hz=HZ)
    distance = _clearance(world, start.x, start.y, yaw)
    assert distance < 6.0
    for _ in range(math.ceil((distance + 1.0) / 0.05)):  # 0.1 s at 0.5 m/s, fed every time
        robot.command(0.5, 0.0)
        robot.advance(0.1)
        assert world.grid.is_free(world.pose.x, world.pose.y)
    # One collision per contact: sliding along the wall is one (counting per 10 ms physics
    # step would give about a hundred here).
    assert 1 <= world.collisions <= 3, world.collisions
    assert robot.sense()["bumped"]
    assert len(robot.trajectory) > 5
    assert all(world.grid.is_free(x, y) for x, y in robot.trajectory)
    gaps = [math.dist(a, b) for a, b in zip(robot.trajectory, robot.trajectory[1:], strict=False)]
    assert max(gaps) < 0.05 + LIMITS.max_v * PERIOD + EPS  # one point per 5 cm, no more apart
    assert sum(gaps) > distance + 0.2  # it slid along the obstacle instead of stopping dead


def test_reset_puts_the_robot_back_at_rest(world: World) -> None:
    robot = _robot(world, render=True)
    robot.command(0.5, 0.5)
    robot.advance(0.5)
    robot.reset()
    odo = robot.odometry()
    assert (odo.x, odo.y, odo.yaw, odo.v, odo.omega) == (
        robot.start.x, robot.start.y, robot.start.yaw, 0.0, 0.0)
    assert odo.t == pytest.approx(0.5)  # the robot's clock does not rewind
    assert robot.trajectory == [(robot.start.x, robot.start.y)] and robot.speeds == []
    assert robot.commanded == (0.0, 0.0) and world.collisions == 0
    robot.advance(0.2)
    assert robot.odometry().v == 0.0  # no command in force after a reset
    frame = robot.sense()
    assert frame["rgb"].shape == (48, 64, 3) and frame["depth"].shape == (48, 64)
