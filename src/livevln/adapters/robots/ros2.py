"""The VelocityRobot port over ROS 2 topics: ``cmd_vel`` (Twist) out, ``odom`` (Odometry) and a
compressed camera image in, over one of two transports (``Ros2Config.backend``).

- ``dds``: Cyclone DDS's Python bindings and no ROS install (``DdsVelocityRobot``, here). A ROS 2
  topic ``/name`` is the DDS topic ``rt/name`` with the type ``pkg::msg::dds_::Name_``
  (``ros2_msgs``), so a base that runs rmw_cyclonedds_cpp, rmw_fastrtps_cpp, or any DDS with the
  same type names and compatible QoS, is driven directly.
- ``rclpy``: a real ROS 2 node (``ros2_rclpy.RclpyVelocityRobot``), on whatever middleware the
  rclpy install uses (Fast DDS for Jazzy's PyPI wheels, the ``ros2`` extra).

``Ros2VelocityRobot(config)`` builds the one ``config.backend`` names; both share everything but
the transport (waiting, staleness, stamps, clipping, the error messages), which is this file's
``Ros2VelocityRobot``. ``VelocityUnitRobot`` streams the commands at the control rate; this is
only the transport. ``cyclonedds`` (the ``robot`` extra) and ``rclpy`` are imported when a robot
is built, so that this module imports without either.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import importlib.util
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from livevln.core.errors import ConfigError, RobotError
from livevln.core.validation import require_finite
from livevln.ports.velocity import Odometry

if TYPE_CHECKING:
    import numpy as np
    from cyclonedds.core import Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

T = TypeVar("T")

ROBOT_EXTRA_HINT = "ROS 2 needs the robot extra: pip install 'livevln[robot]'"
TOPIC_PREFIX = "rt/"  # rmw's prefix of a ROS 2 topic on DDS (services use rq/ and rr/)
MAX_DOMAIN_ID = 232  # the largest id whose RTPS ports fit in 16 bits (ROS advises 0..101)
QOS_CHOICES = ("reliable", "best_effort")
BACKENDS = ("rclpy", "dds")  # a ROS 2 node through rclpy, or Cyclone DDS's bindings alone
ROS2_EXTRA_HINT = ("pip install 'livevln[ros2]' (ROS 2 Jazzy's rclpy from PyPI) or source a ROS 2 "
                   "install")
DEFAULT_DEPTH = 10  # ROS 2's default profile: reliable, volatile, keep-last 10
SENSOR_DEPTH = 5  # ROS 2's sensor-data profile: best effort, volatile, keep-last 5
_TAKE = 64  # samples taken per listener call; only the latest counts
_POLL_S = 0.01  # how often reset() looks for the base's cmd_vel subscriber
# A ROS 2 topic name, absolute or relative: tokens of [A-Za-z0-9_] not starting with a digit.
_TOPIC = re.compile(r"/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")
_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # a ROS 2 node name


def _missing_rmw() -> str | None:
    """What is wrong with ``RMW_IMPLEMENTATION`` when it names a middleware whose library is
    not where the loader looks (``LD_LIBRARY_PATH``, the environment's ``lib/``), or None.
    Loading rcl then ends the process (exit 102, "Expected RMW implementation identifier"),
    so this is checked before rclpy is imported."""
    name = os.environ.get("RMW_IMPLEMENTATION", "").strip()
    if not name or not sys.platform.startswith("linux"):
        return None
    dirs = [d for d in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
    dirs.append(os.path.join(sys.prefix, "lib"))
    if any(os.path.exists(os.path.join(d, f"lib{name}.so")) for d in dirs):
        return None
    return (f"cannot load RMW_IMPLEMENTATION={name} (no lib{name}.so on LD_LIBRARY_PATH or in "
            f"{os.path.join(sys.prefix, 'lib')}; rcl would end this process): install that "
            f"middleware or unset RMW_IMPLEMENTATION")


@functools.cache
def rclpy_import_error() -> str | None:
    """Why ``rclpy`` cannot be used here ("is not installed", "cannot load
    RMW_IMPLEMENTATION=...", "does not import (...)"), or None when it imports. Tried once per
    process."""
    try:
        if importlib.util.find_spec("rclpy") is None:
            return "is not installed"
        missing = _missing_rmw()
        if missing is not None:
            return missing
        importlib.import_module("rclpy")
    except Exception as exc:  # a broken install: missing shared libraries, a wrong Python
        return f"does not import ({type(exc).__name__}: {exc})"
    return None


def default_backend() -> str:
    """``rclpy`` when it imports, else ``dds``."""
    return "rclpy" if rclpy_import_error() is None else "dds"


def check_backend(backend: object) -> None:
    """Refuse an unknown backend, and rclpy where it does not import (saying why)."""
    if backend not in BACKENDS:
        raise ConfigError(f"ros2.backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "rclpy":
        error = rclpy_import_error()
        if error is not None:
            raise ConfigError(f"ros2.backend rclpy needs rclpy, which {error}: "
                              f"{ROS2_EXTRA_HINT}; or use the dds backend (--ros2-backend dds, "
                              f"Cyclone DDS from the robot extra)")


def domain_id_from_env() -> int:
    """``ROS_DOMAIN_ID`` as ROS 2 reads it: unset or empty is domain 0."""
    raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return 0
    try:
        value = int(raw)
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_DOMAIN_ID:
        raise ConfigError(f"ROS_DOMAIN_ID must be an integer in 0..{MAX_DOMAIN_ID}, "
                          f"got {raw!r}")
    return value


def check_topic(name: str, value: str) -> None:
    """Refuse what is not a ROS 2 topic name, naming the field ``name``."""
    if not _TOPIC.fullmatch(value):
        raise ConfigError(f"{name} must be a ROS 2 topic name (tokens of letters, digits and _ "
                          f"separated by /, none starting with a digit), got {value!r}")


def check_domain_id(name: str, value: object) -> None:
    """Refuse what is not a DDS domain id, naming the field ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_DOMAIN_ID:
        raise ConfigError(f"{name} must be an integer in 0..{MAX_DOMAIN_ID}, got {value!r}")


def dds_topic(name: str) -> str:
    """The DDS topic of a ROS 2 topic: ``cmd_vel`` and ``/cmd_vel`` are both ``rt/cmd_vel``."""
    return TOPIC_PREFIX + name.lstrip("/")


def loopback_dds_config(multicast: bool = False) -> str:
    """A Cyclone DDS configuration (the value of ``CYCLONEDDS_URI``) that keeps DDS on 127.0.0.1.

    Without ``multicast``, participants find each other by unicast to the ports of 127.0.0.1,
    which works wherever loopback does (multicast on ``lo`` does not work everywhere).
    """
    no_multicast = "" if multicast else "<AllowMulticast>false</AllowMulticast>"
    peers = ("" if multicast else
             "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
             "<MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>"
             "<Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery>")
    return ("<CycloneDDS><Domain id=\"any\"><General><Interfaces>"
            "<NetworkInterface address=\"127.0.0.1\"/></Interfaces>"
            f"{no_multicast}</General>{peers}</Domain></CycloneDDS>")


@dataclass(frozen=True, slots=True)
class Ros2Config:
    """Where the base's topics are and what counts as a fault.

    ``backend``: ``rclpy`` (a ROS 2 node; the default when rclpy imports) or ``dds`` (Cyclone
    DDS's bindings, no ROS install; the default otherwise). ``node_name`` and ``use_sim_time``
    are the rclpy node's (its clock, which stamps ``TwistStamped``, follows ``/clock`` with
    ``use_sim_time``); the dds backend has no node and stamps with this computer's clock.

    Topics are ROS 2 names (``cmd_vel``, ``/robot1/odom``), relative ones in the root namespace.
    ``image_topic`` "" means no camera: frames then carry the pose only. ``domain_id`` defaults
    to ``ROS_DOMAIN_ID`` (0 when unset); the network interface is Cyclone's configuration
    (``CYCLONEDDS_URI``) with the dds backend, the middleware's with rclpy (see docs/ros2.md).
    ``odom_qos`` and ``image_qos`` are the readers' reliability: ``best_effort`` matches both
    kinds of publisher, ``reliable`` only reliable ones. ``cmd_vel_stamped`` sends
    ``TwistStamped``, stamped with this computer's clock (the node's, with rclpy) in
    ``cmd_vel_frame_id``: what diff_drive_controller reads on ``~/cmd_vel`` (Humble and Iron by
    default, ``use_stamped_vel: true``; Jazzy always); a plain ``Twist`` only with
    ``use_stamped_vel: false``, on ``~/cmd_vel_unstamped``.

    Commands are clipped to ``max_v`` (m/s) and ``max_omega`` (rad/s). ``cmd_timeout_s`` is the
    base's own watchdog (its ``cmd_vel_timeout``), which this adapter reports but cannot set.
    Faults, in seconds of this computer's clock: the latest odometry older than
    ``odom_timeout_s``, odometry whose header stamp stayed the same for longer than that while
    samples kept coming (an unstamped bridge, a paused clock) or went backwards, or the latest
    image older than ``frame_timeout_s``. The first sample may take ``connect_timeout_s`` from
    construction (DDS discovery), and ``reset`` waits up to that long again for fresh ones (a
    base restarted between episodes).
    """

    cmd_vel_topic: str = "cmd_vel"
    odom_topic: str = "odom"
    image_topic: str = "camera/image_raw/compressed"
    domain_id: int = field(default_factory=domain_id_from_env)
    odom_qos: str = "best_effort"
    image_qos: str = "best_effort"
    cmd_vel_stamped: bool = False
    cmd_vel_frame_id: str = "base_link"
    max_v: float = 0.5
    max_omega: float = 1.2
    cmd_timeout_s: float = 0.5
    odom_timeout_s: float = 0.5
    frame_timeout_s: float = 1.0
    connect_timeout_s: float = 5.0
    backend: str = field(default_factory=default_backend)
    node_name: str = "livevln"
    use_sim_time: bool = False

    def __post_init__(self) -> None:
        require_finite(self, "ros2")
        for name in ("max_v", "max_omega", "cmd_timeout_s", "odom_timeout_s",
                     "frame_timeout_s", "connect_timeout_s"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"ros2.{name} must be > 0, got {value}")
        for name in ("cmd_vel_topic", "odom_topic", "image_topic"):
            if getattr(self, name) or name != "image_topic":
                check_topic(f"ros2.{name}", getattr(self, name))
        check_domain_id("ros2.domain_id", self.domain_id)
        for name in ("odom_qos", "image_qos"):
            if getattr(self, name) not in QOS_CHOICES:
                raise ConfigError(f"ros2.{name} must be one of {', '.join(QOS_CHOICES)}, "
                                  f"got {getattr(self, name)!r}")
        check_backend(self.backend)
        if not _NODE_NAME.fullmatch(self.node_name):
            raise ConfigError(f"ros2.node_name must be a ROS 2 node name (letters, digits and _, "
                              f"not starting with a digit), got {self.node_name!r}")
        if self.use_sim_time and self.backend != "rclpy":
            raise ConfigError("ros2.use_sim_time needs the rclpy backend (a ROS 2 node's clock "
                              "follows /clock); the dds backend stamps with this computer's "
                              "clock")


def _require_cyclonedds() -> None:
    try:
        import cyclonedds.domain  # noqa: F401
    except ImportError:
        raise ConfigError(ROBOT_EXTRA_HINT) from None


def qos(reliability: str, depth: int, writer: bool = False) -> Qos:
    """A ROS 2 QoS profile: ``reliability`` ("reliable" or "best_effort"), volatile, keep-last
    ``depth``, plain CDR on the writer's side (what rmw writes); a reader takes both encodings."""
    from cyclonedds.core import Policy, Qos
    from cyclonedds.util import duration

    rel = (Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100))
           if reliability == "reliable" else Policy.Reliability.BestEffort)
    representation = Policy.DataRepresentation(use_cdrv0_representation=True,
                                               use_xcdrv2_representation=not writer)
    return Qos(rel, Policy.Durability.Volatile, Policy.History.KeepLast(depth), representation)


def stamp_seconds(stamp: Any) -> float:
    """A ``builtin_interfaces/Time`` as seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def yaw_of(q: Any) -> float:
    """The yaw (rotation about z, counter-clockwise positive) of a quaternion."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def odometry_of(sample: Any) -> Odometry:
    """A ``nav_msgs/Odometry`` sample as the port's Odometry (values as sent, NaN included)."""
    position, twist = sample.pose.pose.position, sample.twist.twist
    return Odometry(stamp_seconds(sample.header.stamp), float(position.x), float(position.y),
                    yaw_of(sample.pose.pose.orientation), float(twist.linear.x),
                    float(twist.angular.z))


class _Latest(Generic[T]):
    """The newest sample of one topic, or the fault that replaced it, and when it arrived
    (``time.monotonic()``); a listener thread puts, any thread gets, waiting for the first one
    until a deadline."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None
        self._fault: str | None = None
        self._arrived: float | None = None
        self.count = 0

    def put(self, value: T | None, fault: str | None = None) -> None:
        with self._cond:
            self._value, self._fault, self._arrived = value, fault, time.monotonic()
            self.count += 1
            self._cond.notify_all()

    def get(self, deadline: float, fresh_s: float = math.inf
            ) -> tuple[T | None, float, str | None] | None:
        """(value, arrival, fault), waiting until ``deadline`` for one that arrived at most
        ``fresh_s`` ago (after that, the newest, however old); None when nothing ever came."""
        with self._cond:
            while self._arrived is None or time.monotonic() - self._arrived > fresh_s:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            if self._arrived is None:
                return None
            return self._value, self._arrived, self._fault


class _Stamps:
    """The odometry's header stamps as the listener thread sees them: the newest, when it was
    first seen (``time.monotonic()``), and the first step backwards, kept until ``forgive``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: float | None = None
        self._since = 0.0
        self._backwards: tuple[float, float] | None = None  # (from, to)

    def see(self, t: float) -> None:
        now = time.monotonic()
        with self._lock:
            if self._last is not None and t < self._last and self._backwards is None:
                self._backwards = (self._last, t)
            if t != self._last:
                self._last, self._since = t, now

    def forgive(self) -> None:
        """Accept the clock as it is now (a base whose clock restarted between episodes)."""
        with self._lock:
            self._backwards = None

    def fault(self, topic: str, timeout_s: float) -> str | None:
        """What is wrong with the stamps on ``topic``, or None."""
        with self._lock:
            if self._backwards is not None:
                before, after = self._backwards
                return (f"ros2: the odometry stamps on {topic} went backwards, from "
                        f"{before:.3f} s to {after:.3f} s of the base's clock (it jumped back: "
                        f"a restarted simulator or /clock?); reset() accepts the new clock")
            if self._last is None:
                return None
            frozen = time.monotonic() - self._since
            if frozen <= timeout_s:
                return None
            return (f"ros2: the odometry stamps on {topic} do not advance: samples keep "
                    f"arriving, but header.stamp has stayed at {self._last:.3f} s for "
                    f"{frozen:.2f} s (odom_timeout_s {timeout_s:g}); does the base stamp its "
                    f"odometry (a bridge that leaves the stamp 0, a paused /clock)?")


class Ros2VelocityRobot:
    """The VelocityRobot port over ROS 2 ``cmd_vel``, ``odom`` and a ``CompressedImage`` topic.

    ``Ros2VelocityRobot(config)`` is the backend ``config.backend`` names: ``DdsVelocityRobot``
    (Cyclone DDS) or ``ros2_rclpy.RclpyVelocityRobot`` (a ROS 2 node). This class is what they
    share; a backend adds the transport (``_write``, ``cmd_vel_subscribers``, ``_leave``) and
    puts what its subscriptions receive into ``_odom`` and ``_frame``.

    ``command`` and ``stop`` publish one Twist each at once (latest wins; the base's own
    ``cmd_vel_timeout`` stops it when they stop coming); ``odometry`` and ``sense`` return the
    newest sample a listener thread received, never waiting except for the first one (up to
    ``connect_timeout_s`` from construction or from the latest ``reset``). ``odometry().t`` is
    the header stamp, on the base's clock. Stale or never-received odometry or images,
    non-finite odometry, odometry stamps that stop advancing or go backwards, and images that
    do not decode raise ``RobotError`` naming the topic. ``reset`` waits up to
    ``connect_timeout_s`` for fresh odometry, a fresh image and the base's ``cmd_vel``
    subscriber, then commands zero velocity; it does not move the base. Thread-safe;
    ``close()`` (or ``with``) leaves the DDS domain.
    """

    topics: dict[str, str]
    """The topics as this backend names them: ``rt/cmd_vel`` on DDS, ``/cmd_vel`` in ROS 2."""

    def __new__(cls, config: Ros2Config | None = None) -> Ros2VelocityRobot:
        chosen: type[Ros2VelocityRobot] = cls
        if cls is Ros2VelocityRobot:
            if (config or Ros2Config()).backend == "rclpy":
                from livevln.adapters.robots.ros2_rclpy import RclpyVelocityRobot

                chosen = RclpyVelocityRobot
            else:
                chosen = DdsVelocityRobot
        return object.__new__(chosen)

    def __init__(self, config: Ros2Config | None = None) -> None:
        self.config = config = config or Ros2Config()
        self._lock = threading.Lock()  # orders the writes of command() and stop()
        self._closed = False
        self._odom: _Latest[Odometry] = _Latest()
        self._frame: _Latest[tuple[str, bytes]] = _Latest()
        self._stamps = _Stamps()
        self._deadline = time.monotonic() + config.connect_timeout_s  # reset() restarts it
        self.commands = 0
        """Commands published so far (zero-velocity ones included)."""
        self.topics = {"cmd_vel": self._name(config.cmd_vel_topic),
                       "odom": self._name(config.odom_topic)}
        if config.image_topic:
            self.topics["image"] = self._name(config.image_topic)

    # ---- what a backend provides -----------------------------------------------------------

    @staticmethod
    def _name(topic: str) -> str:
        """A ROS 2 topic name as this backend's messages name it."""
        raise NotImplementedError

    def _write(self, v: float, omega: float) -> None:
        """Publish one Twist (a TwistStamped with ``cmd_vel_stamped``), under ``_lock``;
        ``RobotError`` when the transport refuses it."""
        raise NotImplementedError

    def cmd_vel_subscribers(self) -> int:
        """How many subscribers of ``cmd_vel`` with compatible QoS this writer has found."""
        raise NotImplementedError

    def _leave(self) -> None:
        """Delete the transport's endpoints; called once, by ``close``."""
        raise NotImplementedError

    def _incompatible(self) -> tuple[int, str] | None:
        """(count, which policy) of the ``cmd_vel`` subscribers that asked for QoS this writer
        does not offer, or None."""
        return None

    def _network(self) -> str:
        """Where the messages say the base should be: a domain, an interface."""
        return f"DDS domain {self.config.domain_id} (ROS_DOMAIN_ID)"

    # ---- the VelocityRobot port ------------------------------------------------------------

    @property
    def cmd_timeout_s(self) -> float:
        return self.config.cmd_timeout_s

    def reset(self) -> None:
        """Wait for fresh odometry, a fresh image (with a camera) and a subscriber of
        ``cmd_vel``, up to ``connect_timeout_s`` from now, then command zero velocity. A clock
        that went backwards before is accepted as it is now."""
        cfg = self.config
        self._require_open()
        self._deadline = time.monotonic() + cfg.connect_timeout_s
        self._odom.get(self._deadline, cfg.odom_timeout_s)  # fresh odometry: checked below
        self._stamps.forgive()  # after the wait: a restarted base's clock may have started over
        self.odometry()
        if cfg.image_topic:
            self._frame.get(self._deadline, cfg.frame_timeout_s)
            self._image()
        while self.cmd_vel_subscribers() == 0:
            if time.monotonic() >= self._deadline:
                raise RobotError(self._no_subscriber())
            time.sleep(_POLL_S)
        self.stop()

    def command(self, v: float, omega: float) -> None:
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.stop()
            raise ValueError(f"velocity command must be finite, got v={v}, omega={omega}")
        cfg = self.config
        self._publish(min(max(v, -cfg.max_v), cfg.max_v),
                      min(max(omega, -cfg.max_omega), cfg.max_omega))

    def stop(self) -> None:
        self._publish(0.0, 0.0)

    def _fresh(self, listener: Any, what: str, topic: str, timeout_field: str, why: str
               ) -> Any:
        """The newest sample of ``listener``: ``RobotError`` when none ever came, when it is
        older than the config's ``timeout_field``, or when it was faulty."""
        self._require_open()
        got = listener.get(self._deadline)
        if got is None:
            raise RobotError(self._never(what, topic))
        sample, arrived, fault = got
        age = time.monotonic() - arrived
        timeout = getattr(self.config, timeout_field)
        if age > timeout:
            the = "" if what == "odometry" else "the "
            raise RobotError(f"ros2: {the}{what} on {topic} is stale: the latest arrived "
                             f"{age:.2f} s ago ({timeout_field} {timeout:g}); {why}")
        if fault is not None or sample is None:
            raise RobotError(f"ros2: {fault}")
        return sample

    def odometry(self) -> Odometry:
        topic = self.topics["odom"]
        odo: Odometry = self._fresh(self._odom, "odometry", topic, "odom_timeout_s",
                                    "the base or its driver stopped publishing")
        if not all(math.isfinite(getattr(odo, name))
                   for name in ("t", "x", "y", "yaw", "v", "omega")):
            raise RobotError(f"ros2: non-finite odometry on {topic}: {odo}")
        stamps = self._stamps.fault(topic, self.config.odom_timeout_s)
        if stamps is not None:
            raise RobotError(stamps)
        return odo

    def sense(self) -> dict[str, Any]:
        """``{"rgb": HxWx3 uint8, "pose": [x, y, yaw]}`` from the newest image and odometry
        (no ``rgb`` without a camera topic)."""
        frame: dict[str, Any] = {}
        if self.config.image_topic:
            frame["rgb"] = self._image()
        odo = self.odometry()
        frame["pose"] = [odo.x, odo.y, odo.yaw]
        return frame

    # ---- the rest --------------------------------------------------------------------------

    def close(self) -> None:
        """Leave the domain (deletes this adapter's readers and writer, or its node);
        idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._leave()

    def __enter__(self) -> Ros2VelocityRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _publish(self, v: float, omega: float) -> None:
        with self._lock:
            self._require_open()
            self._write(float(v), float(omega))
            self.commands += 1

    def _received(self, latest: _Latest[Any], convert: Callable[[Any], Any], topic: str,
                  sample: Any) -> None:
        """A subscription's newest sample into ``latest`` (the fault, when it cannot be
        read)."""
        try:
            latest.put(convert(sample))
        except Exception as exc:  # a peer's sample that does not deserialise
            latest.put(None, f"a sample on {topic} could not be read "
                             f"({type(exc).__name__}: {exc})")

    def _odometry_of(self, sample: Any) -> Odometry:
        """The listener's conversion of an odometry sample, watching its stamp."""
        odo = odometry_of(sample)
        self._stamps.see(odo.t)
        return odo

    @staticmethod
    def _image_of(sample: Any) -> tuple[str, bytes]:
        return str(sample.format), bytes(sample.data)

    def _require_open(self) -> None:
        if self._closed:
            raise RobotError("ros2: the robot is closed")

    def _image(self) -> np.ndarray:
        from livevln.adapters.transport.codec import jpeg_decode
        from livevln.core.errors import RemoteProtocolError

        topic = self.topics["image"]
        image = self._fresh(self._frame, "image", topic, "frame_timeout_s",
                            "the camera stopped publishing")
        fmt, data = image
        try:
            rgb = jpeg_decode(data)
        except RemoteProtocolError as exc:
            raise RobotError(f"ros2: a corrupt image on {topic} (format {fmt!r}, "
                             f"{len(data)} bytes): {exc}") from None
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
            raise RobotError(f"ros2: the image on {topic} is not HxWx3: {rgb.shape}")
        return rgb

    def _never(self, what: str, topic: str) -> str:
        return (f"ros2: no {what} on {topic} within connect_timeout_s "
                f"{self.config.connect_timeout_s:g} s of starting: is the base publishing on "
                f"{self._network()}, with compatible QoS?")

    def _no_subscriber(self) -> str:
        hint = ""
        with contextlib.suppress(Exception):
            incompatible = self._incompatible()
            if incompatible is not None:
                count, policy = incompatible
                hint = (f"; {count} subscriber(s) asked for QoS this writer does not offer "
                        f"(reliable, volatile, keep-last {DEFAULT_DEPTH}; {policy})")
        kind = "TwistStamped" if self.config.cmd_vel_stamped else "Twist"
        return (f"ros2: nothing subscribes to {self.topics['cmd_vel']} ({kind}) on DDS domain "
                f"{self.config.domain_id} within connect_timeout_s "
                f"{self.config.connect_timeout_s:g} s{hint}: is the base's controller running "
                f"(and does it want {'Twist' if self.config.cmd_vel_stamped else 'TwistStamped'}"
                f" instead: cmd_vel_stamped)?")


class DdsVelocityRobot(Ros2VelocityRobot):
    """``Ros2VelocityRobot`` over Cyclone DDS's Python bindings, with no ROS install: one DDS
    participant with a ``cmd_vel`` writer and listener-driven readers. The topics are the DDS
    names (``rt/cmd_vel``); ``TwistStamped`` is stamped with this computer's clock."""

    def __init__(self, config: Ros2Config | None = None) -> None:
        super().__init__(config)
        config = self.config
        _require_cyclonedds()
        from cyclonedds.core import DDSException
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic

        from livevln.adapters.robots import ros2_msgs as msgs

        self._msgs = msgs
        self._cmd_type: type[IdlStruct] = msgs.TwistStamped_ if config.cmd_vel_stamped \
            else msgs.Twist_
        try:
            self._participant: DomainParticipant = DomainParticipant(config.domain_id)
        except DDSException as exc:
            raise ConfigError(f"ros2: cannot join DDS domain {config.domain_id}: {exc} (is "
                              f"CYCLONEDDS_URI a valid Cyclone DDS configuration?)") from None
        p = self._participant
        try:
            cmd_topic = Topic(p, self.topics["cmd_vel"], self._cmd_type)
            self._writer: DataWriter[Any] = DataWriter(
                p, cmd_topic, qos=qos("reliable", DEFAULT_DEPTH, writer=True))
            self._readers: list[DataReader[Any]] = []
            self._subscribe(Topic(p, self.topics["odom"], msgs.Odometry_), config.odom_qos,
                            DEFAULT_DEPTH, self._odom, self._odometry_of)
            if config.image_topic:
                self._subscribe(Topic(p, self.topics["image"], msgs.CompressedImage_),
                                config.image_qos, SENSOR_DEPTH, self._frame, self._image_of)
        except DDSException as exc:
            self.close()
            raise RobotError(f"ros2: cannot create the DDS topics: {exc}") from None

    @staticmethod
    def _name(topic: str) -> str:
        return dds_topic(topic)

    def _network(self) -> str:
        return f"{super()._network()}, over an interface CYCLONEDDS_URI allows"

    def _subscribe(self, topic: Topic[Any], reliability: str, depth: int,
                   latest: _Latest[Any], convert: Callable[[Any], Any]) -> None:
        """A reader of ``topic`` whose listener puts the newest valid sample into ``latest``
        (or the fault, when a sample does not deserialise)."""
        from cyclonedds.core import Listener
        from cyclonedds.sub import DataReader

        def on_data_available(reader: DataReader[Any]) -> None:
            try:
                samples = reader.take(_TAKE)
            except Exception as exc:  # a peer's sample that does not deserialise
                latest.put(None, f"a sample on {topic.name} could not be read "
                                 f"({type(exc).__name__}: {exc})")
                return
            valid = [s for s in samples if s.sample_info.valid_data]
            if valid:
                self._received(latest, convert, topic.name, valid[-1])

        # The listener is set once the reader is built: given to the constructor, it can fire on
        # a sample of an already matched writer before cyclonedds has finished building the
        # reader (no reader yet, or none of its topic: take() raises AttributeError), a fault at
        # the first reset (one start of benchmarks/ros2_latency.py in eight). What came
        # meanwhile waits in the reader for the next call.
        reader: DataReader[Any] = DataReader(self._participant, topic,
                                             qos=qos(reliability, depth))
        self._readers.append(reader)
        reader.set_listener(Listener(  # type: ignore[no-untyped-call]
            on_data_available=on_data_available))

    def cmd_vel_subscribers(self) -> int:
        with self._lock:
            self._require_open()
            status = self._writer.get_publication_matched_status()  # type: ignore[no-untyped-call]
            return int(status.current_count)

    def _leave(self) -> None:
        participant = getattr(self, "_participant", None)
        if participant is not None:
            participant.__del__()  # dds_delete: the readers' listeners stop before it returns

    def _write(self, v: float, omega: float) -> None:
        from cyclonedds.core import DDSException

        msgs = self._msgs
        twist = msgs.Twist_(msgs.Vector3_(v, 0.0, 0.0), msgs.Vector3_(0.0, 0.0, omega))
        sample: Any = twist
        if self.config.cmd_vel_stamped:
            now = time.time()
            sec = math.floor(now)
            sample = msgs.TwistStamped_(msgs.Header_(
                msgs.Time_(sec, min(int((now - sec) * 1e9), 999_999_999)),
                self.config.cmd_vel_frame_id), twist)
        try:
            self._writer.write(sample)
        except DDSException as exc:
            raise RobotError(f"ros2: publishing on {self.topics['cmd_vel']} failed: "
                             f"{exc}") from None

    def _incompatible(self) -> tuple[int, str] | None:
        status = self._writer.get_offered_incompatible_qos_status()  # type: ignore[no-untyped-call]
        if not status.total_count:
            return None
        return int(status.total_count), f"DDS policy id {status.last_policy_id}"
