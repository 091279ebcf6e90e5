"""ROS 2 over DDS on loopback, measured side by side in one run.

A ROS 2 node (``python -m livevln.adapters.robots.ros2_node``, the simulated base) runs in one
process, ``VelocityUnitRobot(Ros2VelocityRobot(...))`` executes units in this one, and an
independent subscriber of ``rt/cmd_vel`` in a third process stamps every Twist it receives
(``time.monotonic()``, the same clock in every process of this machine). Discrete motion, so
that every unit starts from rest and zero velocity is streamed between units.

1. Commands on the wire while the units run, per wall second and per robot second.
2. Issue -> first non-zero Twist seen by the subscriber: from ``execute()`` being called to the
   first Twist of that unit arriving in the third process, p50 / p99 / max, split into the
   controller's part (issue -> that Twist published: the profile's ``dispatch_s`` of robot time,
   then the next control tick) and the transport's (published -> received by the subscriber).
3. Odometry samples per second reaching the adapter.

Run: ``.venv/bin/python benchmarks/ros2_latency.py --units 50 --time-scale 0.25`` (``--quick``:
one square, 7 units, at 0.1). DDS stays on 127.0.0.1 (unicast discovery,
``loopback_dds_config``) in a domain derived from the pid. The adapter is the ``dds`` backend
(Cyclone DDS), whatever ``Ros2Config``'s default.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from livevln.adapters.robots.ros2 import Ros2Config, Ros2VelocityRobot, loopback_dds_config
from livevln.adapters.robots.ros2_node import NodeProcess
from livevln.adapters.robots.velocity_units import VelocityUnitRobot, velocity_limits
from livevln.adapters.timemodel import load_profile
from livevln.core.units import ActionUnit, Kind
from livevln.motion.chain import MotionMode

F, L = ActionUnit(Kind.FORWARD), ActionUnit(Kind.TURN_LEFT)
PATTERN = (F, L, L, L, L, L, L)  # 0.25 m, then 90 degrees left: a small square


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


class StampedBase:
    """A VelocityRobot that records when each command is handed to the base it wraps."""

    def __init__(self, base: Ros2VelocityRobot) -> None:
        self.base = base
        self.sent: list[tuple[float, float, float]] = []  # (monotonic, v, omega)

    @property
    def cmd_timeout_s(self) -> float:
        return self.base.cmd_timeout_s

    def reset(self) -> None:
        self.base.reset()

    def command(self, v: float, omega: float) -> None:
        self.sent.append((time.monotonic(), v, omega))
        self.base.command(v, omega)

    def stop(self) -> None:
        self.sent.append((time.monotonic(), 0.0, 0.0))
        self.base.stop()

    def odometry(self) -> Any:
        return self.base.odometry()

    def sense(self) -> Any:
        return self.base.sense()


def first_moving_after(times: list[float], rows: list[tuple[float, float, float]]
                       ) -> list[float | None]:
    """For each time, when the first non-zero command at or after it happened."""
    moving = [r[0] for r in rows if r[1] != 0.0 or r[2] != 0.0]
    out: list[float | None] = []
    j = 0
    for t in times:
        while j < len(moving) and moving[j] < t:
            j += 1
        out.append(moving[j] if j < len(moving) else None)
    return out


def summary(values: list[float]) -> str:
    return (f"p50 {1e3 * pct(values, 50):6.2f}, p99 {1e3 * pct(values, 99):6.2f}, "
            f"max {1e3 * max(values, default=float('nan')):6.2f}")


def spy(domain: int) -> None:
    """The independent subscriber: stamp every Twist on rt/cmd_vel until stdin closes, then
    print them as JSON lines ``[monotonic, v, omega]``."""
    from cyclonedds.core import Listener
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from livevln.adapters.robots import ros2_msgs
    from livevln.adapters.robots.ros2 import qos

    seen: list[tuple[float, float, float]] = []

    def on_data(reader: Any) -> None:
        now = time.monotonic()
        for s in reader.take(64):
            if s.sample_info.valid_data:
                seen.append((now, s.linear.x, s.angular.z))

    dp = DomainParticipant(domain)
    reader = DataReader(dp, Topic(dp, "rt/cmd_vel", ros2_msgs.Twist_), qos=qos("reliable", 10))
    # Set once the reader is built: given to the constructor, a listener can fire first.
    reader.set_listener(Listener(on_data_available=on_data))  # type: ignore[no-untyped-call]
    print("ready", flush=True)
    sys.stdin.read()
    del reader
    for row in list(seen):
        print(json.dumps(row))


QUICK = {"units": len(PATTERN), "time_scale": 0.1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--units", type=int, default=50, help="units to execute (default: 50)")
    parser.add_argument("--time-scale", type=float, default=0.25,
                        help="wall seconds per robot second for the node and the controller "
                             "(default: 0.25)")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="DDS domain (default: 150 + pid %% 50)")
    parser.add_argument("--spy", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run in a few seconds: "
                             + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items())
                             + " (options given as well win); tests/test_benchmarks.py runs it "
                               "with a --domain-id of its own")
    args = parser.parse_args()
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args()
    os.environ.setdefault("CYCLONEDDS_URI", loopback_dds_config())
    if args.spy is not None:
        spy(args.spy)
        return
    domain = args.domain_id if args.domain_id is not None else 150 + os.getpid() % 50
    scale = args.time_scale
    model = load_profile("navida-g1").require_motion()
    limits = velocity_limits(model)
    node_args = ["--domain-id", str(domain), "--time-scale", str(scale), "--image-hz", "0",
                 "--max-v", str(limits.max_v), "--max-omega", str(limits.max_omega),
                 "--max-accel", str(limits.max_accel), "--max-alpha", str(limits.max_alpha)]
    with NodeProcess(node_args) as node:
        spy_proc = subprocess.Popen([sys.executable, __file__, "--spy", str(domain)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert spy_proc.stdin is not None and spy_proc.stdout is not None
        if spy_proc.stdout.readline().strip() != "ready":
            raise SystemExit("the subscriber did not start")
        base = Ros2VelocityRobot(Ros2Config(backend="dds", domain_id=domain, image_topic="",
                                            max_v=limits.max_v, max_omega=limits.max_omega))
        stamped = StampedBase(base)
        robot = VelocityUnitRobot(stamped, model, MotionMode.DISCRETE, time_scale=scale)
        try:
            robot.reset()
            deadline = time.monotonic() + 10
            while base.cmd_vel_subscribers() < 2:  # the node and the subscriber
                if time.monotonic() > deadline:
                    raise SystemExit("the subscriber never matched the cmd_vel writer")
                time.sleep(0.01)
            issued: list[float] = []
            odom0, t0 = base._odom.count, time.monotonic()
            robot_t0 = base.odometry().t
            for i in range(args.units):
                issued.append(time.monotonic())
                robot.execute(PATTERN[i % len(PATTERN)])
            t1, robot_t1 = time.monotonic(), base.odometry().t
            odom_rate = (base._odom.count - odom0) / (t1 - t0)
            commands = base.commands
        finally:
            robot.close()
            base.close()
        out, _ = spy_proc.communicate("", timeout=30)
        node.stop()
    seen = [(float(a), float(b), float(c)) for a, b, c in
            (json.loads(line) for line in out.splitlines() if line.startswith("["))]
    window = [s for s in seen if t0 <= s[0] <= t1]
    published = first_moving_after(issued, stamped.sent)
    received = first_moving_after(issued, seen)
    total, controller, transport = [], [], []
    for t, p, r in zip(issued, published, received, strict=True):
        if p is not None and r is not None:
            total.append(r - t)
            controller.append(p - t)
            transport.append(r - p)
    wall = t1 - t0
    print(f"ROS 2 over DDS on loopback (Cyclone DDS, this machine; node at time scale {scale}): "
          f"{args.units} units ({' '.join(u.kind.value for u in PATTERN)} repeated), "
          f"{wall:.1f} wall s = {robot_t1 - robot_t0:.1f} robot s")
    print(f"1. commands on the wire: {len(window)} Twists seen by the subscriber "
          f"({commands} published in all): {len(window) / wall:.1f} per wall second, "
          f"{len(window) / (robot_t1 - robot_t0):.1f} per robot second "
          f"(control_hz {model.control_hz:g} plus the extra commands at unit ends)")
    print(f"2. issue -> first non-zero Twist, {len(total)} units (ms):")
    print(f"   on the wire (subscriber)     {summary(total)}")
    print(f"   = controller (published)     {summary(controller)}   "
          f"(dispatch_s {model.dispatch_s:g} robot s = {1e3 * model.dispatch_s * scale:.1f} ms "
          f"wall, then a tick)")
    print(f"   + transport (pub -> sub)     {summary(transport)}")
    print(f"3. odometry reaching the adapter: {odom_rate:.0f} samples per wall second "
          f"({odom_rate * scale:.0f} per robot second; the node publishes 50)")


if __name__ == "__main__":
    threading.current_thread().name = "ros2-latency"
    main()
