"""Runs one world episode of a runtime: MuJoCo apartment, oracle navigator, simulated robot
(units applied at their ends, or a velocity base integrated in virtual time)."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.navigators.oracle import OracleConfig, OracleNavigator, perceived_goal
from livevln.adapters.robots.sim import SimRobot
from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.adapters.timemodel.profile import Profile, ProfileTiming
from livevln.core.errors import ConfigError
from livevln.core.events import Outcome
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import Runtime
from livevln.core.variants import PRESETS
from livevln.deploy.client import unit_rows
from livevln.deploy.motion import (
    TRACE_HZ,
    Carried,
    carried_budget,
    executor,
    runtime_config,
    speed_series,
    trace_metrics,
)
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.floor import resolve
from livevln.motion.chain import MotionMode
from livevln.motion.trace import motion_metrics, path_deviation, resample
from livevln.ports.navigator import Navigator
from livevln.world.episodes import Episode, check_start
from livevln.world.metrics import navigation_metrics
from livevln.world.navmesh import GeodesicField, geodesic_field
from livevln.world.sim import Noise, World

BASES = ("units", "velocity")
"""units: each unit applied to the robot at its end (timed analytically); velocity: the world's
agent as a velocity base, its control law and physics integrated in virtual time."""


def check_base(base: str) -> None:
    if base not in BASES:
        raise ConfigError(f"unknown base {base!r}; known: {', '.join(BASES)}")


@dataclass(frozen=True, slots=True)
class WorldConfig:
    """Noise knobs of the world and the oracle (on by default: stale plans cost success)."""

    oracle: OracleConfig = field(default_factory=OracleConfig)
    actuation: Noise = field(default_factory=Noise)
    render: bool = False
    width: int = 640
    height: int = 480


def scaled_noise(scale: float) -> WorldConfig:
    """The default world with every noise (perception, grounding, actuation) times ``scale``."""
    base = WorldConfig()
    o, a = base.oracle, base.actuation
    return WorldConfig(
        oracle=OracleConfig(pose_noise_m=o.pose_noise_m * scale,
                            yaw_noise_deg=o.yaw_noise_deg * scale,
                            goal_noise_m=o.goal_noise_m * scale, noise_time_s=o.noise_time_s,
                            stop_radius_m=o.stop_radius_m, lookahead_m=o.lookahead_m),
        actuation=Noise(a.forward_rel * scale, a.turn_deg * scale, a.drift_deg * scale),
    )


class WorldCache:
    """Keeps the last few compiled scenes and goal fields: scenes repeat across episodes."""

    def __init__(self, config: WorldConfig, size: int = 4) -> None:
        self.config = config
        self.size = size
        self._worlds: OrderedDict[int, World] = OrderedDict()
        self._fields: dict[tuple[str, int], tuple[GeodesicField, ...]] = {}

    def world(self, episode: Episode) -> World:
        seed = episode.scene_seed
        if seed not in self._worlds:
            self._worlds[seed] = World.from_seed(
                seed, width=self.config.width, height=self.config.height,
                noise=self.config.actuation)
            while len(self._worlds) > self.size:
                _, old = self._worlds.popitem(last=False)
                old.close()
        self._worlds.move_to_end(seed)
        return self._worlds[seed]

    def close(self) -> None:
        """Free the worlds' renderers (on their own threads, as OpenGL requires)."""
        for world in self._worlds.values():
            world.close()
        self._worlds.clear()

    def fields(self, episode: Episode, seed: int) -> tuple[GeodesicField, ...]:
        """The true goal's shortest-distance field (task metrics), and the oracle's fields
        to the goal it perceives: shortest distance (when to stop) and clearance (planning)."""
        key = (episode.episode_id, seed)
        if key not in self._fields:
            if len(self._fields) > 64:
                self._fields.clear()
            world = self.world(episode)
            true = geodesic_field(world.grid, episode.goal)
            goal = perceived_goal(world, true, self.config.oracle.goal_noise_m, seed)
            self._fields[key] = (
                true,
                geodesic_field(world.grid, goal),
                geodesic_field(world.grid, goal, keep_clear_m=0.35),
            )
        return self._fields[key]


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of a run seeded ``seed`` (noise and oracle streams)."""
    return seed * 100_003 + index


def run_world_episode(
    runtime_name: str,
    profile: Profile,
    episode: Episode,
    index: int,
    seed: int,
    cache: WorldCache,
    motion: MotionMode = MotionMode.DISCRETE,
    base: str = "units",
    carried: Carried | None = None,
    navigator: Navigator | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """One episode; returns its metrics (continuity, task and motion), rounds, units,
    trajectory and speed trace. ``base`` is one of ``BASES``; the velocity base needs a
    profile with ``[motion]`` and adds ``path_deviation`` to the metrics. ``carried``: the
    session's latency models (``Carried``), for a runtime that keeps its own. ``navigator``:
    one to run instead of the oracle (a learned one reads the frames ``cache`` renders)."""
    check_base(base)
    name, profile = resolve(runtime_name, profile)  # the floor: a runtime on a profile
    world = cache.world(episode)
    check_start(episode, world)
    noise_seed = episode_seed(seed, index)
    field, belief, plan = cache.fields(episode, noise_seed)
    world.reseed(noise_seed)
    preset = PRESETS[profile.navigator]
    config = runtime_config(name, profile, motion, **overrides)
    runtime = Runtime(config, budget=carried_budget(carried, runtime_name, config))
    if navigator is None:
        navigator = OracleNavigator(world, belief, preset, cache.config.oracle,
                                    seed=noise_seed, plan=plan)
    timing = profile.for_episode(seed, index)
    if base == "velocity":
        return _on_velocity_base(runtime, navigator, timing, profile, episode, index, cache,
                                 motion, field)
    robot = SimRobot(world, episode, render=cache.config.render)
    chain = executor(profile, timing, motion)
    driver = VirtualDriver(runtime, navigator, robot, timing, instruction=episode.instruction,
                           motion=chain)
    record = driver.run()
    entry = episode_entry(index, episode, record, robot.trajectory, field, world.collisions)
    entry["metrics"].update(trace_metrics(profile, chain, record))
    if chain is not None:
        entry["speeds"] = speed_series(chain, record.t_end)
    return entry


def _on_velocity_base(runtime: Runtime, navigator: Navigator, timing: ProfileTiming,
                      profile: Profile, episode: Episode, index: int, cache: WorldCache,
                      motion: MotionMode, field: GeodesicField) -> dict[str, Any]:
    """The episode on the world's velocity base, stepped in virtual time: task metrics and
    collisions from what the base really did, its measured speeds, and how far its path
    strays from the units' exact path."""
    world = cache.world(episode)
    model = profile.require_motion()
    sim = SimVelocityRobot(world, episode.start, velocity_limits(model), cmd_timeout_s=0.5,
                           render=cache.config.render)
    robot = VelocityUnitRobot(sim, model, motion, stepped=True)
    driver = VirtualDriver(runtime, navigator, robot, timing, instruction=episode.instruction,
                           base=robot)
    record = driver.run()
    # Points every primitive step along the path, as the units base records them: nDTW and OS
    # count points, so a 5 cm trace would score a different path than a 25 cm one.
    steps = resample(sim.trajectory, world.steps.forward_m)
    entry = episode_entry(index, episode, record, steps, field, world.collisions)
    samples = thinned_speeds(sim)
    metrics = entry["metrics"]
    metrics.update(motion_metrics(samples, model.forward.max_velocity, model.turn.max_velocity))
    metrics["path_deviation"] = path_deviation(sim.trajectory,
                                               unit_path(world, episode, record))
    entry["speeds"] = [[round(t, 3), round(v, 4), round(w, 4)] for t, v, w in samples]
    return entry


def thinned_speeds(sim: SimVelocityRobot) -> list[tuple[float, float, float]]:
    """The base's measured (t, v, omega) on the grid virtual time samples its trace on
    (k / TRACE_HZ from the start at rest), so that a stop lasts as many samples in both."""
    every = max(1, round(sim.physics_hz / TRACE_HZ))
    return [(0.0, 0.0, 0.0), *sim.speeds[every - 1::every]]


def unit_path(world: World, episode: Episode, record: EpisodeRecord) -> list[tuple[float, float]]:
    """The grammar's discrete path: the start, then where each issued unit takes the previous
    point exactly (no noise; sliding along walls as the world moves)."""
    pose = episode.start
    points = [(pose.x, pose.y)]
    for unit in record.units:
        pose = world.planned(pose, unit.unit)
        points.append((pose.x, pose.y))
    return points


def episode_entry(index: int, episode: Episode, record: EpisodeRecord,
                  trajectory: list[tuple[float, float]], field: GeodesicField,
                  collisions: int) -> dict[str, Any]:
    """One episode's entry in a bench document: continuity metrics, task metrics (when a
    trajectory is known), rounds, units and trajectory."""
    metrics = continuity_metrics(record)
    if trajectory:
        metrics.update(navigation_metrics(
            trajectory, episode.reference_path, field,
            stopped=record.outcome is Outcome.STOPPED, success_distance=episode.goal_radius))
    metrics["collisions"] = float(collisions)
    return {
        "episode": index,
        "episode_id": episode.episode_id,
        "outcome": record.outcome.value if record.outcome else None,
        "reason": record.reason,
        "metrics": metrics,
        "rounds": [r.to_dict() for r in record.rounds],
        "units": unit_rows(record),
        "trajectory": [[round(x, 3), round(y, 3)] for x, y in trajectory],
    }

