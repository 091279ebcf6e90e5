"""Runtime and transport overhead on this machine, measured side by side in one run.

1. Handoff cost: when the reply is already there, the physical gap is the time from one unit's
   execute() returning to the next execute() being entered on the robot (real-time driver,
   instant navigator, 40 ms units), p50 and p99. The core's l_gap holds the same hop: the
   driver tells the core when execute() was entered (``UnitDone.t_start``), so the gap is the
   driver's own dispatch, measured, not 0 by definition.
2. Per-round overhead beyond the model's own time with 640x480 RGB frames over loopback:
   client (JPEG encode, msgpack, send, receive) and server (decode, queue, reply).
3. The same server with 1 and with 8 concurrent sessions.

    python benchmarks/deploy_overhead.py            # about 30 s on 2 cores
    python benchmarks/deploy_overhead.py --quick    # the same three parts in seconds
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.navigators.served import build_factory
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import Distribution, UnitTiming
from livevln.adapters.transport.protocol import Reset
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior
from livevln.core.variants import PRESETS
from livevln.drivers.realtime import RealtimeDriver
from livevln.eval.routes import generate_route
from livevln.ports.navigator import NavRequest, Observation


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


class StampedRobot(TimedRobot):
    """Records when each execute() is entered and returns, on the robot's own thread."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.stamps: list[tuple[float, float]] = []

    def execute(self, unit) -> None:  # type: ignore[no-untyped-def]
        entered = time.perf_counter()
        super().execute(unit)
        self.stamps.append((entered, time.perf_counter()))


def handoff_cost(episodes: int, lengths: str = "r2r") -> tuple[list[float], list[float]]:
    base = load_profile("navida-g1")
    import dataclasses

    zero = Distribution("constant", 0.0)
    # motion=None: the profile's motion model would time each unit from physics (about 1 s, not
    # 40 ms: an episode took two minutes) instead of from forward and turn.
    profile = dataclasses.replace(base, sense=zero, network=zero, inference=zero, per_frame_s=0.0,
                                  forward=UnitTiming(0.04), turn=UnitTiming(0.04),
                                  relative_noise=0.0, motion=None)
    gaps: list[float] = []
    physical: list[float] = []
    for i in range(episodes):
        route = generate_route(0, i, PRESETS["streamvln"], lengths)
        prior = DurationPrior(forward_per_step_s=0.04, turn_per_step_s=0.04)
        runtime = Runtime(make_config("livevln", "streamvln", prior))
        robot = StampedRobot(RouteRobot(), profile.for_episode(0, i), 1.0)
        record = RealtimeDriver(runtime, RouteNavigator(route.units, 4), robot).run()
        gaps += [r.l_gap for r in record.rounds[1:] if r.l_gap is not None]
        physical += [b[0] - a[1] for a, b in zip(robot.stamps, robot.stamps[1:], strict=False)]
    return gaps, physical


def frame_request(i: int, rgb: np.ndarray) -> NavRequest:
    # A camera without odometry: the client leaves the None pose out of the wire frame.
    return NavRequest(i, Observation(i, 0.0, {"pose": None, "rgb": rgb}, 1))


def transport(url: str, n: int, rgb: np.ndarray) -> dict[str, list[float]]:
    nav = RemoteNavigator(RemoteConfig(url, request_timeout_s=10))
    nav.connect()
    nav.start_episode(Reset())
    out: dict[str, list[float]] = {"client_s": [], "server_s": [], "model_s": [],
                                   "transport_s": [], "encode_s": []}
    from livevln.adapters.navigators.remote import frame_to_wire

    for i in range(n):
        t = time.perf_counter()
        frame_to_wire({"rgb": rgb})
        out["encode_s"].append(time.perf_counter() - t)
        reply = nav.infer(frame_request(i, rgb))
        assert reply.readable, reply.text
        for key in ("client_s", "server_s", "model_s", "transport_s"):
            out[key].append(reply.timing[key])
    nav.close()
    return out


def concurrent(url: str, sessions: int, n: int, rgb: np.ndarray) -> tuple[list[float], float]:
    latencies: list[float] = []
    lock = threading.Lock()

    def worker() -> None:
        got = transport(url, n, rgb)["client_s"]
        with lock:
            latencies.extend(got)

    threads = [threading.Thread(target=worker) for _ in range(sessions)]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies, (sessions * n) / (time.perf_counter() - started)


QUICK = {"episodes": 1, "lengths": "short", "requests": 10}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=6,
                        help="part 1: real-time episodes of 40 ms units (default: 6)")
    parser.add_argument("--lengths", choices=("short", "r2r"), default="r2r",
                        help="part 1: route lengths in steps, short (22-36) or r2r (40-140, "
                             "the default)")
    parser.add_argument("--requests", type=int, default=100,
                        help="parts 2 and 3: rounds per session (default: 100)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run in seconds, every part at tiny sizes: "
                             + ", ".join(f"--{k} {v}" for k, v in QUICK.items())
                             + " (options given as well win); tests/test_benchmarks.py runs it")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args(argv)

    gaps, physical = handoff_cost(args.episodes, args.lengths)
    print(f"1. handoff with the reply already there: core l_gap p50 {1e3 * pct(gaps, 50):.3f} "
          f"ms, p99 {1e3 * pct(gaps, 99):.3f} ms "
          f"over {len(gaps)} rounds; physical gap between units over {len(physical)} "
          f"boundaries: p50 {1e3 * pct(physical, 50):.3f} ms, p99 {1e3 * pct(physical, 99):.3f} "
          f"ms, max {1e3 * max(physical):.3f} ms")

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    rgb = np.stack([xx % 256, yy % 256, (xx + yy) % 256], axis=-1).astype(np.uint8)
    rgb = np.clip(rgb.astype(int) + rng.integers(-8, 8, rgb.shape), 0, 255).astype(np.uint8)
    preset, factory = build_factory("null", "navida")
    with ServerThread(NavigatorServer(ServerConfig("null", preset, factory, port=0,
                                                   workers=8))) as server:
        one = transport(server.url, args.requests, rgb)
        print(f"2. per round at 640x480 RGB over loopback, {args.requests} rounds (ms, p50/p99):")
        for key, label in (("encode_s", "client JPEG+frame encode"),
                           ("client_s", "client round trip"),
                           ("server_s", "server receive->send"),
                           ("model_s", "navigator (JPEG decode only)"),
                           ("transport_s", "transport (round trip - server)")):
            v = one[key]
            print(f"   {label:34s} {1e3 * pct(v, 50):7.2f} / {1e3 * pct(v, 99):7.2f}")
        beyond = [c - m for c, m in zip(one["client_s"], one["model_s"], strict=True)]
        print(f"   overhead beyond the model (client round trip - model): "
              f"p50 {1e3 * pct(beyond, 50):.2f} ms, p99 {1e3 * pct(beyond, 99):.2f} ms")
        single, rate1 = concurrent(server.url, 1, args.requests, rgb)
        many, rate8 = concurrent(server.url, 8, args.requests, rgb)
        print("3. concurrent sessions (client round trip, ms):")
        print(f"   1 session : p50 {1e3 * pct(single, 50):.2f}, p99 {1e3 * pct(single, 99):.2f}, "
              f"{rate1:.0f} requests/s")
        print(f"   8 sessions: p50 {1e3 * pct(many, 50):.2f}, p99 {1e3 * pct(many, 99):.2f}, "
              f"{rate8:.0f} requests/s in all ({rate8 / rate1:.2f}x one session)")
        print(f"   (2 cores shared by the 8 client threads, the server and its workers; "
              f"median of 1 session {statistics.median(single) * 1e3:.2f} ms)")


if __name__ == "__main__":
    main()
