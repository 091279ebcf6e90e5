"""Ros2VelocityRobot in another interpreter, driven over stdin/stdout: the tests run under the
main venv, which has no rclpy, and drive the rclpy backend (and the dds one, the same way) in the
ROS 2 venv (``LIVEVLN_ROS2_VENV``) with this script.

One JSON request per line on stdin, one JSON answer per line on stdout:

- ``{"op": "open", "config": {Ros2Config fields}}``: a new robot, answered ``{"ok": ID}``;
- ``{"op": "call", "id": ID, "name": METHOD, "args": [...]}``: ``reset``, ``odometry``,
  ``sense``, ``command``, ``stop``, ``cmd_vel_subscribers``, ``close``;
- ``{"op": "get", "id": ID, "name": NAME}``: ``commands``, ``topics``, ``type``,
  ``odom_count``, ``frame_count`` (samples received), ``parameters`` (the rclpy node's),
  ``clock`` (the node's clock now, seconds), ``qos`` (the rclpy endpoints' own profiles).

An answer is ``{"ok": VALUE, "elapsed": S}`` or ``{"raise": "RobotError" | "ValueError" |
"ConfigError", "message": TEXT, "elapsed": S}``, ``elapsed`` the call's wall time here.
``sense`` answers ``{"pose": [...], "rgb": [H, W, 3], "red": MEAN}`` rather than the pixels.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Any

# The middleware is picked when rclpy first loads rmw: Fast DDS, Jazzy's default, by name.
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

from livevln.adapters.robots.ros2 import Ros2Config, Ros2VelocityRobot
from livevln.core.errors import ConfigError, RobotError


def _value(name: str, value: Any) -> Any:
    if name == "odometry":
        return dataclasses.asdict(value)
    if name == "sense":
        out: dict[str, Any] = {"pose": value["pose"]}
        if "rgb" in value:
            out["rgb"] = list(value["rgb"].shape)
            out["red"] = float(value["rgb"][..., 0].mean())
        return out
    return value


def _get(robot: Ros2VelocityRobot, name: str) -> Any:
    if name == "commands":
        return robot.commands
    if name == "topics":
        return robot.topics
    if name == "type":
        return type(robot).__name__
    if name == "odom_count":
        return robot._odom.count
    if name == "frame_count":
        return robot._frame.count
    node = robot.node  # type: ignore[attr-defined]  # the rclpy backend's
    if name == "parameters":
        return {p.name: p.value for p in node._parameters.values()}
    if name == "clock":
        return node.get_clock().now().nanoseconds * 1e-9
    if name == "qos":
        pub = robot._publisher  # type: ignore[attr-defined]
        subs = {s.topic_name: s.qos_profile for s in node.subscriptions}
        profiles = {robot.topics["cmd_vel"]: pub.qos_profile, **subs}
        return {topic: {"reliability": q.reliability.name, "durability": q.durability.name,
                        "history": q.history.name, "depth": q.depth}
                for topic, q in profiles.items()}
    raise KeyError(name)


def main() -> int:
    robots: dict[int, Ros2VelocityRobot] = {}
    print(json.dumps({"ready": os.environ["RMW_IMPLEMENTATION"]}), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        started = time.monotonic()
        try:
            if request["op"] == "open":
                robot = Ros2VelocityRobot(Ros2Config(**request["config"]))
                robots[id(robot)] = robot
                value: Any = id(robot)
            elif request["op"] == "call":
                name = request["name"]
                value = _value(name, getattr(robots[request["id"]], name)(*request["args"]))
            else:
                value = _get(robots[request["id"]], request["name"])
            answer: dict[str, Any] = {"ok": value}
        except (RobotError, ValueError, ConfigError) as exc:
            answer = {"raise": type(exc).__name__, "message": str(exc)}
        answer["elapsed"] = time.monotonic() - started
        print(json.dumps(answer), flush=True)
    for robot in robots.values():
        robot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
