"""``livevln demo``: the main job, a short bench of the paper's runtimes on navida-g1."""

from __future__ import annotations

import argparse
from pathlib import Path

from livevln.cli.bench import bench
from livevln.cli.options import FLOOR, _positive

DEMO_RUNTIMES = ("blocking", "blocking-more-rounds", "livevln", "livevln-no-tail",
                 "livevln-fixed", "lerobot-async-adapted", "rtc-freeze", "livevln-ours", FLOOR)
"""The paper's runtimes, its ablations, two peers and ours, and the floor beside them."""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``demo``'s options."""
    demo = sub.add_parser(
        "demo",
        help="the main job: a short bench of the paper's runtimes on navida-g1",
        description=(
            "A short bench on the embedded world (blocking vs livevln vs the paper's ablations "
            "and the peers on navida-g1, a handful of val_unseen episodes), printed as tables, "
            "with the HTML report under --out."
        ),
    )
    demo.add_argument("--episodes", type=_positive, default=10,
                      help="val_unseen episodes (default: 10)")
    demo.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    demo.add_argument("--workers", type=_positive, default=2,
                      help="worker processes (default: 2)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"),
                      help="run folder (default: runs/demo)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    return bench(DEMO_RUNTIMES, ("navida-g1",), "val_unseen", args.episodes, args.seed,
                 args.workers, args.out, 0, "livevln demo")
