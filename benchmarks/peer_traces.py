"""The LeRobot peers tick by tick on one scripted latency sequence: literal next to adapted.

Units of one tick (1 s) each, H = 4 forwards for every request, whole-second latencies from
the script (cycled), so every reply lands on a tick (the setting of tests/test_literal_peers.py,
whose traces are checked against LeRobot 0.4.4's code). For each tick, each runtime's column
shows ``^`` where an inference starts, then the round whose chunk the tick's unit came from
(``.`` for a tick the robot stands). Then, over ``--ticks``: inferences, units run, ticks
standing, and for ``lerobot-rtc-literal`` the merges whose units run during the inference were
not the units dropped (LeRobot's "Indexes diff is not equal to real delay").

    python benchmarks/peer_traces.py                        # 30 ticks shown, 200 counted
    python benchmarks/peer_traces.py --latencies 2,2,3,1,6 --show 60 --ticks 400
    python benchmarks/peer_traces.py --state-atol 0         # a state that moves every tick
    python benchmarks/peer_traces.py --quick                # 10 ticks shown, 40 counted
"""

from __future__ import annotations

import argparse
import itertools
from collections.abc import Iterator

from livevln.adapters.robots.route import RouteRobot
from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior
from livevln.core.policies.lerobot import DropDelay
from livevln.core.records import EpisodeRecord
from livevln.core.units import FORWARD, ActionUnit
from livevln.drivers.virtual import VirtualDriver
from livevln.ports.navigator import NavReply, NavRequest

RUNTIMES = ("lerobot-async-literal", "lerobot-async-adapted", "lerobot-rtc-literal",
            "lerobot-rtc-adapted")
H = 4


class Forwards:
    def reset(self) -> None:
        pass

    def infer(self, request: NavRequest) -> NavReply:
        return NavReply(request.round, (FORWARD,) * H)


class Scripted:
    def __init__(self, latencies: list[int]) -> None:
        self.latencies: Iterator[int] = itertools.cycle(latencies)

    def sense_s(self) -> float:
        return 0.0

    def inference_s(self, *, frames: int, units: int, t: float, steps: int = 0) -> float:
        return float(next(self.latencies))

    def unit_s(self, unit: ActionUnit) -> float:
        return 1.0

    def duration_prior(self) -> DurationPrior:
        return DurationPrior(1.0, 1.0, alpha=0.0)


def run(name: str, latencies: list[int], ticks: int, state_atol: float | None
        ) -> tuple[Runtime, EpisodeRecord]:
    extra = {"state_atol": state_atol} if name == "lerobot-async-literal" else {}
    config = make_config(name, "streamvln", DurationPrior(1.0, 1.0, alpha=0.0),
                         time_limit_s=float(ticks), step_limit=10 * ticks, **extra)
    rt = Runtime(config)
    return rt, VirtualDriver(rt, Forwards(), RouteRobot(), Scripted(latencies)).run()


def cells(record: EpisodeRecord, ticks: int) -> list[str]:
    starts = {round(r.t_sense) for r in record.rounds}
    units = {round(u.t_issue): u.source_round for u in record.units}
    return [("^" if t in starts else "") + (str(units[t]) if t in units else ".")
            for t in range(ticks)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latencies", default="3,1,2,5,1,2,2,4",
                        help="whole seconds, cycled (default 3,1,2,5,1,2,2,4)")
    parser.add_argument("--ticks", type=int, default=200, help="ticks counted (default 200)")
    parser.add_argument("--show", type=int, default=30, help="ticks shown (default 30)")
    parser.add_argument("--state-atol", type=float, default=1.0,
                        help="lerobot-async-literal's state filter in m and rad (default 1, "
                             "LeRobot's; 0: every observation moved enough)")
    parser.add_argument("--quick", action="store_true", help="10 ticks shown, 40 counted")
    args = parser.parse_args(argv)
    if args.quick:
        args.show, args.ticks = 10, 40
    latencies = [int(x) for x in args.latencies.split(",")]
    if not latencies or min(latencies) < 1:
        parser.error("--latencies: whole seconds, each at least 1")
    runs = {name: run(name, latencies, args.ticks, args.state_atol) for name in RUNTIMES}
    shown = {name: cells(record, args.show) for name, (_, record) in runs.items()}
    print("| tick | " + " | ".join(RUNTIMES) + " |")
    print("|---" * (len(RUNTIMES) + 1) + "|")
    for t in range(args.show):
        print(f"| {t} | " + " | ".join(shown[name][t] for name in RUNTIMES) + " |")
    print()
    print(f"over {args.ticks} ticks, latencies {args.latencies} (cycled), H = {H}:")
    for name, (rt, record) in runs.items():
        standing = args.ticks - len(record.units)
        line = (f"  {name:22s} {len(record.rounds):4d} inferences, {len(record.units):4d} units "
                f"run, {standing:4d} ticks standing")
        merge = rt.policies.apply
        if isinstance(merge, DropDelay):
            line += f", {merge.mismatches} of {merge.merges} merges drop what did not run"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
