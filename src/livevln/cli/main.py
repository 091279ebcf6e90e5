"""The ``livevln`` command line: simulate and demo (more subcommands arrive with later layers)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from livevln import __version__
from livevln.core.errors import ConfigError
from livevln.core.variants import VARIANT_HELP, VARIANTS

PAPER_PROFILES = ("navida-g1", "streamvln-g1")


def _runtime_list(text: str) -> tuple[str, ...]:
    names = tuple(VARIANTS) if text == "all" else tuple(n.strip() for n in text.split(",") if n)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown runtime(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}"
        )
    if not names:
        raise argparse.ArgumentTypeError("no runtime given")
    return names


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def _runtimes_epilog() -> str:
    from livevln.adapters.timemodel.profile import builtin_profiles

    lines = ["runtimes:"]
    lines += [f"  {name:22s} {VARIANT_HELP[name]}" for name in VARIANTS]
    lines += ["", "shipped profiles: " + ", ".join(builtin_profiles()),
              "(or a path to your own .toml; format in docs/profiles.md)"]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="livevln",
        description="LiveVLN runtime: keep a VLN robot moving while the next plan is computed.",
    )
    parser.add_argument("--version", action="version", version=f"livevln {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "simulate",
        help="timing-only benchmark of runtimes in virtual time",
        description=(
            "Run every runtime on the same seeded timing-only episodes of one or more time-model "
            "profiles, in virtual time, and print the paper's Table II layout, the waiting after "
            "the bootstrap round and the reductions against blocking."
        ),
        epilog=_runtimes_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sim.add_argument("--profile", default="navida-g1",
                     help="profile name(s) or .toml path(s), comma-separated (default: navida-g1)")
    sim.add_argument("--runtimes", type=_runtime_list, default=tuple(VARIANTS),
                     help="comma-separated runtimes, or 'all' (default: all)")
    sim.add_argument("--episodes", type=_positive, default=40,
                     help="episodes per profile, the same for every runtime (default: 40)")
    sim.add_argument("--seed", type=int, default=0, help="seed of routes and timings (default: 0)")
    sim.add_argument("--lengths", choices=("short", "r2r"), default="short",
                     help="episode lengths: short ~30 primitives like the paper's robot runs, "
                          "r2r 40-140 (default: short)")
    sim.add_argument("--json", type=Path, metavar="PATH",
                     help="write results as JSON (one document, or a list for several profiles)")

    demo = sub.add_parser(
        "demo",
        help="the main job: all runtimes on both paper profiles",
        description="Run `simulate` for navida-g1 and streamvln-g1 with every runtime.",
    )
    demo.add_argument("--episodes", type=_positive, default=40)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", type=Path, default=Path("runs/demo"),
                      help="folder for the JSON results (default: runs/demo)")
    return parser


def _simulate(profiles: Sequence[str], runtimes: tuple[str, ...], episodes: int, seed: int,
              lengths: str, json_path: Path | None) -> int:
    from rich.console import Console
    from rich.progress import Progress, TaskID

    from livevln.adapters.timemodel.profile import load_profile
    from livevln.experiments.simulate import SimulateConfig, simulate_profile
    from livevln.experiments.tables import boot_table, calibration_table, continuity_table

    console = Console(width=None if sys.stdout.isatty() else 180)
    loaded = [load_profile(p) for p in profiles]
    config = SimulateConfig(runtimes=runtimes, episodes=episodes, seed=seed, lengths=lengths)
    docs: list[dict[str, Any]] = []
    started = time.perf_counter()
    with Progress(console=console, transient=True) as bar:
        for profile in loaded:
            task = bar.add_task(profile.name, total=len(runtimes) * episodes)

            def advance(n: int, task: TaskID = task) -> None:
                bar.advance(task, n)

            docs.append(simulate_profile(profile, config, advance))
    elapsed = time.perf_counter() - started
    for doc in docs:
        console.print(continuity_table(doc))
        console.print(boot_table(doc))
        calib = calibration_table(doc)
        if calib is not None:
            console.print(calib)
    n_eps = len(loaded) * len(runtimes) * episodes
    console.print(f"{n_eps} episodes in {elapsed:.2f} s of wall time "
                  f"({1000 * elapsed / n_eps:.2f} ms per episode)")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        payload: Any = docs[0] if len(docs) == 1 else docs
        json_path.write_text(json.dumps(payload, indent=1))
        console.print(f"results written to {json_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "simulate":
            profiles = [p.strip() for p in args.profile.split(",") if p.strip()]
            return _simulate(profiles, args.runtimes, args.episodes, args.seed, args.lengths,
                             args.json)
        if args.command == "demo":
            return _simulate(PAPER_PROFILES, tuple(VARIANTS), args.episodes, args.seed, "short",
                             args.out / "simulate.json")
    except ConfigError as exc:
        print(f"livevln: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("livevln: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
