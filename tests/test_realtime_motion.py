"""Continuous motion in real time: a velocity base that tracks the virtual-time reference, on the
real world, takes the virtual run's decisions and time, never stops between committed units and
never runs past the guard."""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

import pytest
from helpers import StepsRoute

from livevln.adapters.navigators.delayed import DelayedNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import Profile, parse_profile
from livevln.core import Runtime, make_config
from livevln.core.config import PrefixMode
from livevln.core.errors import ConfigError, RobotError
from livevln.core.events import Outcome
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord
from livevln.core.units import STOP, ActionUnit, Kind
from livevln.deploy.motion import runtime_settings
from livevln.drivers.realtime import RealtimeDriver
from livevln.drivers.virtual import VirtualDriver
from livevln.motion.chain import ChainMotion, MotionMode
from livevln.motion.trace import motion_metrics
from livevln.ports.navigator import Navigator, NavReply, NavRequest
from livevln.ports.robot import CommitAware
from livevln.ports.velocity import Odometry
from livevln.world.sim import Pose, World

SCALE = 0.2  # robot seconds run 5x faster than wall seconds
CONTINUOUS = MotionMode.CONTINUOUS
F, L, R = ActionUnit(Kind.FORWARD), ActionUnit(Kind.TURN_LEFT), ActionUnit(Kind.TURN_RIGHT)
# Forward runs with turns between them, about 2 m along the start heading.
ROUTE = (F, F, F, L, L, F, F, R, R, R, R, F, F, L, L, F, STOP)


def _profile() -> Profile:
    """Constant times. Cruising costs 0.5 s per forward unit and 0.436 s per turn; the guard
    budget (0.38 s of latency + 0.2 s delta + 0.573 s of braking = 1.15 s) sits 0.15 s away
    from every sum of two or three such units, so thread wake-up delays on a busy machine
    cannot tip a guard-sizing decision (the runtime's duration estimates are frozen)."""
    return parse_profile({
        "name": "steady-motion", "navigator": "streamvln",
        "sense": {"distribution": "constant", "median_s": 0.05},
        "inference": {"distribution": "constant", "median_s": 0.33},
        "motion": {"controller": "goal_pose", "control_hz": 10.0, "dispatch_s": 0.06,
                   "settle_s": 0.08, "forward": {"max_velocity": 0.5, "max_acceleration": 1.0},
                   "turn": {"max_velocity": 0.6, "max_acceleration": 1.047}},
    })


def _runtime(profile: Profile) -> Runtime:
    settings = runtime_settings(profile, CONTINUOUS)
    durations = dataclasses.replace(settings.pop("durations"), alpha=0.0)
    return Runtime(make_config("livevln", "streamvln", durations, **settings))


class GoesSilent:
    """Answers the first request like ``inner``; every later one blocks until its deadline and
    comes back unreadable (a server that stopped answering)."""

    def __init__(self, inner: Navigator, deadline_s: float) -> None:
        self.inner = inner
        self.deadline_s = deadline_s

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, request: NavRequest) -> NavReply:
        if request.round == 0:
            return self.inner.infer(request)
        time.sleep(self.deadline_s)
        return NavReply(request.round, (), readable=False, text="deadline passed")


# ---- the world ---------------------------------------------------------------------------------


def _route_is_free(world: World, start: Pose, route: tuple[ActionUnit, ...]) -> bool:
    """Every point of the route's nominal path (5 cm apart) is free, with 0.5 m to spare."""
    pose = start
    for unit in (*route, F, F):
        if unit.kind is Kind.FORWARD:
            for _ in range(5):
                pose = pose.forward(0.05)
                if not world.grid.is_free(pose.x, pose.y):
                    return False
        elif not unit.is_stop:
            sign = 1.0 if unit.kind is Kind.TURN_LEFT else -1.0
            pose = pose.turned(sign * math.radians(15.0))
    return True


def _start(world: World, route: tuple[ActionUnit, ...]) -> Pose:
    for room in world.scene.rooms:
        cx, cy = room.centre
        for dx in (0.0, -0.5, 0.5, -1.0, 1.0):
            for dy in (0.0, -0.5, 0.5, -1.0, 1.0):
                for k in range(8):
                    pose = Pose(cx + dx, cy + dy, k * math.pi / 4)
                    if world.grid.is_free(pose.x, pose.y) and _route_is_free(world, pose, route):
                        return pose
    raise AssertionError("no start pose with room for the route")


@dataclass
class RealRun:
    record: EpisodeRecord
    base: SimVelocityRobot
    t_end: float  # robot time when the driver returned


def _real_run(world: World, profile: Profile, route: tuple[ActionUnit, ...],
              navigator: Navigator) -> RealRun:
    model = profile.require_motion()
    base = SimVelocityRobot(world, _start(world, route), velocity_limits(model),
                            cmd_timeout_s=0.5)
    timing = profile.for_episode(0, 0)
    robot = VelocityUnitRobot(base, model, CONTINUOUS, time_scale=SCALE, capture_s=timing.sense_s)
    base.start_realtime(SCALE)
    try:
        record = RealtimeDriver(_runtime(profile), navigator, robot, time_scale=SCALE).run()
        t_end = base.odometry().t
        time.sleep(0.1)  # let a halted base come to rest
    finally:
        robot.close()
        base.close()
    return RealRun(record, base, t_end)


@pytest.fixture(scope="module")
def runs(world: World) -> tuple[RealRun, EpisodeRecord]:
    """The route in real time on the world's velocity base, and in virtual time."""
    profile = _profile()
    navigator = DelayedNavigator(StepsRoute(ROUTE), profile.for_episode(0, 0), SCALE)
    real = _real_run(world, profile, ROUTE, navigator)
    chain = ChainMotion(profile.require_motion(), CONTINUOUS)
    virtual = VirtualDriver(_runtime(profile), StepsRoute(ROUTE), RouteRobot(),
                            profile.for_episode(0, 0), motion=chain).run()
    return real, virtual


def _executed(record: EpisodeRecord) -> list[tuple[Any, ...]]:
    return [(u.seq, u.unit, u.role) for u in record.units]


def _travel(base: SimVelocityRobot) -> float:
    return sum(math.dist(a, b) for a, b in itertools.pairwise(base.trajectory))


# ---- real time agrees with virtual time -------------------------------------------------------


def test_real_and_virtual_continuous_runs_take_the_same_decisions_and_time(
        runs: tuple[RealRun, EpisodeRecord]) -> None:
    real, virtual = runs
    assert real.record.outcome is Outcome.STOPPED
    assert _executed(real.record) == _executed(virtual)
    assert [u.unit for u in real.record.units] == list(ROUTE)
    rm, vm = continuity_metrics(real.record), continuity_metrics(virtual)
    assert rm["n_miss"] == vm["n_miss"] == 0
    # Loose: thread wake-ups on a loaded 2-core box; the base's own tracking is much closer.
    assert rm["t_execution"] == pytest.approx(vm["t_execution"], rel=0.15)
    forward = sum(u.magnitude() for u in ROUTE if u.kind is Kind.FORWARD)
    assert _travel(real.base) == pytest.approx(forward, abs=0.05)


def test_continuous_real_time_crosses_unit_boundaries_without_stopping(
        runs: tuple[RealRun, EpisodeRecord]) -> None:
    real, _ = runs
    model = _profile().require_motion()
    samples = real.base.speeds[::5]  # 20 Hz, as virtual time samples its trace
    metrics = motion_metrics(samples, model.forward.max_velocity, model.turn.max_velocity)
    assert metrics["n_stop"] == 0.0  # no 0.2 s at rest between the first motion and the end
    assert metrics["mean_speed"] > 0.0
    assert max(v for _, v, _ in real.base.speeds) == pytest.approx(model.forward.max_velocity,
                                                                    rel=0.05)


def test_a_miss_never_moves_the_robot_past_the_guard(world: World) -> None:
    profile = _profile()
    route = (F,) * 8 + (STOP,)
    silent = GoesSilent(StepsRoute(route), deadline_s=2.0 * SCALE)
    real = _real_run(world, profile, route, DelayedNavigator(silent, profile.for_episode(0, 0),
                                                             SCALE))
    record = real.record
    assert record.outcome is Outcome.ERROR  # three rounds in a row failed
    issued = sum(u.unit.magnitude() for u in record.units)
    assert 0 < issued < sum(u.magnitude() for u in route)  # the first reply, not the route
    assert _travel(real.base) <= issued + 0.02
    # At rest well before the episode ended: the missing reply stopped it, not the final halt.
    last_motion = max(t for t, v, w in real.base.speeds if v != 0.0 or w != 0.0)
    assert last_motion < real.t_end - 1.0
    assert real.base.speeds[-1][1:] == (0.0, 0.0)


# ---- a base whose odometry clock stops -----------------------------------------------------------


class FrozenClock:
    """The VelocityRobot port over a simulated base whose odometry clock stops at ``freeze_t``
    (an unstamped bridge, a paused /clock, a clock jump): the base still moves as commanded, but
    on the clock units end by, no time passes."""

    def __init__(self, base: SimVelocityRobot) -> None:
        self.base = base
        self.freeze_t = math.inf
        self.stops = 0

    @property
    def cmd_timeout_s(self) -> float:
        return self.base.cmd_timeout_s

    def reset(self) -> None:
        self.base.reset()

    def command(self, v: float, omega: float) -> None:
        self.base.command(v, omega)

    def stop(self) -> None:
        self.stops += 1
        self.base.stop()

    def odometry(self) -> Odometry:
        odo = self.base.odometry()
        return dataclasses.replace(odo, t=min(odo.t, self.freeze_t))

    def sense(self) -> Any:
        return self.base.sense()


def test_execute_gives_up_on_a_frozen_odometry_clock_and_stops_the_base(world: World) -> None:
    model = _profile().require_motion()
    sim = SimVelocityRobot(world, _start(world, (F,) * 4), velocity_limits(model),
                           cmd_timeout_s=0.5)
    base = FrozenClock(sim)
    robot = VelocityUnitRobot(base, model, MotionMode.DISCRETE, time_scale=SCALE)
    # 4 x (rest to rest + braking from full speed) + 2.5 s of robot time, on the wall clock.
    predicted = model.discrete_s(F) + model.braking_s
    limit = (4 * predicted + 2.5) * SCALE
    outcome: list[BaseException | None] = []

    def execute() -> None:
        try:
            robot.execute(F)
            outcome.append(None)
        except BaseException as exc:
            outcome.append(exc)

    sim.start_realtime(SCALE)
    try:
        robot.reset()
        base.freeze_t = sim.odometry().t + 0.3  # the clock stops as the base accelerates
        issued = time.monotonic()
        thread = threading.Thread(target=execute, daemon=True)
        thread.start()
        thread.join(limit + 2.0)
        elapsed = time.monotonic() - issued
        if thread.is_alive():  # the bug: it waits for an end that never comes
            robot.halt()
            thread.join(5)
            pytest.fail(f"execute() still waiting {elapsed:.2f} s after the unit was issued "
                        f"(limit {limit:.2f} s)")
        assert robot.time_limit_s(F) == pytest.approx(limit)
        error = outcome[0]
        assert isinstance(error, RobotError), error
        assert re.fullmatch(
            rf"velocity units: forward 25 cm did not end within {limit:.3g} s of the wall clock "
            rf"\(4 x its predicted {predicted:.3g} s \+ 2\.5 s of robot time, at time_scale "
            rf"0\.2\); the base was told to stop\. Does the base's odometry clock advance "
            rf"\(odometry\(\)\.t\), and can the base reach the model's speeds\?",
            str(error)), str(error)
        assert limit - 0.01 <= elapsed <= limit + 0.5, (elapsed, limit)
        assert base.stops == 1
        time.sleep(0.05)  # the control thread streams zero from now on
        assert sim.commanded == (0.0, 0.0)
    finally:
        robot.close()
        sim.close()


class GoneBase(FrozenClock):
    """A base whose link dies: once ``gone``, every call to it raises, stop() included."""

    gone = False

    def stop(self) -> None:
        if self.gone:
            raise OSError("POST /stop: connection refused")
        super().stop()

    def odometry(self) -> Odometry:
        if self.gone:
            raise OSError("GET /odom: connection refused")
        return super().odometry()


def test_a_base_gone_under_the_control_loop_is_a_fault_of_execute_not_of_its_thread(
        world: World) -> None:
    model = _profile().require_motion()
    sim = SimVelocityRobot(world, _start(world, (F,) * 4), velocity_limits(model),
                           cmd_timeout_s=0.5)
    base = GoneBase(sim)
    robot = VelocityUnitRobot(base, model, MotionMode.DISCRETE, time_scale=SCALE)
    escaped: list[BaseException | None] = []
    hook = threading.excepthook
    threading.excepthook = lambda args: escaped.append(args.exc_value)
    try:
        robot.reset()
        base.gone = True  # the loop's next odometry read fails, and so does its stop()
        time.sleep(10 * robot.period_s * SCALE)
        with pytest.raises(RuntimeError, match="control thread failed: OSError: GET /odom"):
            robot.execute(F)
        assert escaped == []  # nothing escaped the control thread unreported
    finally:
        threading.excepthook = hook
        base.gone = False
        robot.close()
        sim.close()


# ---- wiring ------------------------------------------------------------------------------------


def test_only_commit_aware_robots_are_told_the_commitment(world: World) -> None:
    model = _profile().require_motion()
    base = SimVelocityRobot(world, _start(world, ROUTE), velocity_limits(model))
    robot = VelocityUnitRobot(base, model, CONTINUOUS)
    assert isinstance(robot, CommitAware)
    assert not isinstance(TimedRobot(RouteRobot(), _profile().for_episode(0, 0)), CommitAware)
    assert base.limits.max_alpha == model.turn.max_acceleration


def test_continuous_motion_with_an_http_robot_is_refused() -> None:
    from livevln.cli.main import build_parser
    from livevln.eval.realtime import RunConfig

    with pytest.raises(ConfigError, match="continuous motion needs a velocity robot"):
        RunConfig(server="ws://127.0.0.1:1", runtimes=("livevln",),
                  profile=load_profile("navida-g1"), episodes=(), robot="http",
                  motion=CONTINUOUS)
    for command in (["run", "--server", "ws://h:1"], ["loopback"]):
        args = build_parser().parse_args([*command, "--motion", "continuous"])
        assert args.motion == "continuous"
        assert build_parser().parse_args(command).motion == "discrete"


@pytest.mark.parametrize(("runtime", "forcing", "expected"), [
    ("livevln", True, PrefixMode.FORCE),
    ("rtc-freeze", True, PrefixMode.FROZEN),
    ("lerobot-async", True, PrefixMode.NONE),  # skip mode by design, even if it could force
    ("livevln", False, PrefixMode.NONE),
    ("rtc-freeze", False, PrefixMode.NONE),
])
def test_a_run_keeps_each_variants_prefix_mode(runtime: str, forcing: bool,
                                               expected: PrefixMode) -> None:
    """The robot client once forced prefixes on every variant the server allowed, so its
    lerobot-async was not LeRobot's (7 requests where virtual time sent 20)."""
    from livevln.deploy.client import episode_runtime

    chosen = episode_runtime(runtime, load_profile("navida-g1"), MotionMode.DISCRETE, 500,
                             forcing)
    assert chosen.config.prefix is expected
