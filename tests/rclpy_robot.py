"""A real ROS 2 robot for the tests: an rclpy node on Fast DDS (rmw_fastrtps_cpp), run with the
ROS 2 venv's Python (``.venv-ros2/bin/python tests/rclpy_robot.py --help``).

It subscribes ``cmd_vel`` (``geometry_msgs/msg/Twist``, ``TwistStamped`` with ``--stamped``;
reliable, volatile, keep-last 10), integrates a unicycle from the latest command, publishes
``nav_msgs/msg/Odometry`` on ``odom`` (reliable, keep-last 10, stamped with its clock) and a
64x48 JPEG ``sensor_msgs/msg/CompressedImage`` on ``camera/image_raw/compressed`` (the
sensor-data profile: best effort, keep-last 5). A watchdog zeroes the velocity when no command
came for ``--cmd-timeout`` robot seconds. Robot time runs at 1/``--time-scale`` of the wall clock
from the node's clock at start; rates and the timeout are in robot time.

It prints one line starting with ``ready`` once it publishes, and on SIGTERM or SIGINT exits 0
after printing ``report: {json}`` (also written to ``--report PATH`` every half second): the
commands received and refused, the path length, what it published, and what the ROS 2 graph
API (``get_publishers_info_by_topic``, ``get_subscriptions_info_by_topic``,
``get_node_names_and_namespaces``) showed of every endpoint on its topics while it ran.
"""

from __future__ import annotations

import argparse
import array
import io
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

READY = "ready"
GRAPH_PERIOD_S = 0.5  # wall seconds between graph snapshots and report writes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rclpy_robot.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS domain (default: ROS_DOMAIN_ID, else 0)")
    parser.add_argument("--node-name", default="rclpy_robot")
    parser.add_argument("--cmd-vel-topic", default="cmd_vel")
    parser.add_argument("--stamped", action="store_true",
                        help="subscribe geometry_msgs/msg/TwistStamped instead of Twist")
    parser.add_argument("--odom-topic", default="odom")
    parser.add_argument("--image-topic", default="camera/image_raw/compressed")
    parser.add_argument("--odom-hz", type=float, default=20.0, help="per robot second")
    parser.add_argument("--image-hz", type=float, default=5.0,
                        help="per robot second; 0: no camera")
    parser.add_argument("--cmd-timeout", type=float, default=0.5, help="robot seconds")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="wall seconds per robot second")
    parser.add_argument("--max-v", type=float, default=1.0, help="commands clipped to this")
    parser.add_argument("--max-omega", type=float, default=2.0)
    parser.add_argument("--report", type=Path, default=None, metavar="PATH")
    return parser


def _jpeg(frame: int) -> bytes:
    """A 64x48 picture that changes with every frame (a gradient and a moving bar), as JPEG."""
    import numpy as np
    from PIL import Image

    rgb = np.zeros((48, 64, 3), dtype=np.uint8)
    rgb[..., 0] = np.linspace(0, 255, 64, dtype=np.uint8)[None, :]
    rgb[..., 1] = np.linspace(0, 255, 48, dtype=np.uint8)[:, None]
    column = (frame * 4) % 64
    rgb[:, column:column + 4, 2] = 255
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="JPEG", quality=90)
    return out.getvalue()


def _qos_of(info: Any) -> dict[str, Any]:
    qos = info.qos_profile
    return {"reliability": qos.reliability.name, "durability": qos.durability.name,
            "history": qos.history.name, "depth": int(qos.depth)}


class Robot:
    """The node: a unicycle behind cmd_vel, odometry and a camera, and what it saw."""

    def __init__(self, args: argparse.Namespace) -> None:
        import rclpy
        from geometry_msgs.msg import Twist, TwistStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, qos_profile_sensor_data
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import CompressedImage

        self.args = args
        self.scale = float(args.time_scale)
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=args.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(args.node_name, context=self.context)
        self.msgs = {"Odometry": Odometry, "CompressedImage": CompressedImage}
        self.lock = threading.Lock()
        self.t0 = self.node.get_clock().now().nanoseconds * 1e-9
        self.m0 = time.monotonic()
        self.t_last = self.t0
        self.x = self.y = self.yaw = 0.0
        self.v = self.omega = 0.0
        self.command_v = self.command_omega = 0.0
        self.last_command_t: float | None = None
        self.stopped_by_watchdog = 0
        self.commands = 0
        self.refused = 0
        self.path_length = 0.0
        self.max_speed = 0.0
        self.odom_published = 0
        self.images_published = 0
        self.stamp_lags: list[float] = []  # TwistStamped: receipt - header.stamp (ROS time)
        self.endpoints: dict[str, dict[str, Any]] = {}
        self.nodes: set[str] = set()
        self.cmd_type = TwistStamped if args.stamped else Twist
        self.node.create_subscription(self.cmd_type, args.cmd_vel_topic, self.on_cmd_vel,
                                      QoSProfile(depth=10))
        self.odom_pub = self.node.create_publisher(Odometry, args.odom_topic, QoSProfile(depth=10))
        self.image_pub = (self.node.create_publisher(CompressedImage, args.image_topic,
                                                     qos_profile_sensor_data)
                          if args.image_hz > 0 else None)
        self.topics = [self.node.resolve_topic_name(name) for name in
                       (args.cmd_vel_topic, args.odom_topic,
                        *((args.image_topic,) if self.image_pub is not None else ()))]
        self.node.create_timer(self.scale / args.odom_hz, self.publish_odometry)
        if self.image_pub is not None:
            self.node.create_timer(self.scale / args.image_hz, self.publish_image)
        self.node.create_timer(GRAPH_PERIOD_S, self.look_at_graph)

    def now(self) -> float:
        """Robot time: the node's clock at start, then 1/time_scale of the wall clock."""
        return self.t0 + (time.monotonic() - self.m0) / self.scale

    def on_cmd_vel(self, msg: Any) -> None:
        now = self.now()
        twist = msg.twist if self.args.stamped else msg
        if self.args.stamped:
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            self.stamp_lags.append(self.node.get_clock().now().nanoseconds * 1e-9 - stamp)
        v, omega = float(twist.linear.x), float(twist.angular.z)
        with self.lock:
            self.advance(now)
            if not (math.isfinite(v) and math.isfinite(omega)):
                self.refused += 1
                self.command_v = self.command_omega = self.v = self.omega = 0.0
                return
            self.commands += 1
            self.last_command_t = now
            self.command_v = min(max(v, -self.args.max_v), self.args.max_v)
            self.command_omega = min(max(omega, -self.args.max_omega), self.args.max_omega)
            self.v, self.omega = self.command_v, self.command_omega

    def advance(self, now: float) -> None:
        """Integrate the unicycle to ``now`` (robot seconds), the watchdog first."""
        if (self.last_command_t is not None and (self.v or self.omega)
                and now - self.last_command_t > self.args.cmd_timeout):
            # The velocity was constant since the timeout: integrate to it, then rest.
            self._integrate(self.last_command_t + self.args.cmd_timeout)
            self.v = self.omega = 0.0
            self.stopped_by_watchdog += 1
        self._integrate(now)

    def _integrate(self, until: float) -> None:
        dt = until - self.t_last
        if dt <= 0:
            return
        if abs(self.omega) < 1e-9:
            dx, dy = self.v * dt * math.cos(self.yaw), self.v * dt * math.sin(self.yaw)
        else:  # the exact arc
            yaw = self.yaw + self.omega * dt
            r = self.v / self.omega
            dx, dy = r * (math.sin(yaw) - math.sin(self.yaw)), r * (math.cos(self.yaw)
                                                                   - math.cos(yaw))
        self.x += dx
        self.y += dy
        self.yaw = math.remainder(self.yaw + self.omega * dt, math.tau)
        self.path_length += abs(self.v) * dt
        self.max_speed = max(self.max_speed, abs(self.v))
        self.t_last = until

    def publish_odometry(self) -> None:
        now = self.now()
        with self.lock:
            self.advance(now)
            x, y, yaw, v, omega = self.x, self.y, self.yaw, self.v, self.omega
        msg = self.msgs["Odometry"]()
        sec = math.floor(now)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, min(int((now - sec) * 1e9),
                                                                  999_999_999)
        msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
        msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
        msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = (math.sin(yaw / 2),
                                                                    math.cos(yaw / 2))
        msg.twist.twist.linear.x, msg.twist.twist.angular.z = v, omega
        self.odom_pub.publish(msg)
        self.odom_published += 1

    def publish_image(self) -> None:
        assert self.image_pub is not None
        now = self.now()
        msg = self.msgs["CompressedImage"]()
        sec = math.floor(now)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, min(int((now - sec) * 1e9),
                                                                  999_999_999)
        msg.header.frame_id, msg.format = "camera", "jpeg"
        msg.data = array.array("B", _jpeg(self.images_published))
        self.image_pub.publish(msg)
        self.images_published += 1

    def look_at_graph(self) -> None:
        """Every endpoint on this robot's topics, as `ros2 topic info -v` would list it."""
        node = self.node
        for name, namespace in node.get_node_names_and_namespaces():
            self.nodes.add(namespace.rstrip("/") + "/" + name)
        for topic in self.topics:
            for kind, infos in (("publisher", node.get_publishers_info_by_topic(topic)),
                                ("subscription", node.get_subscriptions_info_by_topic(topic))):
                for info in infos:
                    entry = {"topic": topic, "kind": kind, "node": info.node_name,
                             "namespace": info.node_namespace, "type": info.topic_type,
                             "type_hash": str(info.topic_type_hash), **_qos_of(info)}
                    key = "|".join(str(entry[k]) for k in ("topic", "kind", "node", "type"))
                    self.endpoints[key] = entry
        self.write_report()

    def report(self) -> dict[str, Any]:
        with self.lock:
            self.advance(self.now())
            lags = sorted(self.stamp_lags)
            return {
                "node": self.node.get_fully_qualified_name(), "stamped": bool(self.args.stamped),
                "commands": self.commands, "refused": self.refused,
                "path_length": self.path_length, "max_speed": self.max_speed,
                "pose": [self.x, self.y, self.yaw], "velocity": [self.v, self.omega],
                "watchdog_stops": self.stopped_by_watchdog,
                "last_command_t": self.last_command_t, "t": self.now(), "t0": self.t0,
                "odom_published": self.odom_published,
                "images_published": self.images_published,
                "stamp_lag_s": {"n": len(lags), "max": lags[-1] if lags else None,
                                "median": lags[len(lags) // 2] if lags else None},
                "nodes": sorted(self.nodes), "endpoints": sorted(
                    self.endpoints.values(), key=lambda e: (e["topic"], e["kind"], e["node"])),
                "rmw": os.environ.get("RMW_IMPLEMENTATION", ""),
            }

    def write_report(self) -> None:
        if self.args.report is None:
            return
        tmp = self.args.report.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.report()))
        os.replace(tmp, self.args.report)

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # The middleware is picked when rclpy first loads rmw; Fast DDS is the Jazzy default, named
    # here so that the robot stays on another vendor than the Cyclone DDS client.
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    from rclpy.executors import SingleThreadedExecutor

    stopping = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stopping.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    robot = Robot(args)
    executor = SingleThreadedExecutor(context=robot.context)
    executor.add_node(robot.node)
    try:
        while robot.odom_published == 0:
            executor.spin_once(timeout_sec=0.1)
        image = f", {robot.topics[2]}" if robot.image_pub is not None else ""
        print(f"{READY}: ROS domain {robot.context.get_domain_id()}, "
              f"{os.environ['RMW_IMPLEMENTATION']}, node {robot.node.get_fully_qualified_name()}"
              f", subscribing {robot.topics[0]} ({robot.cmd_type.__name__}), publishing "
              f"{robot.topics[1]}{image}", flush=True)
        while not stopping.is_set():
            executor.spin_once(timeout_sec=0.05)
        robot.look_at_graph()
        print("report: " + json.dumps(robot.report()), flush=True)
    finally:
        executor.shutdown()
        robot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
