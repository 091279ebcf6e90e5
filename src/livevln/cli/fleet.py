"""``livevln fleet``: robots sharing one server in virtual time, their curves and capacity."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from livevln.cli.console import make_console
from livevln.cli.options import (
    _batch_window_ms,
    _format_option,
    _fraction,
    _names,
    _positive,
    _robot_counts,
    _runtime_list,
    _runtimes_epilog,
    _seconds,
)
from livevln.cli.progress import progress

FLEET_RUNTIMES = ("blocking", "livevln", "rtc-freeze", "lerobot-async-adapted", "livevln-adaptive",
                  "livevln-fleet")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``fleet``'s options."""
    fleet = sub.add_parser(
        "fleet",
        help="robots sharing one GPU server, in virtual time: capacity per runtime",
        description=(
            "Run N robots of each runtime on one shared server (the profile's [server]: a "
            "queue, batched passes or vLLM-style steps), each robot running timing-only "
            "episodes back to back for --duration seconds of fleet time, and print per fleet "
            "size the waiting ratio eta_wait, the waiting after the bootstrap round, misses, "
            "requests per second and the server's utilisation; then the capacity: the most "
            "robots whose eta_wait (and every smaller fleet's) stays within --eta-limit, exact to "
            "one robot (the sizes between the last one within and the next are run too). Every "
            "robot's episodes, start time and timing draws are the same for every runtime and "
            "fleet size. Every number is simulated."
        ),
        epilog=_runtimes_epilog() + "\n\nfleet profiles (with [server]): fleet-3b, fleet-7b",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fleet.add_argument("--profile", "--profiles", dest="profile", type=_names("profile"),
                       default=("fleet-7b",),
                       help="profile name(s) or .toml path(s) with a [server] table, "
                            "comma-separated (default: fleet-7b)")
    fleet.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                       default=FLEET_RUNTIMES,
                       help="comma-separated runtimes, or 'all' (default: "
                            f"{','.join(FLEET_RUNTIMES)})")
    fleet.add_argument("--robots", type=_robot_counts, default=None,
                       help="fleet sizes, comma-separated (default: 1,2,3,4,6,8,10,12,16,24,"
                            "32,48,64)")
    fleet.add_argument("--duration", type=_seconds, default=300.0, metavar="S",
                       help="fleet time per fleet size in seconds; the episodes that start "
                            "within it count, and the robots go on until those have ended "
                            "(default: 300)")
    fleet.add_argument("--eta-limit", type=_fraction, default=0.05, metavar="F",
                       help="the capacity's bound on eta_wait, in (0, 1) (default: 0.05)")
    fleet.add_argument("--seed", type=int, default=0, help="seed of routes, starts and timings "
                                                            "(default: 0)")
    fleet.add_argument("--seeds", type=_positive, default=1, metavar="K",
                       help="run every point on seeds SEED..SEED+K-1 and report their mean, "
                            "the worst seed and the capacity on every seed (default: 1)")
    fleet.add_argument("--no-refine", action="store_true",
                       help="only the sizes of --robots; by default every size between a "
                            "runtime's capacity and the next size is run too, so that the "
                            "capacity is exact")
    fleet.add_argument("--max-batch", type=_positive, default=None, metavar="K",
                       help="override the server's max_batch (1: one request at a time)")
    fleet.add_argument("--batch-window-ms", type=_batch_window_ms, default=None, metavar="MS",
                       help="override the server's batching window, 0..1000 ms")
    fleet.add_argument("--policy", choices=("fcfs", "deadline"), default=None,
                       help="override the server's policy: fcfs, or deadline (the requests "
                            "needed soonest first, as vLLM's priority scheduling)")
    fleet.add_argument("--queue-report", choices=("admission", "shared"), default=None,
                       help="override what the server's replies report as queue_s: admission "
                            "(the wait before a request's first step, as vLLM and livevln "
                            "serve report; the default) or shared (what the other requests "
                            "cost it, which no real server reports: an upper bound)")
    fleet.add_argument("--encode", choices=("new_frames", "every_image"), default=None,
                       help="override which images the server's vision encoder runs on: "
                            "new_frames (those new since the robot's previous request, the "
                            "rest cached: the profiles' assumption) or every_image (the whole "
                            "window on every request, a server without an encoder cache)")
    _format_option(fleet)
    fleet.add_argument("--json", type=Path, metavar="PATH",
                       help="write the results as JSON (one document, or a list for several "
                            "profiles): {config, runtimes: {name: {capacity, curve}}}")
    fleet.add_argument("--report", type=Path, metavar="DIR", default=None,
                       help="also write DIR/fleet.json, tables.md, img/capacity-<profile>.png "
                            "(eta_wait against robots per runtime) and report.html; DIR must be "
                            "new, empty or an earlier fleet report (needs the [report] extra)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.adapters.timemodel.profile import load_profile
    from livevln.eval.fleet import ROBOTS, FleetConfig, fleet_json, fleet_tables, run_fleet
    from livevln.eval.tables import render_tables

    console = make_console(stderr=args.fmt != "table")
    config = FleetConfig(runtimes=args.runtimes, robots=args.robots or ROBOTS,
                         duration_s=args.duration, seed=args.seed, seeds=args.seeds,
                         refine=not args.no_refine, eta_limit=args.eta_limit,
                         max_batch=args.max_batch,
                         batch_window_s=None if args.batch_window_ms is None
                         else args.batch_window_ms / 1000.0,
                         policy=args.policy, queue_report=args.queue_report,
                         encode=args.encode)
    profiles = [load_profile(p) for p in args.profile]
    docs: list[dict[str, Any]] = []
    started = time.perf_counter()
    with progress("fleet", "robot runs") as shown:
        for profile in profiles:
            # Refined sizes are not known ahead: the total counts the sizes asked for.
            step = shown.task(profile.name, len(config.runtimes) * sum(set(config.robots))
                              * config.seeds)

            def advance(n: int, step: Callable[[int], None] = step) -> None:
                step(n * config.seeds)

            docs.append(run_fleet(profile, config, advance))
    elapsed = time.perf_counter() - started
    render_tables([t for doc in docs for t in fleet_tables(doc)], args.fmt, make_console())
    console.print(f"{len(profiles)} profile(s) x {len(config.runtimes)} runtime(s) x "
                  f"{len(set(config.robots))} fleet size(s) x {config.seeds} seed(s) in "
                  f"{elapsed:.1f} s of wall time")
    if args.json is not None:
        from livevln.files.atomic import write_text

        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.json, fleet_json(docs))
        console.print(f"results written to {args.json}")
    if args.report is not None:
        from livevln.eval.fleet import build_fleet_report

        path = build_fleet_report(args.report, docs, command)
        console.print(f"report in {args.report}/ (fleet.json, tables.md, img/): {path}")
    return 0
