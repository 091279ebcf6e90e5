"""The ROS 2 adapter as a real ROS 2 node: ``Ros2VelocityRobot`` over rclpy.

``RclpyVelocityRobot`` is a node (``Ros2Config.node_name``, ``livevln`` by default, in the root
namespace) in a context of its own, on ``Ros2Config.domain_id``, spun by an executor thread of its
own: ``ros2 node list`` lists it, ``ros2 param list`` shows its configuration as read-only
parameters, and ``use_sim_time`` (a parameter of every node) puts its clock, which stamps
``TwistStamped``, on ``/clock``. It publishes and subscribes the same topics, types and QoS as
the dds backend and shares its logic (``ros2.Ros2VelocityRobot``); only the transport is
rclpy's, so the middleware is whatever the rclpy install loads (``RMW_IMPLEMENTATION``; Fast
DDS, ``rmw_fastrtps_cpp``, for ROS 2 Jazzy's PyPI wheels, the ``ros2`` extra).

rclpy is imported when a robot is built (``importlib``: no stubs, so ``Any`` here), so that this
module imports without it. rclpy's signal handlers are not installed: Ctrl-C stays the CLI's.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from typing import Any

from livevln.adapters.robots.ros2 import (
    DEFAULT_DEPTH,
    ROS2_EXTRA_HINT,
    SENSOR_DEPTH,
    Ros2Config,
    Ros2VelocityRobot,
    _Latest,
    rclpy_import_error,
)
from livevln.core.errors import ConfigError, RobotError

SPIN_S = 0.05  # the executor thread looks for its stop this often (seconds)
JOIN_S = 5.0  # close() waits this long for the executor thread
PARAMETERS = ("cmd_vel_topic", "odom_topic", "image_topic", "odom_qos", "image_qos",
              "cmd_vel_stamped", "cmd_vel_frame_id", "max_v", "max_omega", "cmd_timeout_s",
              "odom_timeout_s", "frame_timeout_s", "connect_timeout_s")
"""The ``Ros2Config`` fields the node declares as read-only parameters (``domain_id`` is its
context's, ``use_sim_time`` rclpy's own)."""


def _module(name: str) -> Any:
    return importlib.import_module(name)


def rmw_implementation() -> str:
    """The middleware rclpy loads here (``RMW_IMPLEMENTATION``, else the install's default)."""
    return str(_module("rclpy.utilities").get_rmw_implementation_identifier())


class RclpyVelocityRobot(Ros2VelocityRobot):
    """``Ros2VelocityRobot`` as a ROS 2 node through rclpy (see the module's docstring). The
    topics are ROS 2 names (``/cmd_vel``); ``close()`` stops the executor thread, destroys the
    node and shuts its context down."""

    def __init__(self, config: Ros2Config | None = None) -> None:
        super().__init__(config)
        config = self.config
        error = rclpy_import_error()
        if error is not None:
            raise ConfigError(f"ros2: the rclpy backend needs rclpy, which {error}: "
                              f"{ROS2_EXTRA_HINT}")
        rclpy = _module("rclpy")
        qos = _module("rclpy.qos")
        self._qos = qos
        self._incompatible_seen: tuple[int, str] | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._executor: Any = None
        self._node: Any = None
        self._context: Any = rclpy.Context()
        try:
            rclpy.init(args=[], context=self._context, domain_id=config.domain_id,
                       signal_handler_options=_module("rclpy.signals").SignalHandlerOptions.NO)
        except Exception as exc:  # RCLError: no such middleware, a bad discovery setting
            raise ConfigError(f"ros2: rclpy cannot start on ROS domain {config.domain_id}: "
                              f"{exc} (is RMW_IMPLEMENTATION an installed middleware?)") from None
        try:
            self._rmw = rmw_implementation()
            self._build()
        except Exception as exc:
            self.close()
            raise RobotError(f"ros2: cannot create the ROS 2 node {config.node_name!r}: "
                             f"{type(exc).__name__}: {exc}") from None

    def _build(self) -> None:
        config = self.config
        node_mod = _module("rclpy.node")
        parameter = _module("rclpy.parameter").Parameter
        descriptor = _module("rcl_interfaces.msg").ParameterDescriptor
        events = _module("rclpy.event_handler")
        geometry = _module("geometry_msgs.msg")
        self._msgs = geometry
        node = self._node = node_mod.Node(
            config.node_name, context=self._context,
            parameter_overrides=[parameter("use_sim_time", value=config.use_sim_time)])
        for name in PARAMETERS:
            node.declare_parameter(name, getattr(config, name),
                                   descriptor(read_only=True, description=f"Ros2Config.{name}"))
        self._cmd_type = geometry.TwistStamped if config.cmd_vel_stamped else geometry.Twist
        self._publisher = node.create_publisher(
            self._cmd_type, self.topics["cmd_vel"], self._profile("reliable", DEFAULT_DEPTH),
            event_callbacks=events.PublisherEventCallbacks(incompatible_qos=self._on_incompatible))
        self._subscribe(_module("nav_msgs.msg").Odometry, "odom", config.odom_qos,
                        DEFAULT_DEPTH, self._odom, self._odometry_of)
        if config.image_topic:
            self._subscribe(_module("sensor_msgs.msg").CompressedImage, "image",
                            config.image_qos, SENSOR_DEPTH, self._frame, self._image_of)
        self._executor = _module("rclpy.executors").SingleThreadedExecutor(context=self._context)
        self._executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, name=f"ros2-{config.node_name}",
                                        daemon=True)
        self._thread.start()

    def _profile(self, reliability: str, depth: int) -> Any:
        """A ROS 2 QoS profile: ``reliability``, volatile, keep-last ``depth``."""
        qos = self._qos
        return qos.QoSProfile(
            history=qos.HistoryPolicy.KEEP_LAST, depth=depth,
            reliability=(qos.ReliabilityPolicy.RELIABLE if reliability == "reliable"
                         else qos.ReliabilityPolicy.BEST_EFFORT),
            durability=qos.DurabilityPolicy.VOLATILE)

    def _subscribe(self, msg_type: Any, key: str, reliability: str, depth: int,
                   latest: _Latest[Any], convert: Callable[[Any], Any]) -> None:
        topic = self.topics[key]
        self._node.create_subscription(
            msg_type, topic, lambda msg: self._received(latest, convert, topic, msg),
            self._profile(reliability, depth))

    def _spin(self) -> None:
        while not self._stopping.is_set():
            try:
                self._executor.spin_once(timeout_sec=SPIN_S)
            except Exception:  # the context was shut down under it: nothing more to spin
                if not self._stopping.is_set():
                    self._odom.put(None, "the ROS 2 node stopped spinning")
                return

    def _on_incompatible(self, event: Any) -> None:
        kind = str(getattr(event.last_policy_kind, "name", event.last_policy_kind))
        self._incompatible_seen = (int(event.total_count),
                                   f"policy {kind.removeprefix('RMW_QOS_POLICY_')}")

    # ---- the backend's part of Ros2VelocityRobot -------------------------------------------

    @staticmethod
    def _name(topic: str) -> str:
        return "/" + topic.lstrip("/")  # the node is in the root namespace

    def _network(self) -> str:
        return (f"{super()._network()}, through {self._rmw} (RMW_IMPLEMENTATION) within "
                f"ROS_AUTOMATIC_DISCOVERY_RANGE")

    def _write(self, v: float, omega: float) -> None:
        geometry = self._msgs
        twist = geometry.Twist()
        twist.linear.x, twist.angular.z = v, omega
        msg = twist
        if self.config.cmd_vel_stamped:
            msg = geometry.TwistStamped()
            msg.header.stamp = self._node.get_clock().now().to_msg()  # ROS time: use_sim_time
            msg.header.frame_id = self.config.cmd_vel_frame_id
            msg.twist = twist
        try:
            self._publisher.publish(msg)
        except Exception as exc:  # RCLError: the context went down
            raise RobotError(f"ros2: publishing on {self.topics['cmd_vel']} failed: "
                             f"{exc}") from None

    def cmd_vel_subscribers(self) -> int:
        with self._lock:
            self._require_open()
            return int(self._publisher.get_subscription_count())

    def _incompatible(self) -> tuple[int, str] | None:
        return self._incompatible_seen

    def _leave(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(JOIN_S)
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=JOIN_S)
        if self._node is not None:
            self._node.destroy_node()
        self._context.try_shutdown()

    @property
    def node(self) -> Any:
        """The rclpy node (for its clock, its parameters, the graph)."""
        return self._node

