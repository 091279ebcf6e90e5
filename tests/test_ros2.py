"""The ROS 2 adapter over real DDS on loopback: the wire names and QoS a ROS 2 node sees, a node in
a second process driven by commands and by velocity units, a SIGKILLed client leaving the base
at rest, and every failure raising RobotError promptly (a dead node, a dead camera, NaN
odometry, a corrupt image, nobody listening on cmd_vel)."""

from __future__ import annotations

import itertools
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, TypeVar, get_args, get_origin, get_type_hints

import pytest
from helpers import hang_guard, loopback_dds, poll

from livevln.adapters.robots.ros2 import (
    ROBOT_EXTRA_HINT,
    Ros2Config,
    Ros2VelocityRobot,
    domain_id_from_env,
)
from livevln.core.errors import ConfigError, RobotError
from livevln.ports.velocity import VelocityLimits, VelocityRobot

T = TypeVar("T")
SCALE = 0.2  # wall seconds per robot second: five robot seconds per wall second
CMD_TIMEOUT = 0.5  # the node's watchdog, robot seconds
CONTROL_PERIOD = 0.1  # 10 Hz of robot time
NODE = "livevln.adapters.robots.ros2_node"
# A domain per test, different in each concurrent run: 12 ids from 100 + 12 * (pid % 10).
_DOMAINS = itertools.count(100 + 12 * (os.getpid() % 10))


def _domain() -> int:
    domain = next(_DOMAINS)
    assert domain <= 219, "out of test domains"  # RTPS ports of higher ids overflow 16 bits
    return domain


@pytest.fixture(autouse=True)
def _guard() -> Iterator[None]:
    """Every test ends within 60 s: a hang is a failure, not a stuck run."""
    yield from hang_guard(60)


@pytest.fixture(scope="module", autouse=True)
def _loopback() -> Iterator[None]:
    """DDS on 127.0.0.1 only, in this process and the nodes it starts (unicast discovery)."""
    yield from loopback_dds()


# ---- configuration and packaging (no DDS) ------------------------------------------------------


@pytest.mark.parametrize(("fields", "message"), [
    ({"odom_timeout_s": 0.0}, "ros2.odom_timeout_s must be > 0"),
    ({"frame_timeout_s": float("nan")}, "ros2.frame_timeout_s must be a finite number"),
    ({"max_v": -1.0}, "ros2.max_v must be > 0"),
    ({"cmd_vel_topic": "cmd vel"}, "ros2.cmd_vel_topic must be a ROS 2 topic name"),
    ({"odom_topic": "/robot//odom"}, "ros2.odom_topic must be a ROS 2 topic name"),
    ({"image_topic": "camera/2d"}, "ros2.image_topic must be a ROS 2 topic name"),
    ({"domain_id": 233}, "ros2.domain_id must be an integer in 0..232"),
    ({"image_qos": "fast"}, "ros2.image_qos must be one of reliable, best_effort"),
])
def test_config_is_checked(fields: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        Ros2Config(**fields)


def test_the_domain_comes_from_ros_domain_id(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Ros2Config().domain_id == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    assert Ros2Config().domain_id == 42 == domain_id_from_env()
    assert Ros2Config(domain_id=7).domain_id == 7
    assert Ros2Config(image_topic="").image_topic == ""  # no camera
    for bad in ("robot", "300"):
        monkeypatch.setenv("ROS_DOMAIN_ID", bad)
        with pytest.raises(ConfigError, match=f"ROS_DOMAIN_ID must be an integer in 0..232, "
                                              f"got '{bad}'"):
            Ros2Config()


def test_the_module_imports_without_cyclonedds_and_says_what_to_install() -> None:
    code = textwrap.dedent("""
        import sys
        sys.modules["cyclonedds"] = None  # as if the robot extra were not installed
        import livevln.adapters.robots.ros2 as ros2
        print(sorted({"mujoco", "numpy", "cyclonedds", "PIL"} & set(sys.modules)))
        try:
            ros2.Ros2VelocityRobot(ros2.Ros2Config())
        except ros2.ConfigError as exc:
            print(exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.splitlines() == ["['cyclonedds']", ROBOT_EXTRA_HINT], out.stderr


# ---- the wire format, byte for byte ---------------------------------------------------------

# The ROS 2 .msg definitions (rosidl), field by field: (name, IDL type).
ROS2_DEFINITIONS = {
    "Time_": [("sec", "int32"), ("nanosec", "uint32")],
    "Header_": [("stamp", "Time_"), ("frame_id", "str")],
    "Vector3_": [("x", "float64"), ("y", "float64"), ("z", "float64")],
    "Twist_": [("linear", "Vector3_"), ("angular", "Vector3_")],
    "TwistStamped_": [("header", "Header_"), ("twist", "Twist_")],
    "Point_": [("x", "float64"), ("y", "float64"), ("z", "float64")],
    "Quaternion_": [("x", "float64"), ("y", "float64"), ("z", "float64"), ("w", "float64")],
    "Pose_": [("position", "Point_"), ("orientation", "Quaternion_")],
    "PoseWithCovariance_": [("pose", "Pose_"), ("covariance", "array[float64, 36]")],
    "TwistWithCovariance_": [("twist", "Twist_"), ("covariance", "array[float64, 36]")],
    "Odometry_": [("header", "Header_"), ("child_frame_id", "str"),
                  ("pose", "PoseWithCovariance_"), ("twist", "TwistWithCovariance_")],
    "CompressedImage_": [("header", "Header_"), ("format", "str"),
                         ("data", "sequence[uint8]")],
}
WIRE_NAMES = {
    "Time_": "builtin_interfaces::msg::dds_::Time_", "Header_": "std_msgs::msg::dds_::Header_",
    "Odometry_": "nav_msgs::msg::dds_::Odometry_",
    "CompressedImage_": "sensor_msgs::msg::dds_::CompressedImage_",
    **{name: f"geometry_msgs::msg::dds_::{name}" for name in (
        "Vector3_", "Twist_", "TwistStamped_", "Point_", "Quaternion_", "Pose_",
        "PoseWithCovariance_", "TwistWithCovariance_")},
}


def _idl_name(annotation: Any) -> str:
    if get_origin(annotation) is Annotated:
        meta = get_args(annotation)[1]
        return meta if isinstance(meta, str) else repr(meta)
    return str(annotation.__name__)


def test_message_types_follow_the_ros2_definitions() -> None:
    pytest.importorskip("cyclonedds")
    from livevln.adapters.robots import ros2_msgs

    for name, fields in ROS2_DEFINITIONS.items():
        cls = getattr(ros2_msgs, name)
        assert ros2_msgs.dds_type_name(cls) == WIRE_NAMES[name]
        hints = get_type_hints(cls, include_extras=True)
        assert [(f, _idl_name(hints[f])) for f in cls.__dataclass_fields__] == fields, name
    assert ros2_msgs.Quaternion_().w == 1.0  # the .msg default


def test_samples_serialise_as_rmw_writes_them() -> None:
    """Plain little-endian CDR (XCDR1, encapsulation 0x0001), with CDR's alignment: what
    rmw_cyclonedds_cpp writes and reads for these messages."""
    pytest.importorskip("cyclonedds")
    import struct

    from livevln.adapters.robots import ros2_msgs as m

    twist = m.Twist_(m.Vector3_(0.25, 0.0, 0.0), m.Vector3_(0.0, 0.0, -0.5))
    assert twist.serialize() == b"\x00\x01\x00\x00" + struct.pack("<6d", 0.25, 0, 0, 0, 0, -0.5)
    image = m.CompressedImage_(m.Header_(m.Time_(3, 7), "cam"), "jpeg", b"\xff\xd8")
    assert image.serialize() == (b"\x00\x01\x00\x00" + struct.pack("<iI", 3, 7)
                                 + struct.pack("<I", 4) + b"cam\x00"
                                 + struct.pack("<I", 5) + b"jpeg\x00" + b"\x00" * 3
                                 + struct.pack("<I", 2) + b"\xff\xd8")
    odom = m.Odometry_(m.Header_(m.Time_(1, 2), "odom"), "base_link")
    raw = odom.serialize()
    # header: 4 + 4 + 4 + "odom\0" = 17, pad to 20; child_frame_id 4 + "base_link\0" = 34,
    # pad to 40 (doubles align to 8 from the payload's start); 7 + 36 doubles of pose and
    # 6 + 36 of twist.
    assert len(raw) == 4 + 40 + 8 * (7 + 36 + 6 + 36)
    assert raw[4 + 20:4 + 34] == struct.pack("<I", 10) + b"base_link\x00"
    assert struct.unpack_from("<d", raw, 4 + 40 + 6 * 8) == (1.0,)  # orientation.w


# ---- a DDS peer in this process that plays the base (for the faults a node cannot make) ------


class FakeBase:
    """A DDS participant that publishes crafted odometry and images and reads cmd_vel, on the
    topics of ``prefix`` (real DDS, local delivery)."""

    def __init__(self, domain: int, prefix: str, cmd_vel: bool = True) -> None:
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from livevln.adapters.robots import ros2_msgs as m
        from livevln.adapters.robots.ros2 import qos

        self.m = m
        self.dp = DomainParticipant(domain)
        self.odom = DataWriter(self.dp, Topic(self.dp, f"rt/{prefix}/odom", m.Odometry_),
                               qos=qos("reliable", 10, writer=True))
        self.image = DataWriter(self.dp, Topic(self.dp, f"rt/{prefix}/image",
                                               m.CompressedImage_),
                                qos=qos("best_effort", 5, writer=True))
        self.cmd = DataReader(self.dp, Topic(self.dp, f"rt/{prefix}/cmd_vel", m.Twist_),
                              qos=qos("reliable", 10)) if cmd_vel else None
        self._streaming = threading.Event()
        self._thread: threading.Thread | None = None
        self._stamp_lock = threading.Lock()
        self._stamp = (2.5, 0.01)  # the streamed odometry's next stamp and its step

    def config(self, prefix: str, **fields: Any) -> Ros2Config:
        topics = {"cmd_vel_topic": f"{prefix}/cmd_vel", "odom_topic": f"{prefix}/odom",
                  "image_topic": f"{prefix}/image"}
        return Ros2Config(**{**topics, "domain_id": self.dp.get_domain_id(), **fields})

    def send_odom(self, x: float = 1.0, t: float = 2.5, v: float = 0.0) -> None:
        m = self.m
        self.odom.write(m.Odometry_(
            m.Header_(m.Time_(math.floor(t), round((t % 1) * 1e9)), "odom"), "base_link",
            m.PoseWithCovariance_(m.Pose_(m.Point_(x, 2.0, 0.0),
                                          m.Quaternion_(0.0, 0.0, math.sin(0.25), math.cos(0.25)))),
            m.TwistWithCovariance_(m.Twist_(m.Vector3_(v, 0, 0), m.Vector3_(0, 0, 0.1)))))

    def send_image(self, data: bytes) -> None:
        self.image.write(self.m.CompressedImage_(format="jpeg", data=data))

    def stream_odom(self, t: float = 2.5, step: float = 0.01) -> None:
        """Odometry at 100 Hz until ``close``, stamped from ``t`` on, ``step`` later each time
        (0: a constant stamp)."""
        self.restamp(t, step)

        def loop() -> None:
            while not self._streaming.wait(0.01):
                with self._stamp_lock:
                    t, step = self._stamp
                    self._stamp = (t + step, step)
                self.send_odom(t=t)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def restamp(self, t: float, step: float = 0.01) -> None:
        """The streamed odometry's next stamp is ``t``, then ``step`` later each time."""
        with self._stamp_lock:
            self._stamp = (t, step)

    def cmd_vel_writers(self) -> int:
        """The writers this base's cmd_vel reader has matched (discovery is two-sided: the
        client's writer can see this reader before this reader knows the writer, and a
        volatile reader drops what came before)."""
        assert self.cmd is not None
        return len(self.cmd.get_matched_publications())

    def twists(self) -> list[tuple[float, float]]:
        assert self.cmd is not None
        return [(s.linear.x, s.angular.z) for s in self.cmd.take(100) if s.sample_info.valid_data]

    def close(self) -> None:
        """Stop streaming and leave the domain; idempotent."""
        if self._streaming.is_set():
            return
        self._streaming.set()
        if self._thread is not None:
            self._thread.join()
        self.dp.__del__()


def _jpeg(width: int = 32, height: int = 24) -> bytes:
    import numpy as np

    from livevln.adapters.transport.codec import jpeg_encode

    rgb = np.zeros((height, width, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    return jpeg_encode(rgb)


def test_the_adapter_reads_odometry_and_images_and_clips_commands_on_the_wire() -> None:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("PIL")
    base = FakeBase(_domain(), "a")
    robot = Ros2VelocityRobot(base.config("a", max_v=0.4, max_omega=1.0, connect_timeout_s=5.0))
    try:
        assert isinstance(robot, VelocityRobot) and robot.cmd_timeout_s == 0.5
        base.stream_odom()
        poll(robot.cmd_vel_subscribers, lambda n: n == 1, 5, "the base's cmd_vel reader")
        base.send_image(_jpeg())
        robot.reset()  # odometry, an image and a subscriber: then zero velocity
        odo = robot.odometry()
        assert odo.t >= 2.5 and (odo.x, odo.y, odo.v, odo.omega) == (1.0, 2.0, 0.0, 0.1)
        assert odo.yaw == pytest.approx(0.5)
        frame = robot.sense()
        assert frame["rgb"].shape == (24, 32, 3) and frame["rgb"].dtype.name == "uint8"
        assert abs(int(frame["rgb"][..., 0].mean()) - 200) <= 3
        assert frame["pose"][:2] == [1.0, 2.0]

        robot.command(0.3, -0.2)
        robot.command(2.0, -5.0)  # clipped to max_v, max_omega
        with pytest.raises(ValueError, match="finite"):
            robot.command(float("nan"), 0.0)  # refused, and the base is told to stop
        wire = poll(base.twists, lambda tw: len(tw) >= 4, 5, "four twists")
        assert wire == [(0.0, 0.0), (0.3, -0.2), (0.4, -1.0), (0.0, 0.0)]
        assert robot.commands == 4
    finally:
        robot.close()
        base.close()
    robot.close()  # idempotent
    with pytest.raises(RobotError, match="closed"):
        robot.stop()


def test_stamped_commands_carry_this_computers_clock() -> None:
    pytest.importorskip("cyclonedds")
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from livevln.adapters.robots import ros2_msgs as m
    from livevln.adapters.robots.ros2 import qos

    base = FakeBase(_domain(), "s")
    reader = DataReader(base.dp, Topic(base.dp, "rt/s/cmd_vel_stamped", m.TwistStamped_),
                        qos=qos("reliable", 10))
    robot = Ros2VelocityRobot(Ros2Config(cmd_vel_topic="s/cmd_vel_stamped", odom_topic="s/odom",
                                         image_topic="", cmd_vel_stamped=True,
                                         domain_id=base.dp.get_domain_id()))
    try:
        poll(robot.cmd_vel_subscribers, lambda n: n == 1, 5, "the stamped reader")
        sent = time.time()
        robot.command(0.2, 0.1)
        got = poll(lambda: [s for s in reader.take(10) if s.sample_info.valid_data],
                    bool, 5, "a TwistStamped")
        sample = got[0]
        assert (sample.twist.linear.x, sample.twist.angular.z) == (0.2, 0.1)
        assert sample.header.frame_id == "base_link"
        assert abs(sample.header.stamp.sec + sample.header.stamp.nanosec * 1e-9 - sent) < 1.0
    finally:
        robot.close()
        base.close()


def test_bad_samples_raise_robot_error_naming_the_topic() -> None:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("PIL")
    base = FakeBase(_domain(), "f")
    robot = Ros2VelocityRobot(base.config("f", odom_timeout_s=0.3, frame_timeout_s=0.3,
                                          connect_timeout_s=1.0))
    try:
        poll(robot.cmd_vel_subscribers, lambda n: n == 1, 5, "discovery")
        base.send_odom(x=float("nan"), t=2.5)
        poll(lambda: robot._odom.count, lambda n: n >= 1, 5, "the NaN odometry")
        with pytest.raises(RobotError, match=r"non-finite odometry on rt/f/odom"):
            robot.odometry()
        base.send_odom(x=3.0, t=2.6)
        odo = poll(_try(robot.odometry), lambda o: o is not None, 5, "good odometry again")
        assert odo is not None and odo.x == 3.0
        # The latest image decides: corrupt, then good, then stale.
        base.send_image(b"\xff\xd8 not really a jpeg")
        poll(lambda: robot._frame.count, lambda n: n >= 1, 5, "the corrupt image")
        with pytest.raises(RobotError, match=r"corrupt image on rt/f/image \(format 'jpeg', "
                                             r"20 bytes\): not a JPEG image"):
            robot.sense()
        base.send_image(_jpeg())
        poll(lambda: robot._frame.count, lambda n: n >= 2, 5, "the good image")
        base.send_odom(t=2.7)
        assert robot.sense()["rgb"].shape == (24, 32, 3)
        time.sleep(0.35)
        started = time.monotonic()
        with pytest.raises(RobotError, match=r"the image on rt/f/image is stale: the latest "
                                             r"arrived 0\.\d\d s ago \(frame_timeout_s 0\.3\)"):
            robot.sense()
        with pytest.raises(RobotError, match=r"odometry on rt/f/odom is stale"):
            robot.odometry()
        assert time.monotonic() - started < 0.1  # staleness is a check, not a wait
    finally:
        robot.close()
        base.close()


def test_a_sample_arriving_while_a_reader_is_built_is_no_fault(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A sample that arrives while cyclonedds builds a reader given a listener runs the listener
    on a reader not yet built: take() raised AttributeError ("'DataReader' object has no
    attribute '_topic'", or no reader at all), a fault at the first reset (one start of
    benchmarks/ros2_latency.py in eight). Here such an arrival is certain: the constructor calls
    the listener first. The adapter sets the listener once the reader is built."""
    pytest.importorskip("cyclonedds")
    import cyclonedds.sub

    from livevln.adapters.robots import ros2 as module

    class EarlySample(cyclonedds.sub.DataReader):  # type: ignore[type-arg]
        def __init__(self, *args: Any, listener: Any = None, **kwargs: Any) -> None:
            if listener is not None:
                listener.on_data_available(self)  # a sample, before the reader is built
            super().__init__(*args, listener=listener, **kwargs)

    faults: list[str] = []  # the next sample replaces a fault: each one is recorded

    class Recorded(module._Latest[Any]):
        def put(self, value: Any, fault: str | None = None) -> None:
            if fault is not None:
                faults.append(fault)
            super().put(value, fault)

    monkeypatch.setattr(cyclonedds.sub, "DataReader", EarlySample)
    monkeypatch.setattr(module, "_Latest", Recorded)
    base = FakeBase(_domain(), "r")
    robot = Ros2VelocityRobot(base.config("r", backend="dds", connect_timeout_s=5.0))
    try:
        base.stream_odom()
        base.send_image(_jpeg())
        poll(robot.cmd_vel_subscribers, lambda n: n == 1, 5, "the base's cmd_vel reader")
        robot.reset()
        assert robot.odometry().x == 1.0
    finally:
        robot.close()
        base.close()
    assert not faults, faults


def _try(read: Callable[[], T]) -> Callable[[], T | None]:
    def attempt() -> T | None:
        try:
            return read()
        except RobotError:
            return None

    return attempt


def _error(read: Callable[[], object]) -> Callable[[], str | None]:
    """``read``'s RobotError as text, or None when it returns."""
    def attempt() -> str | None:
        try:
            read()
        except RobotError as exc:
            return str(exc)
        return None

    return attempt


def test_odometry_whose_stamps_stop_or_go_back_raises_robot_error() -> None:
    """VelocityUnitRobot ends units on the stamps' clock: stamps that never advance (an
    unstamped bridge, a paused /clock) or jump back must not pass as odometry."""
    pytest.importorskip("cyclonedds")
    base = FakeBase(_domain(), "c")
    base.stream_odom(t=0.0, step=0.0)  # a bridge that leaves header.stamp at 0
    robot = Ros2VelocityRobot(base.config("c", image_topic="", odom_timeout_s=0.3))
    try:
        first = poll(_try(robot.odometry), lambda o: o is not None, 5, "the first odometry")
        assert first is not None and first.t == 0.0
        began = time.monotonic()
        error = poll(_error(robot.odometry), lambda e: e is not None, 2.0,
                      "constant stamps to raise")
        elapsed = time.monotonic() - began
        assert error is not None and re.fullmatch(
            r"ros2: the odometry stamps on rt/c/odom do not advance: samples keep arriving, but "
            r"header\.stamp has stayed at 0\.000 s for 0\.3\d s \(odom_timeout_s 0\.3\); does "
            r"the base stamp its odometry \(a bridge that leaves the stamp 0, a paused /clock\)\?",
            error), error
        assert 0.2 <= elapsed <= 0.3 + 0.15, elapsed
        assert robot._odom.count > 20  # samples kept coming: not the stale-odometry fault

        base.restamp(10.0)  # the stamps advance again: good odometry
        odo = poll(_try(robot.odometry), lambda o: o is not None, 5, "advancing stamps")
        assert odo is not None and odo.t >= 10.0

        base.restamp(1.0)  # the clock jumps back, then advances from there
        error = poll(_error(robot.odometry), lambda e: e is not None, 5, "the jump back")
        assert error is not None and re.fullmatch(
            r"ros2: the odometry stamps on rt/c/odom went backwards, from 10\.\d{3} s to "
            r"1\.000 s of the base's clock \(it jumped back: a restarted simulator or "
            r"/clock\?\); reset\(\) accepts the new clock", error), error
        time.sleep(0.05)
        assert _error(robot.odometry)() == error  # kept: this episode's clock is broken
        robot.reset()  # a new episode on the new clock
        odo = robot.odometry()
        assert 1.0 < odo.t < 10.0
    finally:
        robot.close()
        base.close()


def test_reset_waits_connect_timeout_s_again_for_a_restarted_base() -> None:
    """connect_timeout_s counts from each reset(), not from construction: a base restarted
    between episodes gets the same time to come back as at the start."""
    pytest.importorskip("cyclonedds")
    domain = _domain()
    base = FakeBase(domain, "r")
    base.stream_odom()
    robot = Ros2VelocityRobot(base.config("r", image_topic="", odom_timeout_s=0.3,
                                          connect_timeout_s=1.0))
    restarted: list[FakeBase] = []
    try:
        robot.reset()
        base.close()  # the base goes down between episodes ...
        time.sleep(1.1)  # ... past connect_timeout_s from construction

        def restart() -> None:
            time.sleep(0.3)
            again = FakeBase(domain, "r")
            restarted.append(again)
            again.stream_odom(t=0.0)  # its clock starts over

        thread = threading.Thread(target=restart)
        thread.start()
        began = time.monotonic()
        robot.reset()  # waits for the base to come back
        waited = time.monotonic() - began
        thread.join()
        assert 0.25 <= waited < 1.0, waited
        assert 0.0 <= robot.odometry().t < 1.0  # the new clock, accepted by reset()
        assert robot.cmd_vel_subscribers() == 1

        restarted[0].close()  # gone for good: reset() gives up connect_timeout_s later
        time.sleep(0.35)  # its last odometry is stale by now
        began = time.monotonic()
        with pytest.raises(RobotError, match=r"odometry on rt/r/odom is stale"):
            robot.reset()
        assert 0.95 <= time.monotonic() - began < 1.5
    finally:
        robot.close()
        for peer in (base, *restarted):
            peer.close()


def test_nothing_on_the_topics_raises_once_the_connect_timeout_passed() -> None:
    pytest.importorskip("cyclonedds")
    from cyclonedds.core import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from livevln.adapters.robots import ros2_msgs as m

    domain = _domain()
    started = time.monotonic()
    robot = Ros2VelocityRobot(Ros2Config(cmd_vel_topic="n/cmd_vel", odom_topic="n/odom",
                                         image_topic="n/image", domain_id=domain,
                                         connect_timeout_s=0.5))
    try:
        with pytest.raises(RobotError, match=r"no odometry on rt/n/odom within "
                                             r"connect_timeout_s 0\.5 s of starting: is the base "
                                             r"publishing on DDS domain \d+ \(ROS_DOMAIN_ID\)"):
            robot.reset()
        assert 0.45 <= time.monotonic() - started < 1.5
        with pytest.raises(RobotError, match=r"no image on rt/n/image within"):
            robot.sense()
    finally:
        robot.close()

    # Odometry flows, but the only cmd_vel reader wants QoS this writer does not offer.
    base = FakeBase(domain, "q", cmd_vel=False)
    picky = DataReader(base.dp, Topic(base.dp, "rt/q/cmd_vel", m.Twist_),
                       qos=Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal))
    base.stream_odom()
    robot = Ros2VelocityRobot(base.config("q", image_topic="", connect_timeout_s=1.0))
    try:
        with pytest.raises(RobotError, match=r"nothing subscribes to rt/q/cmd_vel \(Twist\) on "
                                             r"DDS domain \d+ within connect_timeout_s 1 s; 1 "
                                             r"subscriber\(s\) asked for QoS this writer does "
                                             r"not offer") as exc:
            robot.reset()
        assert "cmd_vel_stamped" in str(exc.value)
    finally:
        robot.close()
        del picky
        base.close()


# ---- a node in a second process ---------------------------------------------------------------


def _model() -> Any:
    from livevln.adapters.timemodel import load_profile

    return load_profile("navida-g1").require_motion()


def _limit_args(limits: VelocityLimits) -> list[str]:
    return ["--max-v", str(limits.max_v), "--max-omega", str(limits.max_omega),
            "--max-accel", str(limits.max_accel), "--max-alpha", str(limits.max_alpha)]


@pytest.fixture(scope="module")
def node() -> Iterator[tuple[Any, int]]:
    """One node for the tests that only drive it: rendered images, navida-g1's limits."""
    pytest.importorskip("cyclonedds")
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.ros2_node import NodeProcess
    from livevln.adapters.robots.velocity_units import velocity_limits

    domain = _domain()
    process = NodeProcess(["--domain-id", str(domain), "--time-scale", str(SCALE), "--images",
                           *_limit_args(velocity_limits(_model()))])
    yield process, domain
    assert process.stop(sig=signal.SIGINT) == 0, process.stderr()
    assert process.stderr() == ""


def test_the_wire_carries_ros2_topic_and_type_names(node: tuple[Any, int]) -> None:
    from cyclonedds.builtin import (
        BuiltinDataReader,
        BuiltinTopicDcpsPublication,
        BuiltinTopicDcpsSubscription,
    )
    from cyclonedds.core import Policy
    from cyclonedds.domain import DomainParticipant

    process, domain = node
    assert process.ready_line == (f"ready: DDS domain {domain}, subscribing rt/cmd_vel (Twist), "
                                  f"publishing rt/odom, rt/camera/image_raw/compressed")
    robot = Ros2VelocityRobot(Ros2Config(domain_id=domain))
    spy = DomainParticipant(domain)
    try:
        local = {robot._participant.get_guid(), spy.get_guid()}
        pubs = BuiltinDataReader(spy, BuiltinTopicDcpsPublication)
        subs = BuiltinDataReader(spy, BuiltinTopicDcpsSubscription)
        seen: dict[tuple[str, str, str], tuple[str, int]] = {}

        def look() -> dict[tuple[str, str, str], tuple[str, int]]:
            for kind, reader in (("pub", pubs), ("sub", subs)):
                for s in reader.take(100):
                    if getattr(s, "topic_name", None) is None:
                        continue
                    where = "local" if s.participant_key in local else "remote"
                    reliability = s.qos[Policy.Reliability]
                    history = s.qos[Policy.History]
                    seen[(kind, where, s.topic_name)] = (
                        s.type_name + (" reliable" if reliability != Policy.Reliability.BestEffort
                                       else " best_effort"), getattr(history, "depth", -1))
            return seen

        want = {
            ("pub", "remote", "rt/odom"): ("nav_msgs::msg::dds_::Odometry_ reliable", 10),
            ("pub", "remote", "rt/camera/image_raw/compressed"): (
                "sensor_msgs::msg::dds_::CompressedImage_ best_effort", 5),
            ("sub", "remote", "rt/cmd_vel"): ("geometry_msgs::msg::dds_::Twist_ reliable", 10),
            ("pub", "local", "rt/cmd_vel"): ("geometry_msgs::msg::dds_::Twist_ reliable", 10),
            ("sub", "local", "rt/odom"): ("nav_msgs::msg::dds_::Odometry_ best_effort", 10),
        }
        poll(look, lambda s: all(k in s for k in want), 10, "the endpoints")
        assert {k: seen[k] for k in want} == want
        # The node's reader (reliable) matched this writer: the type names agree on both sides.
        poll(robot.cmd_vel_subscribers, lambda n: n == 1, 5, "the node's cmd_vel reader")
    finally:
        robot.close()
        spy.__del__()


def test_commands_move_the_node_robot_and_odometry_and_images_show_it(
        node: tuple[Any, int]) -> None:
    _, domain = node
    with Ros2VelocityRobot(Ros2Config(domain_id=domain)) as robot:
        robot.reset()
        start = robot.odometry()
        frame = robot.sense()
        rgb = frame["rgb"]
        assert rgb.shape == (48, 64, 3) and rgb.dtype.name == "uint8" and rgb.std() > 5
        assert frame["pose"][:2] == pytest.approx([start.x, start.y], abs=0.01)

        def drive(v: float, omega: float, robot_s: float) -> None:
            until = time.monotonic() + robot_s * SCALE
            while time.monotonic() < until:
                robot.command(v, omega)
                time.sleep(CONTROL_PERIOD * SCALE)

        drive(0.3, 0.0, 1.0)
        moving = robot.odometry()
        assert moving.t > start.t + 0.5  # stamps on the robot's clock
        assert (moving.v, moving.omega) == (0.3, 0.0)
        assert math.hypot(moving.x - start.x, moving.y - start.y) > 0.15
        robot.stop()
        rest = poll(robot.odometry, lambda o: o.v == 0.0, 5, "rest after stop")
        drive(0.0, 0.4, 1.0)
        turning = robot.odometry()
        assert turning.omega == 0.4
        assert math.remainder(turning.yaw - rest.yaw, math.tau) > 0.2
        assert (turning.x, turning.y) == (rest.x, rest.y)
        robot.stop()
        poll(robot.odometry, lambda o: o.omega == 0.0, 5, "rest after the turn")


def test_velocity_units_run_over_dds(node: tuple[Any, int]) -> None:
    from livevln.adapters.robots.velocity_units import VelocityUnitRobot
    from livevln.core.units import ActionUnit, Kind
    from livevln.motion.chain import MotionMode

    _, domain = node
    model = _model()
    base = Ros2VelocityRobot(Ros2Config(domain_id=domain, max_v=model.forward.max_velocity,
                                        max_omega=model.turn.max_velocity))
    robot = VelocityUnitRobot(base, model, MotionMode.DISCRETE, time_scale=SCALE)
    try:
        robot.reset()
        start = base.odometry()
        robot.execute(ActionUnit(Kind.FORWARD))
        after = base.odometry()
        moved = math.hypot(after.x - start.x, after.y - start.y)
        assert moved == pytest.approx(0.25, abs=0.04)
        robot.execute(ActionUnit(Kind.TURN_LEFT, 2))
        turned = base.odometry()
        assert math.degrees(math.remainder(turned.yaw - after.yaw, math.tau)) == pytest.approx(
            30.0, abs=3.0)
        assert math.hypot(turned.x - after.x, turned.y - after.y) < 0.01
        assert (turned.v, turned.omega) == (0.0, 0.0)
        print(f"\nunits over DDS: forward {moved:.3f} m, turn "
              f"{math.degrees(math.remainder(turned.yaw - after.yaw, math.tau)):.1f} deg in "
              f"{turned.t - start.t:.2f} robot s, {base.commands} commands")
    finally:
        robot.close()
        base.close()


# ---- a SIGKILLed client leaves the base at rest -----------------------------------------------

CLIENT = textwrap.dedent("""
    import sys, time
    from livevln.adapters.robots.ros2 import Ros2Config, Ros2VelocityRobot

    domain, scale, speed = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    robot = Ros2VelocityRobot(Ros2Config(domain_id=domain, image_topic=""))
    robot.reset()
    print("streaming", flush=True)
    period = 0.1 * scale  # 10 Hz of robot time, in wall seconds
    tick = time.monotonic()
    while True:
        robot.command(speed, 0.0)
        tick = max(tick + period, time.monotonic())
        time.sleep(max(0.0, tick - time.monotonic()))
""")


def test_a_sigkilled_client_leaves_the_robot_at_rest(tmp_path: Path) -> None:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.ros2_node import NodeProcess, read_trace

    speed, limits = 0.4, VelocityLimits()
    domain = _domain()
    trace_path = tmp_path / "trace.jsonl"
    with NodeProcess(["--domain-id", str(domain), "--time-scale", str(SCALE), "--cmd-timeout",
                      str(CMD_TIMEOUT), "--image-hz", "0", "--trace", str(trace_path)]) as node:
        observer = Ros2VelocityRobot(Ros2Config(domain_id=domain, image_topic=""))  # reads only
        client = subprocess.Popen([sys.executable, "-c", CLIENT, str(domain), str(SCALE),
                                   str(speed)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        try:
            assert client.stdout is not None
            assert client.stdout.readline() == "streaming\n", client.stderr
            moving = poll(observer.odometry, lambda o: o.v == speed, 30, "the robot to move")
            poll(observer.odometry, lambda o: o.t >= moving.t + 2 * CMD_TIMEOUT, 30,
                  "a second of streaming")
            client.send_signal(signal.SIGKILL)
            client.wait(timeout=10)
            # Odometry published after the kill (a sample's stamp lags by its period and
            # delivery), read before the watchdog fires.
            time.sleep(CMD_TIMEOUT * SCALE / 2)
            killed = observer.odometry()
            rest = poll(observer.odometry, lambda o: o.v == 0.0 and o.omega == 0.0, 30,
                         "the robot to come to rest")
            poll(lambda: list(read_trace(trace_path)),
                  lambda tr: bool(tr) and tr[-1]["t"] > rest.t + 0.2, 10, "the trace")
        finally:
            if client.poll() is None:
                client.kill()
                client.wait(timeout=10)
            observer.close()
        assert node.stop() == 0 and node.stderr() == "", node.stderr()

    trace = list(read_trace(trace_path))
    last_command = trace[-1]["last_command_t"]
    assert last_command is not None and last_command <= killed.t
    in_motion = [i for i, s in enumerate(trace) if s["v"] != 0.0 or s["omega"] != 0.0]
    assert in_motion and trace[in_motion[-1]]["t"] > last_command  # moving after the last one
    assert all(s["v"] == 0.0 and s["omega"] == 0.0 for s in trace[in_motion[-1] + 1:])
    rest_since = trace[-1]["rest_since"]
    assert rest_since is not None and rest_since > last_command
    # The watchdog fires on the first 10 ms physics step past the timeout; the base then brakes
    # at its emergency deceleration: speed / estop_accel = 0.04 s, inside one control period.
    measured = rest_since - last_command
    braking = speed / limits.estop_accel
    print(f"\nSIGKILL -> rest over DDS: last command at robot t={last_command:.3f} s, at rest at "
          f"t={rest_since:.3f} s: {measured:.3f} robot s (watchdog {CMD_TIMEOUT} + braking "
          f"{braking:.2f}; bound {CMD_TIMEOUT + CONTROL_PERIOD:.2f}); "
          f"{trace[-1]['commands']} commands received")
    assert CMD_TIMEOUT + braking - 0.01 - 1e-9 <= measured <= CMD_TIMEOUT + CONTROL_PERIOD


# ---- a dead camera, then a dead node ----------------------------------------------------------


def test_a_dead_camera_and_a_dead_node_raise_robot_error_promptly() -> None:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.ros2_node import NodeProcess
    from livevln.adapters.robots.velocity_units import VelocityUnitRobot
    from livevln.core.units import ActionUnit, Kind
    from livevln.motion.chain import MotionMode

    domain = _domain()
    with NodeProcess(["--domain-id", str(domain), "--time-scale", str(SCALE),
                      "--image-hz", "0"]) as node:
        assert node.ready_line.endswith("publishing rt/odom")
        started = time.monotonic()
        camera = Ros2VelocityRobot(Ros2Config(domain_id=domain, connect_timeout_s=1.0))
        try:
            with pytest.raises(RobotError, match=r"no image on rt/camera/image_raw/compressed "
                                                 r"within connect_timeout_s 1 s"):
                camera.reset()
            assert time.monotonic() - started < 2.0
            assert camera.odometry().v == 0.0  # odometry flows all the same
        finally:
            camera.close()

        base = Ros2VelocityRobot(Ros2Config(domain_id=domain, image_topic="",
                                            odom_timeout_s=0.5))
        robot = VelocityUnitRobot(base, _model(), MotionMode.DISCRETE, time_scale=SCALE)
        try:
            robot.reset()
            node.kill()
            killed = time.monotonic()
            slowest = 0.0
            while True:
                call = time.monotonic()
                try:
                    base.odometry()
                except RobotError as exc:
                    failed = time.monotonic()
                    error = str(exc)
                    break
                slowest = max(slowest, time.monotonic() - call)
                assert call - killed < 5, "odometry never went stale"
                time.sleep(0.005)
            assert re.fullmatch(r"ros2: odometry on rt/odom is stale: the latest arrived "
                                r"\d\.\d\d s ago \(odom_timeout_s 0\.5\); the base or its driver "
                                r"stopped publishing", error), error
            assert slowest < 0.1
            assert failed - killed <= 0.5 + 0.25
            # A unit issued now fails at once instead of waiting for a base that is gone.
            issued = time.monotonic()
            # (RobotError itself, or the control thread's failure caused by one.)
            with pytest.raises((RobotError, RuntimeError)) as exc_info:
                robot.execute(ActionUnit(Kind.FORWARD))
            assert isinstance(exc_info.value, RobotError) or isinstance(
                exc_info.value.__cause__, RobotError), exc_info.value
            assert time.monotonic() - issued < 1.0
            print(f"\nnode SIGKILLed -> RobotError after {failed - killed:.3f} s (odom_timeout_s "
                  f"0.5); slowest odometry() call {slowest * 1000:.1f} ms; execute() failed "
                  f"after {time.monotonic() - issued:.3f} s")
        finally:
            robot.close()
            base.close()


# ---- the node's command line ------------------------------------------------------------------


def test_node_help_answers_the_questions(capsys: pytest.CaptureFixture[str]) -> None:
    from livevln.adapters.robots.ros2_node import serve_main

    with pytest.raises(SystemExit) as exit_:
        serve_main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for needle in ("--episode", "--time-scale", "--cmd-timeout", "--domain-id", "ROS_DOMAIN_ID",
                   "CYCLONEDDS_URI", "--cmd-vel-topic", "--odom-topic", "--image-topic",
                   "--images", "--image-hz", "--trace", "rest_since", "SIGTERM",
                   "geometry_msgs/msg/Twist", "nav_msgs/msg/Odometry", "keep-last 10"):
        assert needle in out, needle


@pytest.mark.parametrize(("argv", "message"), [
    (["--domain-id", "300"], "--domain-id must be an integer in 0..232"),
    (["--odom-topic", "odom/"], "--odom-topic must be a ROS 2 topic name"),
    (["--time-scale", "0"], "expected a finite number > 0"),
    (["--image-hz", "-1"], "expected a finite number >= 0"),
])
def test_node_bad_arguments_are_refused(capsys: pytest.CaptureFixture[str], argv: list[str],
                                        message: str) -> None:
    from livevln.adapters.robots.ros2_node import serve_main

    with pytest.raises(SystemExit) as exit_:
        serve_main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


# ---- the docs' example, in real time ----------------------------------------------------------


def test_the_docs_example_drives_a_node(capsys: pytest.CaptureFixture[str],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("cyclonedds")
    pytest.importorskip("mujoco")
    from livevln.adapters.robots.ros2_node import NodeProcess
    from livevln.adapters.robots.velocity_units import velocity_limits

    docs = Path(__file__).resolve().parents[1] / "docs" / "ros2.md"
    blocks = re.findall(r"```python[^\n]*\n(.*?)```", docs.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/ros2.md lost its example"
    domain = _domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))  # the example takes the domain from it
    documented = _documented(["python", "-m", NODE])  # the docs' test robot, in this domain
    documented[documented.index("--domain-id") + 1] = str(domain)
    with NodeProcess([*documented, "--time-scale", "1.0",
                      *_limit_args(velocity_limits(_model()))]) as node:
        assert node.ready_line.startswith(f"ready: DDS domain {domain},")
        namespace: dict[str, Any] = {"__name__": "__doc_example__"}
        exec(compile(blocks[0], str(docs), "exec"), namespace)
        assert node.stop() == 0
    start_x, start_y, start_yaw = namespace["frame"]["pose"]
    assert namespace["frame"]["rgb"].shape == (48, 64, 3)
    printed = re.search(r"Odometry\(t=([\d.]+), x=([-\d.e]+), y=([-\d.e]+), yaw=([-\d.e]+)",
                        capsys.readouterr().out)
    assert printed, "the example printed no odometry"
    x, y, yaw = (float(printed.group(i)) for i in (2, 3, 4))
    assert math.hypot(x - start_x, y - start_y) == pytest.approx(0.5, abs=0.05)
    assert math.degrees(math.remainder(yaw - start_yaw, math.tau)) == pytest.approx(15, abs=3)


def _documented(prefix: list[str]) -> list[str]:
    """The arguments of the first command of docs/ros2.md's shell blocks that starts with
    ``prefix`` (continuation lines joined, comments dropped)."""
    docs = Path(__file__).resolve().parents[1] / "docs" / "ros2.md"
    for body in re.findall(r"```sh[^\n]*\n(.*?)```", docs.read_text(), flags=re.S):
        for line in body.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words[:len(prefix)] == prefix:
                return words[len(prefix):]
    raise AssertionError(f"docs/ros2.md has no {' '.join(prefix)} command")


def test_the_docs_run_example_and_test_robot_agree() -> None:
    """docs/ros2.md's `livevln run` example, its Python example and its test robot use one
    domain and the same topics and message type, so that each drives the other as written."""
    run = _documented(["livevln", "run"])
    node = _documented(["python", "-m", NODE])

    def option(args: list[str], name: str, default: str | None = None) -> str | None:
        return args[args.index(name) + 1] if name in args else default

    assert option(run, "--ros2-domain") == option(node, "--domain-id") is not None
    for ours, theirs, default in (("--ros2-cmd-vel", "--cmd-vel-topic", "cmd_vel"),
                                  ("--ros2-odom", "--odom-topic", "odom"),
                                  ("--ros2-image", "--image-topic",
                                   "camera/image_raw/compressed")):
        assert option(run, ours, default) == option(node, theirs, default), ours
    assert ("--ros2-stamped" in run) == ("--cmd-vel-stamped" in node)
    docs = (Path(__file__).resolve().parents[1] / "docs" / "ros2.md").read_text()
    example = re.findall(r"```python[^\n]*\n(.*?)```", docs, flags=re.S)[0]
    assert f'cmd_vel_topic="{option(run, "--ros2-cmd-vel")}"' in example
    assert ("cmd_vel_stamped=True" in example) == ("--ros2-stamped" in run)
    assert f"ROS_DOMAIN_ID={option(run, '--ros2-domain')}" in docs
