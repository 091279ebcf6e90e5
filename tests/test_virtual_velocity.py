"""The velocity base in virtual time: the world's agent integrated under its own control law,
against the analytic unit executor on the same episodes; path deviation; the stepped API."""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import StepsRoute

pytest.importorskip("mujoco")

from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.adapters.timemodel import load_profile
from livevln.cli.main import BASES as CLI_BASES
from livevln.cli.main import build_parser
from livevln.core import Runtime
from livevln.core.errors import ConfigError
from livevln.core.events import Outcome
from livevln.core.units import STOP, ActionUnit, Kind
from livevln.deploy.motion import runtime_config
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.bench import BenchConfig, run_bench, write_run
from livevln.eval.world_runner import (
    BASES,
    WorldCache,
    WorldConfig,
    run_world_episode,
)
from livevln.motion.chain import ChainMotion, MotionMode
from livevln.motion.trace import path_deviation
from livevln.world.episodes import load_episodes
from livevln.world.sim import Noise, Pose, World

CONTINUOUS, DISCRETE = MotionMode.CONTINUOUS, MotionMode.DISCRETE
F = ActionUnit(Kind.FORWARD)
# The velocity base has no actuation noise; the analytic runs it is compared with get none.
QUIET = WorldConfig(actuation=Noise(0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def cache() -> Iterator[WorldCache]:
    c = WorldCache(QUIET)
    yield c
    c.close()


def _episode(cache: WorldCache, profile: str, index: int, motion: MotionMode, base: str,
             runtime: str = "livevln") -> dict[str, Any]:
    episode = load_episodes("val_unseen")[index]
    return run_world_episode(runtime, load_profile(profile), episode, index, 0, cache, motion,
                             base=base)


# ---- against the analytic executor -----------------------------------------------------------


def test_a_continuous_velocity_episode_agrees_with_the_analytic_run(cache: WorldCache) -> None:
    analytic = _episode(cache, "navida-g1", 3, CONTINUOUS, "units")
    velocity = _episode(cache, "navida-g1", 3, CONTINUOUS, "velocity")
    am, vm = analytic["metrics"], velocity["metrics"]
    assert analytic["outcome"] == velocity["outcome"] == Outcome.STOPPED.value
    assert vm["sr"] == am["sr"] == 1.0
    assert vm["spl"] == pytest.approx(am["spl"], abs=0.05)
    # Scored on points a primitive step apart, as the units base records them.
    assert vm["ndtw"] == pytest.approx(am["ndtw"], abs=0.05)
    assert 0.0 <= vm["path_deviation"] < 0.1
    assert "path_deviation" not in am  # the analytic path follows the units by construction
    assert vm["t_execution"] == pytest.approx(am["t_execution"], rel=0.10)
    assert vm["n_stop"] == 0.0  # committed units are crossed at speed on the real base too
    # The measured speeds, on virtual time's 20 Hz grid from the start at rest.
    times = [t for t, _, _ in velocity["speeds"]]
    assert times[:3] == [0.0, 0.05, 0.1] and times[-1] >= vm["t_episode"] - 0.05
    assert max(v for _, v, _ in velocity["speeds"]) == pytest.approx(
        load_profile("navida-g1").require_motion().forward.max_velocity, rel=0.05)


@pytest.mark.parametrize("profile", ["navida-g1", "streamvln-g1"])
def test_discrete_units_on_the_velocity_base_take_the_motion_models_time(
        cache: WorldCache, profile: str) -> None:
    entry = _episode(cache, profile, 2, DISCRETE, "velocity")
    assert entry["outcome"] == Outcome.STOPPED.value and entry["metrics"]["collisions"] == 0
    model = load_profile(profile).require_motion()
    moves = [row for row in entry["units"] if row[3] != Kind.STOP.value]
    assert len(moves) > 10
    for t_issue, t_done, _, kind, steps in moves:
        expected = model.discrete_s(ActionUnit(Kind(kind), steps))
        assert t_done - t_issue == pytest.approx(expected, rel=0.05), (kind, steps)


def test_a_velocity_episode_is_deterministic(cache: WorldCache) -> None:
    first = _episode(cache, "streamvln-g1", 0, CONTINUOUS, "velocity")
    second = _episode(cache, "streamvln-g1", 0, CONTINUOUS, "velocity")
    assert first["metrics"]["collisions"] >= 1  # an episode that touches a wall
    assert first["metrics"] == second["metrics"]
    assert first["trajectory"] == second["trajectory"] and first["units"] == second["units"]


# ---- the physics: walls -----------------------------------------------------------------------


def _clearance(world: World, x: float, y: float, yaw: float, limit: float = 6.0) -> float:
    d = 0.0
    while d < limit and world.grid.is_free(x + d * math.cos(yaw), y + d * math.sin(yaw)):
        d += 0.05
    return d


def _facing_a_wall(world: World) -> tuple[Pose, float]:
    """A free pose in the first room aimed obliquely at its nearest obstacle, and the distance
    to it."""
    cx, cy = world.scene.rooms[0].centre
    spots = [(cx + dx, cy + dy) for dx in (0.0, 0.3, -0.3, 0.6, -0.6) for dy in (0.0, 0.3, -0.3)]
    x, y = next(p for p in spots if world.grid.is_free(*p))
    yaw = min((0.4 + k * math.pi / 2 for k in range(4)),
              key=lambda a: _clearance(world, x, y, a))
    return Pose(x, y, yaw), _clearance(world, x, y, yaw)


def _stepped(world: World, start: Pose, mode: MotionMode) -> VelocityUnitRobot:
    model = load_profile("streamvln-g1").require_motion()
    sim = SimVelocityRobot(world, start, velocity_limits(model), cmd_timeout_s=0.5)
    return VelocityUnitRobot(sim, model, mode, stepped=True)


def test_driving_into_a_wall_counts_collisions_and_stays_free(world: World) -> None:
    start, distance = _facing_a_wall(world)
    assert distance < 6.0
    route = (F,) * math.ceil((distance + 1.0) / F.magnitude()) + (STOP,)
    profile = load_profile("streamvln-g1")
    robot = _stepped(world, start, CONTINUOUS)
    runtime = Runtime(runtime_config("livevln", profile, CONTINUOUS))
    record = VirtualDriver(runtime, StepsRoute(route), robot, profile.for_episode(0, 0),
                           base=robot).run()
    sim = robot.base
    assert isinstance(sim, SimVelocityRobot)
    assert record.outcome is Outcome.STOPPED
    assert world.collisions >= 1
    assert all(world.grid.is_free(x, y) for x, y in sim.trajectory)
    travel = sum(math.dist(a, b) for a, b in itertools.pairwise(sim.trajectory))
    assert travel > distance  # it slid along the obstacle instead of stopping dead
    assert sim.odometry().v == 0.0 and not robot.active


# ---- path deviation ---------------------------------------------------------------------------


def test_path_deviation_is_the_mean_distance_to_the_polyline() -> None:
    corner = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]
    assert path_deviation([(0.5, 0.0), (2.0, 1.0), (2.0, 2.0)], corner) == 0.0
    # 0.1 off the first leg, 0.3 off the second, 0.5 beyond the end (nearest: the end point).
    off = [(1.0, 0.1), (2.3, 1.0), (2.0, 2.5)]
    assert path_deviation(off, corner) == pytest.approx((0.1 + 0.3 + 0.5) / 3)
    assert path_deviation([(3.0, 4.0)], [(0.0, 0.0)]) == pytest.approx(5.0)
    assert path_deviation([(1.0, 1.0)], [(0.0, 0.0), (0.0, 0.0), (2.0, 0.0)]) == 1.0
    assert path_deviation([], corner) == 0.0
    with pytest.raises(ValueError, match="reference point"):
        path_deviation([(0.0, 0.0)], [])


# ---- the stepped API and its wiring -----------------------------------------------------------


def test_the_stepped_api_refuses_a_running_control_thread(world: World) -> None:
    start, _ = _facing_a_wall(world)
    model = load_profile("streamvln-g1").require_motion()
    threaded = VelocityUnitRobot(SimVelocityRobot(world, start, velocity_limits(model)), model,
                                 CONTINUOUS)
    threaded.reset()  # starts the control thread
    try:
        for call in (lambda: threaded.begin(F), threaded.step, threaded.unit_done):
            with pytest.raises(RuntimeError, match="stepped=True"):
                call()
    finally:
        threaded.close()
    stepped = _stepped(world, start, CONTINUOUS)
    stepped.reset()
    assert not any(t.name == "livevln-velocity-units" for t in threading.enumerate())
    with pytest.raises(RuntimeError, match="begin"):
        stepped.execute(F)
    stepped.begin(STOP)
    assert stepped.unit_done()  # STOP moves nothing
    with pytest.raises(ValueError, match="capture_s"):
        VelocityUnitRobot(stepped.base, model, CONTINUOUS, capture_s=lambda: 0.1, stepped=True)


def test_the_virtual_driver_takes_a_base_or_a_motion_not_both(world: World) -> None:
    start, _ = _facing_a_wall(world)
    profile = load_profile("streamvln-g1")
    robot = _stepped(world, start, CONTINUOUS)
    runtime = Runtime(runtime_config("livevln", profile, CONTINUOUS))
    navigator, timing = StepsRoute((F, STOP)), profile.for_episode(0, 0)
    chain = ChainMotion(profile.require_motion(), CONTINUOUS)
    with pytest.raises(ValueError, match="exclusive"):
        VirtualDriver(runtime, navigator, robot, timing, motion=chain, base=robot)
    other = _stepped(world, start, CONTINUOUS)
    with pytest.raises(ValueError, match="same base"):
        VirtualDriver(runtime, navigator, other, timing, base=robot)


def test_bench_runs_on_the_velocity_base_and_records_it(tmp_path: Path) -> None:
    assert CLI_BASES == BASES
    assert build_parser().parse_args(["bench"]).base == "units"
    assert build_parser().parse_args(["bench", "--base", "velocity"]).base == "velocity"
    with pytest.raises(ConfigError, match="unknown base"):
        BenchConfig(runtimes=("blocking",), base="wheels")
    config = BenchConfig(runtimes=("blocking",), profiles=("streamvln-g1",), episodes=1,
                         world=QUIET, motion=CONTINUOUS, base="velocity")
    docs, timing = run_bench(config)
    doc = docs["streamvln-g1"]
    assert doc["config"]["base"] == "velocity" and timing["episodes"] == 1.0
    assert "path_deviation" in doc["runtimes"]["blocking"]["episode_mean"]
    write_run(tmp_path, docs, timing, {"command": "test"})
    header = (tmp_path / "episodes.csv").read_text().splitlines()[0].split(",")
    assert header[-1] == "path_deviation"


def test_blended_turns_cut_corners_by_at_most_the_braking_distance(cache: WorldCache) -> None:
    """With blend_turns a committed turn starts while the base brakes into it: the same
    episode runs faster, the path leaves the grammar's by no more than the braking distance,
    and the base still ends where it should."""
    from livevln.deploy.motion import blended

    profile = load_profile("navida-g1")
    episode = load_episodes("val_unseen")[3]
    runs = {on: run_world_episode("livevln", blended(profile, on), episode, 3, 0, cache,
                                  CONTINUOUS, base="velocity") for on in (False, True)}
    plain, blend = runs[False]["metrics"], runs[True]["metrics"]
    cut = blended(profile, True).require_motion().corner_cut_m
    assert 0.0 < cut <= 0.03
    assert blend["t_execution"] < plain["t_execution"]
    assert blend["path_deviation"] <= cut
    assert runs[True]["outcome"] == Outcome.STOPPED.value and blend["sr"] == plain["sr"]
    # Moving and turning at once happens only with blending.
    both = [(v, w) for _, v, w in runs[True]["speeds"] if abs(v) > 0.02 and abs(w) > 0.02]
    assert both and not [(v, w) for _, v, w in runs[False]["speeds"]
                         if abs(v) > 0.02 and abs(w) > 0.02]
