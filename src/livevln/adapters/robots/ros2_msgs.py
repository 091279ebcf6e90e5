"""The ROS 2 messages a velocity base speaks, as Cyclone DDS IDL types with ROS 2's wire names.

rmw_cyclonedds_cpp (and rmw_fastrtps) put a ROS 2 message ``pkg/msg/Name`` on the wire as the DDS
type ``pkg::msg::dds_::Name_``, serialised as plain CDR (XCDR1, no extensibility headers). These
dataclasses carry exactly those names, and their fields follow the ``.msg`` definitions in order
and in type (``float64`` is a double, ``uint8[]`` a ``sequence<uint8>``, ``float64[36]`` a
``double[36]``), so a ROS 2 node reads what they write and the other way round, with no ROS
install. This module needs ``cyclonedds`` (the ``robot`` extra); ``ros2`` imports it lazily.

No ``from __future__ import annotations`` here: cyclonedds reads the field annotations as live
types, and does not resolve builtins such as ``str`` from strings.
"""

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32

# What ``array[float64, 36]`` and ``sequence[uint8]`` expand to, spelt so that mypy reads them
# without the cyclonedds plugin.
Covariance = Annotated[Sequence[float64], array(float64, 36)]
Bytes = Annotated[Sequence[uint8], sequence(uint8)]


def _zeros36() -> list[float]:
    return [0.0] * 36


# ---- builtin_interfaces, std_msgs ------------------------------------------------------------


@dataclass
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    """builtin_interfaces/msg/Time: ``int32 sec``, ``uint32 nanosec``."""

    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    """std_msgs/msg/Header: ``builtin_interfaces/Time stamp``, ``string frame_id``."""

    stamp: Time_ = field(default_factory=Time_)
    frame_id: str = ""


# ---- geometry_msgs ---------------------------------------------------------------------------


@dataclass
class Vector3_(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    """geometry_msgs/msg/Vector3: ``float64 x, y, z``."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Twist_(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    """geometry_msgs/msg/Twist: ``Vector3 linear`` (m/s), ``Vector3 angular`` (rad/s)."""

    linear: Vector3_ = field(default_factory=Vector3_)
    angular: Vector3_ = field(default_factory=Vector3_)


@dataclass
class TwistStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    """geometry_msgs/msg/TwistStamped: ``std_msgs/Header header``, ``Twist twist`` (what
    diff_drive_controller reads on ``~/cmd_vel``: on Humble and Iron by default,
    ``use_stamped_vel: true``, a plain Twist on ``~/cmd_vel_unstamped`` only with
    ``use_stamped_vel: false``; on Jazzy always)."""

    header: Header_ = field(default_factory=Header_)
    twist: Twist_ = field(default_factory=Twist_)


@dataclass
class Point_(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    """geometry_msgs/msg/Point: ``float64 x, y, z``."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion_(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    """geometry_msgs/msg/Quaternion: ``float64 x, y, z, w`` (``w`` defaults to 1)."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose_(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    """geometry_msgs/msg/Pose: ``Point position``, ``Quaternion orientation``."""

    position: Point_ = field(default_factory=Point_)
    orientation: Quaternion_ = field(default_factory=Quaternion_)


@dataclass
class PoseWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    """geometry_msgs/msg/PoseWithCovariance: ``Pose pose``, ``float64[36] covariance``."""

    pose: Pose_ = field(default_factory=Pose_)
    covariance: Covariance = field(default_factory=_zeros36)


@dataclass
class TwistWithCovariance_(IdlStruct,
                           typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    """geometry_msgs/msg/TwistWithCovariance: ``Twist twist``, ``float64[36] covariance``."""

    twist: Twist_ = field(default_factory=Twist_)
    covariance: Covariance = field(default_factory=_zeros36)


# ---- nav_msgs, sensor_msgs -------------------------------------------------------------------


@dataclass
class Odometry_(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    """nav_msgs/msg/Odometry: ``std_msgs/Header header``, ``string child_frame_id``,
    ``PoseWithCovariance pose`` (in ``header.frame_id``), ``TwistWithCovariance twist`` (in
    ``child_frame_id``: ``linear.x`` is the forward speed, ``angular.z`` the yaw rate)."""

    header: Header_ = field(default_factory=Header_)
    child_frame_id: str = ""
    pose: PoseWithCovariance_ = field(default_factory=PoseWithCovariance_)
    twist: TwistWithCovariance_ = field(default_factory=TwistWithCovariance_)


@dataclass
class CompressedImage_(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    """sensor_msgs/msg/CompressedImage: ``std_msgs/Header header``, ``string format`` ("jpeg",
    "png", or image_transport's "bgr8; jpeg compressed bgr8"), ``uint8[] data``."""

    header: Header_ = field(default_factory=Header_)
    format: str = ""
    data: Bytes = field(default_factory=list)


ROS_TYPE_NAMES: dict[type[IdlStruct], str] = {
    Twist_: "geometry_msgs/msg/Twist",
    TwistStamped_: "geometry_msgs/msg/TwistStamped",
    Odometry_: "nav_msgs/msg/Odometry",
    CompressedImage_: "sensor_msgs/msg/CompressedImage",
}
"""The ROS 2 name (as ``ros2 topic info`` prints it) of each type a topic carries."""


def dds_type_name(message: type[IdlStruct]) -> str:
    """The DDS type name on the wire, e.g. ``geometry_msgs::msg::dds_::Twist_``."""
    return str(message.__idl_typename__).replace(".", "::")
