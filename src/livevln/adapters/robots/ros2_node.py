"""A ROS 2 robot over DDS without ROS: the simulated velocity base in real time behind ``cmd_vel``,
``odom`` and a compressed camera image, in its own process (``python -m
livevln.adapters.robots.ros2_node``), the way a robot computer running rmw_cyclonedds serves a
real base; and ``NodeProcess``, which starts one for a test or a benchmark.

The node subscribes ``cmd_vel`` (``geometry_msgs/msg/Twist``, or ``TwistStamped`` with
``--cmd-vel-stamped``; reliable, as diff_drive_controller does), publishes ``odom``
(``nav_msgs/msg/Odometry``, reliable, keep-last 10) at ``--odom-hz`` of robot time, stamped with
the robot's clock, and ``sensor_msgs/msg/CompressedImage`` JPEGs at ``--image-hz`` (the world's
view with ``--images``, else a small synthetic picture). The base's watchdog brings it to rest
when commands stop for ``--cmd-timeout`` robot seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import IO, TYPE_CHECKING, Any, TextIO

from livevln.adapters.robots.base_cli import (
    add_base_options,
    limits_from,
    non_negative,
    positive,
)
from livevln.adapters.robots.ros2 import (
    DEFAULT_DEPTH,
    MAX_DOMAIN_ID,
    QOS_CHOICES,
    ROBOT_EXTRA_HINT,
    SENSOR_DEPTH,
    check_domain_id,
    check_topic,
    dds_topic,
    domain_id_from_env,
    qos,
)
from livevln.core.errors import ConfigError

if TYPE_CHECKING:
    from livevln.adapters.robots.velocity_sim import SimVelocityRobot
    from livevln.world.sim import World

log = logging.getLogger("livevln.ros2_node")

TRACE_PERIOD_S = 0.1  # the --trace file has one line per 0.1 s of robot time
IMAGE_SIZE = (64, 48)  # width, height of the published images
READY = "ready"  # the first word of the line the node prints once it publishes
_MIN_WAIT_S = 0.0005  # the publishing loop never spins faster than this (wall seconds)




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m livevln.adapters.robots.ros2_node",
        description=(
            "Serve the simulated velocity base (the MuJoCo world's agent under acceleration\n"
            "limits, with a command watchdog) as a ROS 2 robot over DDS, in real time, until\n"
            "SIGINT or SIGTERM (exit 0). No ROS install: Cyclone DDS speaks the ROS 2 wire\n"
            "names, so Ros2VelocityRobot, or any ROS 2 node, drives it from another process.\n"
            "Prints one line starting with 'ready' once it publishes."),
        epilog=(
            "topics (DDS name = 'rt/' + ROS name; type; QoS):\n"
            "  rt/cmd_vel  geometry_msgs/msg/Twist (TwistStamped with --cmd-vel-stamped), "
            "subscribed;\n"
            "              reliable, volatile, keep-last 10. linear.x m/s, angular.z rad/s, "
            "latest wins,\n"
            "              clipped to the limits; a non-finite command stops the base\n"
            "  rt/odom     nav_msgs/msg/Odometry, published at --odom-hz; reliable, volatile,\n"
            "              keep-last 10; header.stamp on the robot's clock, frame odom -> "
            "base_link\n"
            "  rt/camera/image_raw/compressed  sensor_msgs/msg/CompressedImage (jpeg) at "
            "--image-hz;\n"
            "              best effort, keep-last 5 (--image-qos reliable: reliable, keep-last "
            "10)\n"
            "\n"
            "network: the DDS domain is --domain-id (default: ROS_DOMAIN_ID, else 0); the\n"
            "interface is Cyclone's configuration, CYCLONEDDS_URI (see docs/ros2.md).\n"
            "\n"
            "time: robot time runs at 1/--time-scale of the wall clock (0.2: five robot seconds "
            "per\nwall second). --cmd-timeout, rates, speeds and accelerations are in robot "
            "time.\n"
            "\n"
            "watchdog: with no command for --cmd-timeout the base brakes at its emergency\n"
            "deceleration (--estop-accel, --estop-alpha) to rest.\n"
            "\n"
            "trace: --trace PATH appends one JSON line per 0.1 s of robot time:\n"
            "  {\"t\", \"x\", \"y\", \"yaw\", \"v\", \"omega\", \"last_command_t\", "
            "\"rest_since\", \"commands\"}\n"
            "where last_command_t is the robot time the latest command arrived (null before "
            "one),\nrest_since the robot time the base came to rest, to one 10 ms physics step "
            "(null\nwhile it moves), and commands the number received.\n"
            "\n"
            "example:\n"
            "  CYCLONEDDS_URI='<CycloneDDS><Domain><General><Interfaces><NetworkInterface "
            "address=\"127.0.0.1\"/>\n"
            "  </Interfaces></General></Domain></CycloneDDS>' python -m "
            "livevln.adapters.robots.ros2_node \\\n"
            "      --domain-id 42 --time-scale 0.5 --images --trace run.jsonl"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--episode", type=int, default=0, metavar="N",
                        help="index into the shipped val_unseen split; the base starts at that "
                             "episode's start pose, in its scene (default: 0)")
    parser.add_argument("--domain-id", type=int, default=None, metavar="ID",
                        help=f"DDS domain, 0..{MAX_DOMAIN_ID} (default: ROS_DOMAIN_ID, else 0)")
    parser.add_argument("--cmd-vel-topic", default="cmd_vel", metavar="NAME",
                        help="ROS 2 topic of the velocity commands (default: cmd_vel)")
    parser.add_argument("--cmd-vel-stamped", action="store_true",
                        help="read geometry_msgs/msg/TwistStamped on it instead of Twist")
    parser.add_argument("--odom-topic", default="odom", metavar="NAME",
                        help="ROS 2 topic of the odometry (default: odom)")
    parser.add_argument("--image-topic", default="camera/image_raw/compressed", metavar="NAME",
                        help="ROS 2 topic of the compressed images "
                             "(default: camera/image_raw/compressed)")
    parser.add_argument("--odom-hz", type=positive, default=50.0, metavar="HZ",
                        help="odometry rate, per robot second (default: 50)")
    parser.add_argument("--image-hz", type=non_negative, default=5.0, metavar="HZ",
                        help="image rate, per robot second; 0 publishes no images "
                             "(default: 5)")
    parser.add_argument("--images", action="store_true",
                        help="render the world's view (64x48) instead of a synthetic picture")
    parser.add_argument("--image-qos", choices=QOS_CHOICES, default="best_effort",
                        help="reliability of the image publisher (default: best_effort, ROS "
                             "2's sensor-data profile)")
    add_base_options(parser)
    return parser


def _synthetic(frame: int) -> Any:
    """A small picture that changes with every frame: a gradient and a moving bar."""
    import numpy as np

    width, height = IMAGE_SIZE
    rgb = np.zeros((height, width, 3), dtype=np.uint8)
    rgb[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    rgb[..., 1] = np.linspace(0, 255, height, dtype=np.uint8)[:, None]
    column = (frame * 4) % width
    rgb[:, column:column + 4, 2] = 255
    return rgb


class RosNode:
    """The DDS side of the node: a ``cmd_vel`` reader that commands ``robot``, and ``publish``
    (called by the node's loop) that writes odometry and images when they are due.

    ``clock`` reads the robot's clock at any instant (it stamps each command's arrival,
    ``last_command_t``). ``world`` renders the images when ``render``.
    """

    def __init__(self, robot: SimVelocityRobot, world: World, args: argparse.Namespace,
                 domain_id: int, clock: Callable[[], float]) -> None:
        from cyclonedds.core import Listener
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from livevln.adapters.robots import ros2_msgs as msgs

        self.robot = robot
        self.world = world
        self.msgs = msgs
        self.render = bool(args.images)
        self._clock = clock
        self._lock = threading.Lock()
        self._last_command_t: float | None = None
        self._commands = 0
        self._frames = 0
        self.odom_period = 1.0 / args.odom_hz
        self.image_period = 1.0 / args.image_hz if args.image_hz > 0 else math.inf
        self.participant = DomainParticipant(domain_id)
        p = self.participant
        self.cmd_type: type[Any] = msgs.TwistStamped_ if args.cmd_vel_stamped else msgs.Twist_
        self.topics = {"cmd_vel": dds_topic(args.cmd_vel_topic), "odom": dds_topic(args.odom_topic)}
        self._odom_writer: DataWriter[Any] = DataWriter(
            p, Topic(p, self.topics["odom"], msgs.Odometry_),
            qos=qos("reliable", DEFAULT_DEPTH, writer=True))
        self._image_writer: DataWriter[Any] | None = None
        if math.isfinite(self.image_period):
            self.topics["image"] = dds_topic(args.image_topic)
            self._image_writer = DataWriter(
                p, Topic(p, self.topics["image"], msgs.CompressedImage_),
                qos=qos(args.image_qos, SENSOR_DEPTH if args.image_qos == "best_effort"
                        else DEFAULT_DEPTH, writer=True))
        self._reader: DataReader[Any] = DataReader(
            p, Topic(p, self.topics["cmd_vel"], self.cmd_type), qos=qos("reliable",
                                                                        DEFAULT_DEPTH),
            listener=Listener(on_data_available=self._on_cmd_vel))  # type: ignore[no-untyped-call]

    @property
    def last_command_t(self) -> float | None:
        """Robot time at which the latest command arrived (None before the first)."""
        with self._lock:
            return self._last_command_t

    @property
    def commands(self) -> int:
        with self._lock:
            return self._commands

    def _on_cmd_vel(self, reader: Any) -> None:
        try:
            samples = [s for s in reader.take(64) if s.sample_info.valid_data]
        except Exception as exc:  # a peer's sample that does not deserialise: stop
            log.warning("a cmd_vel sample could not be read: %s", exc)
            self.robot.stop()
            return
        if not samples:
            return
        stamp = self._clock()  # arrival, before the robot feeds its watchdog
        twist = samples[-1].twist if self.cmd_type is self.msgs.TwistStamped_ else samples[-1]
        try:
            self.robot.command(float(twist.linear.x), float(twist.angular.z))
        except ValueError as exc:  # non-finite: the robot stopped, as the port says
            log.warning("refused a command on %s: %s", self.topics["cmd_vel"], exc)
            return
        with self._lock:
            self._last_command_t = stamp
            self._commands += len(samples)

    def publish_odometry(self) -> float:
        """Write the robot's odometry now; returns its stamp (robot seconds)."""
        msgs = self.msgs
        odo = self.robot.odometry()
        sec = math.floor(odo.t)
        half = odo.yaw / 2
        self._odom_writer.write(msgs.Odometry_(
            header=msgs.Header_(msgs.Time_(sec, min(round((odo.t - sec) * 1e9), 999_999_999)),
                                "odom"),
            child_frame_id="base_link",
            pose=msgs.PoseWithCovariance_(msgs.Pose_(
                msgs.Point_(odo.x, odo.y, 0.0),
                msgs.Quaternion_(0.0, 0.0, math.sin(half), math.cos(half)))),
            twist=msgs.TwistWithCovariance_(msgs.Twist_(msgs.Vector3_(odo.v, 0.0, 0.0),
                                                        msgs.Vector3_(0.0, 0.0, odo.omega)))))
        return odo.t

    def publish_image(self, t: float) -> None:
        """Write one JPEG frame stamped ``t`` (robot seconds)."""
        from livevln.adapters.transport.codec import jpeg_encode

        if self._image_writer is None:
            return
        msgs = self.msgs
        if self.render:
            rgb, _ = self.world.render(self.world.pose, depth=False)
        else:
            rgb = _synthetic(self._frames)
        self._frames += 1
        sec = math.floor(t)
        self._image_writer.write(msgs.CompressedImage_(
            header=msgs.Header_(msgs.Time_(sec, min(round((t - sec) * 1e9), 999_999_999)),
                                "camera"),
            format="jpeg", data=jpeg_encode(rgb)))

    def close(self) -> None:
        self.participant.__del__()  # dds_delete: the reader's listener stops before it returns


class _Trace:
    """One JSON line per ``TRACE_PERIOD_S`` of robot time, on the robot's clock."""

    def __init__(self, path: Path) -> None:
        self._file: TextIO = path.open("a", encoding="utf-8")

    def write(self, robot: SimVelocityRobot, node: RosNode) -> None:
        odo = robot.odometry()
        line = {"t": odo.t, "x": odo.x, "y": odo.y, "yaw": odo.yaw, "v": odo.v,
                "omega": odo.omega, "last_command_t": node.last_command_t,
                "rest_since": robot.rest_since, "commands": node.commands}
        self._file.write(json.dumps(line) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _next(t: float, period: float) -> float:
    """The first multiple of ``period`` after ``t`` (a late loop skips the ones it missed)."""
    return (math.floor(t / period + 1e-6) + 1) * period


def serve_main(argv: list[str] | None = None) -> int:
    """Serve the simulated base until SIGINT or SIGTERM; 0 then, 1 when it cannot start."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        domain_id = domain_id_from_env() if args.domain_id is None else args.domain_id
        limits = limits_from(args)
        check_domain_id("--domain-id" if args.domain_id is not None else "ROS_DOMAIN_ID",
                        domain_id)
        for name in ("cmd_vel_topic", "odom_topic", "image_topic"):
            check_topic("--" + name.replace("_", "-"), getattr(args, name))
    except ConfigError as exc:
        parser.error(str(exc))
    try:
        import cyclonedds.domain  # noqa: F401
    except ImportError:
        print(ROBOT_EXTRA_HINT, file=sys.stderr)
        return 1

    from cyclonedds.core import DDSException

    from livevln.adapters.robots.velocity_sim import SimVelocityRobot
    from livevln.world.episodes import load_episodes
    from livevln.world.sim import World

    episodes = load_episodes("val_unseen")
    if not 0 <= args.episode < len(episodes):
        parser.error(f"--episode must be in 0..{len(episodes) - 1}, got {args.episode}")
    episode = episodes[args.episode]
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")

    scale = float(args.time_scale)
    stopping = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stopping.set()

    with contextlib.ExitStack() as stack:  # unwinds: trace, node, robot, world, signals
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous = signal.signal(sig, on_signal)
                if previous is not None:
                    stack.callback(signal.signal, sig, previous)
        world = World.from_seed(episode.scene_seed, width=IMAGE_SIZE[0], height=IMAGE_SIZE[1])
        stack.callback(world.close)
        robot = SimVelocityRobot(world, episode.start, limits, cmd_timeout_s=args.cmd_timeout)
        t0, wall0 = robot.odometry().t, time.monotonic()
        robot.start_realtime(scale)
        stack.callback(robot.close)

        def robot_clock() -> float:  # the robot's own clock, read at any instant
            return t0 + (time.monotonic() - wall0) / scale

        try:
            node = RosNode(robot, world, args, domain_id, robot_clock)
        except DDSException as exc:
            print(f"cannot join DDS domain {domain_id}: {exc} (is CYCLONEDDS_URI a valid "
                  f"Cyclone DDS configuration?)", file=sys.stderr)
            return 1
        stack.callback(node.close)
        trace: _Trace | None = None
        if args.trace is not None:
            try:
                trace = _Trace(args.trace)
            except OSError as exc:
                print(f"cannot open the trace {args.trace}: {exc}", file=sys.stderr)
                return 1
            stack.callback(trace.close)

        now = robot_clock()
        next_odom, next_image, next_trace = now, now, now
        ready = False
        while not stopping.is_set():
            now = robot_clock()
            if now >= next_odom:
                node.publish_odometry()
                next_odom = _next(now, node.odom_period)
            if now >= next_image:
                node.publish_image(now)
                next_image = _next(now, node.image_period) if math.isfinite(
                    node.image_period) else math.inf
            if trace is not None and now >= next_trace:
                trace.write(robot, node)
                next_trace = _next(now, TRACE_PERIOD_S)
            if not ready:
                ready = True
                print(f"{READY}: DDS domain {domain_id}, subscribing {node.topics['cmd_vel']} "
                      f"({'TwistStamped' if args.cmd_vel_stamped else 'Twist'}), publishing "
                      f"{', '.join(v for k, v in node.topics.items() if k != 'cmd_vel')}",
                      flush=True)
            due = min(next_odom, next_image, next_trace if trace is not None else math.inf)
            stopping.wait(max((due - robot_clock()) * scale, _MIN_WAIT_S))
    return 0


# ---- the node as a child process, for tests and benchmarks ---------------------------------


class NodeProcess:
    """``python -m livevln.adapters.robots.ros2_node ARGS`` as a child process, returned once
    it printed its ready line (``ready_line``); ``RuntimeError`` with its stderr when it exits
    or stays silent for ``ready_timeout_s``. ``env`` is added to this process's environment
    (``CYCLONEDDS_URI``, say). Use as a context manager: it is stopped with SIGTERM on exit
    (killed when it does not exit within 10 s)."""

    def __init__(self, args: Sequence[str] = (), env: Mapping[str, str] | None = None,
                 ready_timeout_s: float = 60.0) -> None:
        self.args = [sys.executable, "-m", "livevln.adapters.robots.ros2_node", *args]
        self._stderr: list[str] = []
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, **(env or {})})
        assert self.proc.stdout is not None and self.proc.stderr is not None
        lines: queue.Queue[str] = queue.Queue()
        self._pump(self.proc.stdout, lines.put)
        self._pump(self.proc.stderr, self._stderr.append)
        try:
            line = lines.get(timeout=ready_timeout_s)
        except queue.Empty:
            line = ""
        if not line.startswith(READY):
            self.kill()
            raise RuntimeError(f"the ROS 2 node did not get ready (stdout {line!r}): "
                               f"{self.stderr()[-2000:]}")
        self.ready_line = line.strip()

    @staticmethod
    def _pump(stream: IO[str], put: Callable[[str], None]) -> None:
        def pump() -> None:
            for line in stream:
                put(line)
            put("")

        threading.Thread(target=pump, daemon=True).start()

    def stderr(self) -> str:
        return "".join(self._stderr)

    def kill(self) -> None:
        """SIGKILL, as a crash or a power cut would end it."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """``sig`` (SIGTERM; SIGINT works the same), then the exit status (0 for a clean stop;
        killed after ``timeout_s``)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return -signal.SIGKILL

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def read_trace(path: Path) -> Iterator[dict[str, Any]]:
    """The complete lines of a ``--trace`` file."""
    if not path.exists():
        return
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.endswith("}"):
            yield json.loads(line)


if __name__ == "__main__":
    raise SystemExit(serve_main())
