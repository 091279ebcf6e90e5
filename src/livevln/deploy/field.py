"""Real-time episodes on a real robot: an instruction and no world; continuity metrics only."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed

from livevln.adapters.extras import require
from livevln.adapters.navigators.remote import RemoteNavigator
from livevln.adapters.robots.http import HttpRobot, HttpRobotConfig
from livevln.adapters.robots.recorder import Recording, RecordingBase, RecordingRobot
from livevln.adapters.robots.trail import OdometryTrail
from livevln.adapters.robots.velocity_units import VelocityUnitRobot
from livevln.adapters.timemodel.profile import Profile
from livevln.adapters.transport.protocol import Reset
from livevln.core.errors import ConfigError, LiveVLNError, RobotError
from livevln.core.metrics import continuity_metrics
from livevln.deploy.aggregate import summarize
from livevln.deploy.client import (
    ClientNavigator,
    Observer,
    close_log,
    drive,
    episode_label,
    episode_runtime,
    needs_images,
    new_episode_log,
    open_navigator,
    raise_if_interrupted,
    unit_rows,
)
from livevln.deploy.mcap_file import McapFile
from livevln.deploy.motion import TRACE_HZ, Carried
from livevln.deploy.timeline import add_recording, tape_from_log, write_tape
from livevln.drivers.eventlog import EventLog, read_log
from livevln.drivers.realtime import interrupt_signal
from livevln.files.atomic import run_folder, write_text
from livevln.files.bounded import read_bounded
from livevln.motion.chain import MotionMode
from livevln.motion.trace import motion_metrics
from livevln.ports.navigator import supports_prefix

ROBOTS = ("http", "velocity-http", "ros2")
"""Real robots: a unit-level HTTP motion API, the HTTP velocity API, ROS 2 over DDS."""
VELOCITY_ROBOTS = ("velocity-http", "ros2")


@dataclass(frozen=True, slots=True)
class FieldConfig:
    """A run on a real robot. ``profile`` gives the navigator's grammar, the sensing time the
    guard budgets for and, for velocity robots, the motion model (limits, control rate).
    ``ros2`` holds ``Ros2Config`` fields (topic names, domain id, timeouts)."""

    server: str
    runtimes: tuple[str, ...]
    profile: Profile
    instructions: tuple[str, ...]
    robot: str
    robot_url: str = ""
    ros2: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    time_scale: float = 1.0
    token: str = ""
    out: Path = Path("runs/run")
    request_timeout_s: float = 5.0
    step_limit: int = 500
    observer: Observer | None = None  # follows the run (the CLI's live status)
    ca_file: Path | None = None  # wss://: the CA to verify the server against
    reconnect_s: float = 0.0  # a lost livevln server is waited for this long (RemoteConfig)
    motion: MotionMode = MotionMode.DISCRETE
    record_mcap: Path | None = None  # an MCAP recording of every episode (deploy.timeline)

    def __post_init__(self) -> None:
        if self.robot not in ROBOTS:
            raise ConfigError(f"unknown robot {self.robot!r}; real robots: {', '.join(ROBOTS)}")
        if self.robot in ("http", "velocity-http") and not self.robot_url:
            raise ConfigError(f"--robot {self.robot} needs --robot-url")
        if self.robot == "http" and self.motion is MotionMode.CONTINUOUS:
            raise ConfigError("continuous motion needs a velocity robot: --robot velocity-http "
                              "or ros2 (the unit-level motion API starts and ends every unit "
                              "at rest)")
        if self.robot in VELOCITY_ROBOTS:
            self.profile.require_motion()
        if self.robot in ("http", "ros2"):
            require("PIL", f"--robot {self.robot} (its camera frames are JPEG)")
        if self.robot == "ros2":
            from livevln.adapters.robots.ros2 import check_backend, default_backend

            backend = self.ros2.get("backend") or default_backend()
            check_backend(backend)  # rclpy asked for and not importable: say so now
            if backend == "dds":
                require("cyclonedds", "--robot ros2 (ROS 2 over DDS)")
        if not self.instructions:
            raise ConfigError("a real robot needs an instruction: --instruction TEXT or "
                              "--instructions FILE")
        if any(not text.strip() for text in self.instructions):
            raise ConfigError("an instruction is empty")
        if not (math.isfinite(self.time_scale) and self.time_scale > 0):
            raise ConfigError(f"--time-scale must be a finite number > 0, got {self.time_scale}")


def load_instructions(path: Path) -> tuple[str, ...]:
    """Instructions from a file: one per line (text), or a VLN-CE episode file (.json or
    .json.gz) whose episodes' ``instruction.instruction_text`` are used (its scenes are not).
    Read up to ``livevln.files.bounded.max_file_bytes()`` once decompressed (ConfigError over
    it, naming the limit)."""
    name = path.name
    try:
        data = read_bounded(path, ConfigError)  # decompressed when gzip, at most the limit
        if name.endswith((".json", ".json.gz")):
            doc = json.loads(data.decode("utf-8"))
            texts = [e["instruction"]["instruction_text"] for e in doc["episodes"]]
            if not all(isinstance(t, str) for t in texts):
                raise TypeError("an instruction_text is not a string")
        else:
            texts = [line.strip() for line in data.decode("utf-8").splitlines()]
    except OSError as exc:
        raise ConfigError(f"cannot read the instructions {path}: {exc.strerror or exc}") from None
    except (ValueError, KeyError, TypeError, EOFError, RecursionError) as exc:
        raise ConfigError(f"{path} is not a VLN-CE episode file (episodes[].instruction."
                          f"instruction_text): {type(exc).__name__}: {exc}") from None
    chosen = tuple(t for t in texts if t.strip())
    if not chosen:
        raise ConfigError(f"{path} holds no instruction")
    return chosen


FieldRobot = HttpRobot | VelocityUnitRobot


def open_robot(config: FieldConfig, recording: Recording | None = None
               ) -> tuple[FieldRobot, HttpRobot | OdometryTrail]:
    """The robot of the run, and who keeps its trajectory (its odometry); with a
    ``recording``, a velocity base's commands and odometry are kept in it."""
    if config.robot == "http":
        http = HttpRobot(HttpRobotConfig(config.robot_url))
        return http, http
    model = config.profile.require_motion()
    if config.robot == "velocity-http":
        from livevln.adapters.robots.velocity_http import HttpVelocityRobot

        base: Any = HttpVelocityRobot(config.robot_url)
    else:
        from livevln.adapters.robots.ros2 import Ros2Config, Ros2VelocityRobot

        limits = {"max_v": model.forward.max_velocity, "max_omega": model.turn.max_velocity}
        base = Ros2VelocityRobot(Ros2Config(**{**limits, **config.ros2}))
    trail = OdometryTrail(base, 1.0 / TRACE_HZ)
    driven = trail if recording is None else RecordingBase(
        trail, recording, sample_s=config.time_scale / TRACE_HZ)
    return VelocityUnitRobot(driven, model, config.motion, time_scale=config.time_scale), trail


def path_length(points: list[tuple[float, float]]) -> float:
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(points))


def run_field_episode(config: FieldConfig, runtime_name: str, index: int, instruction: str,
                      navigator: ClientNavigator, robot: FieldRobot,
                      trail: HttpRobot | OdometryTrail, carried: Carried | None = None,
                      mcap: tuple[McapFile, Recording] | None = None) -> dict[str, Any]:
    """One episode (the server already told of it); its event log and summary are written
    next to the run's JSON. ``carried``: the session's latency models (see ``Carried``);
    ``mcap``: the run's recording, and what the robot's wrappers keep for it."""
    runtime = episode_runtime(runtime_name, config.profile, config.motion, config.step_limit,
                              supports_prefix(navigator), carried)
    episode_id = f"field-{index}"
    log_path = new_episode_log(config.out, config.profile.name, runtime_name, index)
    log = EventLog(log_path, {"runtime": runtime_name, "profile": config.profile.name,
                              "episode": index, "episode_id": episode_id,
                              "instruction": instruction, "time_scale": config.time_scale,
                              "server": config.server, "robot": config.robot,
                              "motion": config.motion.value})
    label = episode_label(runtime_name, index, len(config.instructions))
    sensed = robot if mcap is None else RecordingRobot(robot, mcap[1])
    driven = drive(runtime, navigator, sensed, log, label, instruction, config.time_scale,
                   config.observer)
    record = driven.record
    faults = list(dict.fromkeys(driven.driver.halt_failures))  # the robot may not be at rest
    if isinstance(trail, OdometryTrail):
        try:
            trail.mark()
        except Exception as exc:  # the episode's figures stand without its last point
            faults.append(f"odometry failed after the episode: {type(exc).__name__}: {exc}")
    metrics = continuity_metrics(record)
    metrics["path_length"] = path_length(trail.trajectory)
    if isinstance(trail, OdometryTrail):
        model = config.profile.require_motion()
        metrics.update(motion_metrics(trail.speeds, model.forward.max_velocity,
                                      model.turn.max_velocity))
    entry: dict[str, Any] = {
        "episode": index,
        "episode_id": episode_id,
        "instruction": instruction,
        "outcome": record.outcome.value if record.outcome else None,
        "reason": record.reason,
        "metrics": metrics,
        "rounds": [r.to_dict() for r in record.rounds],
        "units": unit_rows(record),
        "trajectory": [[round(x, 3), round(y, 3)] for x, y in trail.trajectory],
        **driven.client_fields(),
        "robot_faults": faults,
    }
    extra = {"metrics": metrics, "reconnects": entry["reconnects"],
             "prefix_mode": entry["prefix_mode"], "wall_s": entry["wall_s"],
             "t0_unix": entry["t0_unix"], "robot_faults": faults}
    close_log(log, log_path, record, extra, {"episode": index, "episode_id": episode_id,
                                             "runtime": runtime_name,
                                             "profile": config.profile.name})
    if mcap is not None:
        tape = tape_from_log(read_log(log_path), label)
        add_recording(tape, mcap[1], driven.driver.started_at, config.time_scale)
        write_tape(mcap[0], tape, driven.t0_unix, config.time_scale)
    return entry


def run_field(config: FieldConfig) -> dict[str, Any]:
    """Every runtime on every instruction, one after the other, on one robot; returns the
    bench-schema document (continuity and motion metrics, no task metrics).

    An episode that ends in error ends the run: the next would start from wherever the
    failure left the robot. What stopped the run outside an episode (the server lost before
    one started, the robot failing to close) is in the document's ``"faults"``; the episodes
    that ran are kept either way. An interrupt (Ctrl-C, SIGTERM, SIGHUP) during the episodes
    ends the run too, the robot halted, its episode kept (``"interrupted"`` in the episode and
    the document: the signal's name). With ``record_mcap``, every episode that ran is in
    that MCAP file."""
    mcap = None if config.record_mcap is None else (McapFile(config.record_mcap), Recording())
    try:
        navigator = open_navigator(config.server, config.token, config.request_timeout_s,
                                   config.observer.connection if config.observer else None,
                                   config.ca_file, config.reconnect_s, config.time_scale)
    except BaseException:
        if mcap is not None:
            mcap[0].discard()
        raise
    entries: dict[str, list[dict[str, Any]]] = {name: [] for name in config.runtimes}
    faults: list[str] = []
    interrupted: str | None = None
    try:
        robot, trail = open_robot(config, None if mcap is None else mcap[1])
        try:
            reach(config, robot)
            if needs_images(navigator) and not has_camera(config, trail):
                raise ConfigError(
                    f"the server's navigator needs camera frames and --robot {config.robot} "
                    "sends none (a velocity-http base whose /healthz says camera: false "
                    "serves the pose only: serve the simulated one without --camera none; "
                    "ros2 needs --ros2-image)")
            _episodes(config, navigator, robot, trail, entries, faults, mcap)
        except KeyboardInterrupt as exc:  # the robot is halted: keep what was measured
            interrupted = interrupt_signal(exc).name
        finally:
            faults += _closed(robot, trail)
    finally:
        if mcap is not None:
            mcap[0].close()
        if isinstance(navigator, RemoteNavigator):
            navigator.close()
    ran = {k: v for k, v in entries.items() if v}
    settings = {"runtimes": list(ran), "episodes": max((len(v) for v in ran.values()),
                                                        default=0),
                "seed": config.seed, "scenario": "field", "robot": config.robot,
                "motion": config.motion.value, "time_scale": config.time_scale,
                "server": config.server,
                "prefix_mode": "force" if supports_prefix(navigator) else "skip"}
    doc = summarize(config.profile, settings, ran)
    doc["faults"] = faults
    if interrupted is not None:
        doc["interrupted"] = interrupted
    write_text(run_folder(config.out, "--out") / f"{config.profile.name}.json", json.dumps(doc))
    return doc


def reach(config: FieldConfig, robot: FieldRobot) -> None:
    """The robot's first contact, before any episode or log: a robot that does not answer
    its reset (no HTTP server there, no odometry on the DDS domain) is one ``RobotError``,
    as an unreachable server is, instead of an episode of zeros."""
    try:
        robot.reset()
    except Exception as exc:
        where = f" {config.robot_url}" if config.robot_url else ""
        raise RobotError(f"the robot failed its first reset, before any episode (--robot "
                         f"{config.robot}{where}): {exc}") from None


def has_camera(config: FieldConfig, trail: HttpRobot | OdometryTrail) -> bool:
    """Whether the robot's frames carry an image: a velocity-http base says so in its
    ``/healthz`` (read by the reset)."""
    if config.robot == "velocity-http":
        return isinstance(trail, OdometryTrail) and getattr(trail.base, "camera", False) is True
    return config.robot != "ros2" or bool(config.ros2.get("image_topic", "x"))


def _episodes(config: FieldConfig, navigator: ClientNavigator, robot: FieldRobot,
              trail: HttpRobot | OdometryTrail, entries: dict[str, list[dict[str, Any]]],
              faults: list[str], mcap: tuple[McapFile, Recording] | None = None) -> None:
    carried: Carried = {}  # the latency models of the runtimes that keep theirs
    for name in config.runtimes:
        for index, instruction in enumerate(config.instructions):
            try:
                if isinstance(navigator, RemoteNavigator):
                    navigator.start_episode(Reset(instruction=instruction, seed=config.seed,
                                                  index=index))
            except (LiveVLNError, OSError, ConnectionClosed) as exc:  # the server is gone
                faults.append(f"{name} episode {index + 1} did not start: the server: "
                              f"{type(exc).__name__}: {exc}")
                return
            entry = run_field_episode(config, name, index, instruction, navigator, robot,
                                      trail, carried, mcap)
            entries[name].append(entry)
            raise_if_interrupted(entry)
            if failed(entry):
                return


def _closed(robot: FieldRobot, trail: HttpRobot | OdometryTrail) -> list[str]:
    """Close the robot's control thread and its base; what failed on the way."""
    faults = []
    for what, close in (("robot", getattr(robot, "close", None)),
                        ("base", getattr(trail, "close", None))):
        if not callable(close):
            continue
        try:
            close()
        except Exception as exc:  # the base may still be moving: the operator must know
            faults.append(f"closing the {what} failed: {type(exc).__name__}: {exc}")
    return faults


def failed(entry: dict[str, Any]) -> bool:
    """An episode that ended in error, or after which the robot could not be halted."""
    return entry["outcome"] == "error" or bool(entry.get("robot_faults"))


