"""``rosgraph_msgs/msg/Clock`` as a Cyclone DDS type, for a test that drives a node's ``/clock``.

No ``from __future__ import annotations`` here: cyclonedds reads the field annotations as live
types (as in ``livevln.adapters.robots.ros2_msgs``).
"""

from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct

from livevln.adapters.robots.ros2_msgs import Time_


@dataclass
class Clock_(IdlStruct, typename="rosgraph_msgs::msg::dds_::Clock_"):
    """rosgraph_msgs/msg/Clock: ``builtin_interfaces/Time clock``."""

    clock: Time_ = field(default_factory=Time_)
