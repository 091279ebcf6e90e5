"""Real-time episodes against a navigator server: the robot client of ``livevln run``."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed

from livevln.adapters.navigators.remote import RemoteNavigator
from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig
from livevln.adapters.robots.recorder import Recording, RecordingBase, RecordingRobot
from livevln.adapters.robots.sim import SimRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.robots.velocity_sim import SimVelocityRobot
from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.adapters.timemodel.profile import Profile
from livevln.adapters.transport.protocol import Reset
from livevln.core.errors import ConfigError, LiveVLNError
from livevln.core.metrics import CONTINUITY_METRICS, continuity_metrics
from livevln.deploy.aggregate import summarize
from livevln.deploy.client import (
    ClientNavigator,
    Driven,
    Observer,
    close_log,
    drive,
    episode_label,
    episode_log,
    episode_runtime,
    needs_images,
    new_episode_log,
    open_navigator,
    raise_if_interrupted,
)
from livevln.deploy.mcap_file import McapFile
from livevln.deploy.motion import TRACE_HZ, Carried
from livevln.deploy.timeline import Tape, add_recording, tape_from_log, write_tape
from livevln.drivers.eventlog import EventLog, read_log, record_from_log
from livevln.drivers.realtime import interrupt_signal
from livevln.eval.replay import replay_poses
from livevln.eval.world_runner import (
    WorldCache,
    WorldConfig,
    episode_entry,
    episode_seed,
)
from livevln.files.atomic import run_folder, write_text
from livevln.motion.chain import MotionMode
from livevln.motion.trace import motion_metrics
from livevln.ports.navigator import supports_prefix
from livevln.world.episodes import Episode, check_start, to_vlnce
from livevln.world.sim import Pose, World


@dataclass(frozen=True, slots=True)
class RunConfig:
    server: str
    runtimes: tuple[str, ...]
    profile: Profile
    episodes: tuple[Episode, ...]
    seed: int = 0
    time_scale: float = 1.0
    token: str = ""
    out: Path = Path("runs/run")
    request_timeout_s: float = 5.0
    robot: str = "sim"  # sim: the MuJoCo robot in real time; http: a motion API at robot_url
    robot_url: str = ""
    step_limit: int = 500
    observer: Observer | None = None  # follows the run (the CLI's live status)
    ca_file: Path | None = None  # wss://: the CA to verify the server against
    reconnect_s: float = 0.0  # a lost livevln server is waited for this long (RemoteConfig)
    motion: MotionMode = MotionMode.DISCRETE  # continuous: the sim robot as a velocity base
    record_mcap: Path | None = None  # an MCAP recording of every episode (deploy.timeline)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_scale) and self.time_scale > 0):  # NaN would hang
            raise ConfigError(f"time_scale must be a finite number > 0, got {self.time_scale}")
        if self.motion is MotionMode.CONTINUOUS and self.robot == "http":
            raise ConfigError("continuous motion needs a velocity robot: the simulated one "
                              "here, or a real robot's with --robot velocity-http or ros2")


EpisodeRobot = TimedRobot | HttpRobot | VelocityUnitRobot
TrajectorySource = SimRobot | HttpRobot | SimVelocityRobot  # who knows where the robot went


def check_logs(out: Path, doc: dict[str, Any]) -> dict[str, int]:
    """Rebuild every episode of a real-time run from its event log and compare it with what the
    client recorded: round lines that differ (0 unless a line was written before it was final)
    and episodes whose rebuilt continuity metrics equal the client's exactly."""
    profile = doc["config"]["profile"]["name"]
    counts = {"round_lines": 0, "stale_round_lines": 0, "episodes": 0, "metrics_equal": 0}
    for name, entry in doc["runtimes"].items():
        for episode in entry["episodes"]:
            contents = read_log(episode_log(out, profile, name, episode["episode"]))
            logged = {line["round"]: line for line in contents.rounds}
            for r in episode["rounds"]:
                counts["round_lines"] += 1
                counts["stale_round_lines"] += logged.get(r["round"]) != r
            rebuilt = continuity_metrics(record_from_log(contents))
            counts["episodes"] += 1
            counts["metrics_equal"] += all(rebuilt[k] == episode["metrics"][k]
                                           for k in CONTINUITY_METRICS)
    return counts


class NotStarted(Exception):
    """An episode the server did not start (gone past the reconnect window, or refusing):
    the run ends there, with what it measured, as a fault."""


def run_realtime_episode(config: RunConfig, runtime_name: str, index: int, episode: Episode,
                         navigator: ClientNavigator, cache: WorldCache,
                         carried: Carried | None = None, mcap: McapFile | None = None
                         ) -> dict[str, Any]:
    world = cache.world(episode)
    check_start(episode, world)
    noise_seed = episode_seed(config.seed, index)
    true_field, _, _ = cache.fields(episode, noise_seed)
    world.reseed(noise_seed)
    if isinstance(navigator, RemoteNavigator):
        try:
            navigator.start_episode(Reset(instruction=episode.instruction,
                                          episode=to_vlnce([episode])["episodes"][0],
                                          seed=config.seed, index=index))
        except (LiveVLNError, OSError, ConnectionClosed) as exc:  # the server is gone
            raise NotStarted(f"{runtime_name} episode {index + 1} did not start: the server: "
                             f"{type(exc).__name__}: {exc}") from exc
    forcing = supports_prefix(navigator)
    runtime = episode_runtime(runtime_name, config.profile, config.motion, config.step_limit,
                              forcing, carried)
    log_path = new_episode_log(config.out, config.profile.name, runtime_name, index)
    log = EventLog(log_path, {"runtime": runtime_name, "profile": config.profile.name,
                              "episode": index, "episode_id": episode.episode_id,
                              "time_scale": config.time_scale, "server": config.server,
                              "motion": config.motion.value})
    recording = Recording() if mcap is not None else None
    robot, source = episode_robot(config, index, episode, world, needs_images(navigator),
                                  recording)
    label = episode_label(runtime_name, index, len(config.episodes))
    try:
        driven = drive(runtime, navigator,
                       robot if recording is None else RecordingRobot(robot, recording), log,
                       label, episode.instruction, config.time_scale, config.observer)
    finally:
        close_robot(robot, source)
    record = driven.record
    entry = episode_entry(index, episode, record, source.trajectory, true_field,
                          world.collisions)
    metrics = entry["metrics"]
    if isinstance(source, SimVelocityRobot):
        metrics.update(speed_metrics(source, config.profile))
    entry.update(driven.client_fields())
    extra = {"metrics": metrics, "reconnects": entry["reconnects"],
             "prefix_mode": entry["prefix_mode"], "wall_s": entry["wall_s"],
             "t0_unix": entry["t0_unix"]}
    close_log(log, log_path, record, extra, {"episode": entry["episode"],
                                             "episode_id": entry["episode_id"],
                                             "runtime": runtime_name,
                                             "profile": config.profile.name})
    if mcap is not None and recording is not None:
        tape = tape_from_log(read_log(log_path), label)
        add_recording(tape, recording, driven.driver.started_at, config.time_scale)
        if isinstance(source, SimRobot):  # units applied whole: the world replays them
            poses = replay_poses(world, episode, noise_seed, tape.units, entry["trajectory"])
            if poses is not None:
                tape.poses, tape.path = poses, [(x, y, yaw) for _, x, y, yaw in poses]
        record_episode(mcap, tape, recording, driven, config.time_scale, world)
    return entry


def record_episode(mcap: McapFile, tape: Tape, recording: Recording, driven: Driven,
                   time_scale: float, world: World) -> None:
    """The episode into the run's MCAP recording, on the wall clock; where the navigator took
    no images, the camera frame of every sense is rendered where the robot was."""
    if not tape.frames:
        from livevln.adapters.transport.codec import jpeg_encode

        sensed = [((t - driven.driver.started_at) / time_scale, x, y, yaw)
                  for t, x, y, yaw in recording.sensed]
        tape.frames = [(t, jpeg_encode(world.render(Pose(x, y, yaw), depth=False)[0]))
                       for t, x, y, yaw in sensed]
    write_tape(mcap, tape, driven.t0_unix, time_scale)


def episode_robot(config: RunConfig, index: int, episode: Episode, world: World, render: bool,
                  recording: Recording | None = None
                  ) -> tuple[EpisodeRobot, TrajectorySource]:
    """The robot of one episode, and who knows its trajectory (an HTTP robot: its odometry).
    ``render``: a proxy sends images to a model that needs them; the oracle reads the pose.
    Continuous motion runs the world's agent as a velocity base on the wall clock. With a
    ``recording``, a velocity base's commands and odometry are kept in it."""
    timing = config.profile.for_episode(config.seed, index)
    if config.robot == "http":
        http = HttpRobot(HttpRobotConfig(config.robot_url))
        return http, http
    if config.motion is MotionMode.CONTINUOUS:
        model = config.profile.require_motion()
        base = SimVelocityRobot(world, episode.start, velocity_limits(model), cmd_timeout_s=0.5,
                                render=render)
        base.start_realtime(config.time_scale)
        driven_base = base if recording is None else RecordingBase(
            base, recording, sample_s=config.time_scale / TRACE_HZ)
        return VelocityUnitRobot(driven_base, model, config.motion,
                                 time_scale=config.time_scale, capture_s=timing.sense_s), base
    sim = SimRobot(world, episode, render=render)
    return TimedRobot(sim, timing, config.time_scale), sim


def close_robot(robot: EpisodeRobot, source: TrajectorySource) -> None:
    """Stop a velocity robot's control and physics threads (the other robots have none)."""
    if isinstance(robot, VelocityUnitRobot):
        robot.close()
    if isinstance(source, SimVelocityRobot):
        source.close()


def speed_metrics(base: SimVelocityRobot, profile: Profile) -> dict[str, float]:
    """``n_stop``, ``mean_speed``, ``peak_accel`` and ``rms_jerk`` of the measured speeds, at
    the rate virtual time samples its trace."""
    model = profile.require_motion()
    every = max(1, round(base.physics_hz / TRACE_HZ))
    return motion_metrics(base.speeds[every - 1::every], model.forward.max_velocity,
                          model.turn.max_velocity)


def run_realtime(config: RunConfig) -> dict[str, Any]:
    """Every runtime on every episode in real time; returns the bench-schema document. An
    interrupt (Ctrl-C, SIGTERM, SIGHUP) ends the run, the robot halted, the episodes that ran
    kept (``"interrupted"`` in the document and the episode cut: the signal's name)."""
    mcap = None if config.record_mcap is None else McapFile(config.record_mcap)
    try:
        navigator = open_navigator(config.server, config.token, config.request_timeout_s,
                                   config.observer.connection if config.observer else None,
                                   config.ca_file, config.reconnect_s, config.time_scale)
    except BaseException:
        if mcap is not None:
            mcap.discard()
        raise
    cache = WorldCache(WorldConfig())
    entries: dict[str, list[dict[str, Any]]] = {name: [] for name in config.runtimes}
    carried: Carried = {}  # the latency models of the runtimes that keep theirs
    interrupted: str | None = None
    faults: list[str] = []
    try:
        for name in config.runtimes:
            for index, episode in enumerate(config.episodes):
                entries[name].append(run_realtime_episode(config, name, index, episode,
                                                          navigator, cache, carried, mcap))
                raise_if_interrupted(entries[name][-1])
    except NotStarted as exc:
        faults.append(str(exc))
    except KeyboardInterrupt as exc:  # the robot is halted: keep what was measured
        interrupted = interrupt_signal(exc).name
    finally:
        if mcap is not None:  # the episodes that ran, even when the run ended in a fault
            mcap.close()
        cache.close()
        if isinstance(navigator, RemoteNavigator):
            navigator.close()
    ran = {k: v for k, v in entries.items() if v}
    settings = {"runtimes": list(ran), "episodes": max((len(v) for v in ran.values()),
                                                        default=0),
                "seed": config.seed, "split": "val_unseen", "scenario": "realtime",
                "robot": config.robot, "motion": config.motion.value,
                "time_scale": config.time_scale, "server": config.server,
                "prefix_mode": "force" if supports_prefix(navigator) else "skip"}
    doc = summarize(config.profile, settings, ran)
    if interrupted is not None:
        doc["interrupted"] = interrupted
    if faults:
        doc["faults"] = faults
    write_text(run_folder(config.out, "--out") / f"{config.profile.name}.json", json.dumps(doc))
    return doc
