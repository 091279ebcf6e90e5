"""``livevln fleet``: robots sharing one server in virtual time, their curves and capacity."""

from __future__ import annotations

import argparse
import time
from typing import Any

from livevln.cli.console import make_console


def fleet(args: argparse.Namespace, command: str) -> int:
    from rich.progress import Progress, TaskID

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
                         policy=args.policy, queue_report=args.queue_report)
    profiles = [load_profile(p) for p in args.profile]
    docs: list[dict[str, Any]] = []
    started = time.perf_counter()
    with Progress(console=console, transient=True) as bar:
        for profile in profiles:
            # Refined sizes are not known ahead: the bar counts the sizes asked for.
            task = bar.add_task(profile.name, total=len(config.runtimes)
                                * sum(set(config.robots)) * config.seeds)

            def advance(n: int, task: TaskID = task) -> None:
                bar.advance(task, n * config.seeds)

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
