"""``livevln simulate``: the timing-only benchmark of runtimes in virtual time."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from livevln.cli.console import make_console
from livevln.cli.options import (
    _floor_option,
    _format_option,
    _motion_options,
    _names,
    _positive,
    _runtime_list,
    _runtimes_epilog,
    with_floor,
)
from livevln.cli.progress import progress
from livevln.core.variants import VARIANTS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``simulate``'s options."""
    sim = sub.add_parser(
        "simulate",
        help="timing-only benchmark of runtimes in virtual time",
        description=(
            "Run every runtime on the same seeded timing-only episodes of one or more time-model "
            "profiles, in virtual time, and print the paper's Table II layout, the waiting after "
            "the bootstrap round with the reductions against blocking, and the freshness of each "
            "unit's observation (its age, and the commanded motion since it). --report DIR adds "
            "a Pareto chart per profile (after-boot waiting against staleness) and an HTML page. "
            "Episodes that end at a limit instead of STOP are named on stderr."
        ),
        epilog=_runtimes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sim.add_argument("--profile", "--profiles", dest="profile", type=_names("profile"),
                     default="navida-g1",
                     help="profile name(s) or .toml path(s), comma-separated (default: navida-g1)")
    sim.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                     default=tuple(VARIANTS),
                     help="comma-separated runtimes, or 'all' (default: all)")
    sim.add_argument("--episodes", type=_positive, default=40,
                     help="episodes per profile, the same for every runtime (default: 40)")
    sim.add_argument("--seed", type=int, default=0, help="seed of routes and timings (default: 0)")
    sim.add_argument("--lengths", choices=("short", "r2r"), default="short",
                     help="episode lengths: short ~30 primitives like the paper's robot runs, "
                          "r2r 40-140 (default: short)")
    _format_option(sim)
    sim.add_argument("--json", type=Path, metavar="PATH",
                     help="write results as JSON (one document, or a list for several profiles)")
    sim.add_argument("--report", type=Path, metavar="DIR", default=None,
                     help="also write a report folder: DIR/simulate.json (what --json writes), "
                          "tables.md, img/pareto-<profile>.png (after-boot waiting against "
                          "staleness per runtime, the Pareto frontier marked) and report.html; "
                          "DIR must be new, empty or an earlier simulate report (needs the "
                          "[report] extra: matplotlib)")
    _motion_options(sim, "committed units are crossed at speed (needs a profile with [motion])",
                    blend=True)
    _floor_option(sim)


def dispatch(args: argparse.Namespace, command: str) -> int:
    return simulate(args.profile, with_floor(args.runtimes, args.floor), args.episodes,
                    args.seed, args.lengths, args.json, args.motion, args.blend_turns,
                    args.fmt, args.report, command)


def simulate(profiles: Sequence[str], runtimes: tuple[str, ...], episodes: int, seed: int,
             lengths: str, json_path: Path | None, motion: str = "discrete",
             blend_turns: bool = False, fmt: str = "table", report: Path | None = None,
             command: str = "livevln simulate") -> int:
    from livevln.adapters.timemodel.profile import load_profile
    from livevln.deploy.motion import blended, parse_mode
    from livevln.eval.simulate import (
        SimulateConfig,
        simulate_profile,
        unfinished,
        write_documents,
    )
    from livevln.eval.tables import render_tables, tables_for

    console = make_console(stderr=fmt != "table")
    loaded = [blended(load_profile(p), blend_turns) for p in profiles]
    config = SimulateConfig(runtimes=runtimes, episodes=episodes, seed=seed, lengths=lengths,
                            motion=parse_mode(motion))
    docs: list[dict[str, Any]] = []
    started = time.perf_counter()
    with progress("simulate") as shown:
        for profile in loaded:
            advance = shown.task(profile.name, len(runtimes) * episodes)
            docs.append(simulate_profile(profile, config, advance))
    elapsed = time.perf_counter() - started
    render_tables([t for doc in docs for t in tables_for(doc)], fmt, make_console())
    n_eps = len(loaded) * len(runtimes) * episodes
    console.print(f"{n_eps} episodes in {elapsed:.2f} s of wall time "
                  f"({1000 * elapsed / n_eps:.2f} ms per episode)")
    for line in unfinished(docs):
        print(f"livevln simulate: warning: {line}", file=sys.stderr)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        write_documents(json_path, docs)  # in pieces: the episodes streamed from disk
        console.print(f"results written to {json_path}")
    if report is not None:
        from livevln.eval.report import build_simulate_report

        notes: list[str] = []
        html_path = build_simulate_report(report, docs, command, notes)
        for note in notes:
            print(f"livevln simulate: note: {note}", file=sys.stderr)
        console.print(f"report in {report}/ (simulate.json, tables.md, img/): {html_path}")
    return 0
