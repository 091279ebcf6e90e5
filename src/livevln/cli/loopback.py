"""``livevln loopback``: a server and a client on this machine, compared with virtual time."""

from __future__ import annotations

import argparse
from pathlib import Path

from livevln.cli.options import (
    _motion_options,
    _positive,
    _quiet_option,
    _runtime_list,
    _time_scale,
)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``loopback``'s options."""
    loop = sub.add_parser(
        "loopback",
        help="start a server and a client on this machine and compare with virtual time",
        description=(
            "Start `livevln serve` in a child process on a free loopback port, run the client "
            "in real time for the runtimes and episodes, then run the same episodes and seeds "
            "in virtual time and print both side by side."
        ),
    )
    loop.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                      default=("blocking", "livevln"),
                      help="runtimes, comma-separated (default: blocking,livevln)")
    loop.add_argument("--profile", default="navida-g1",
                      help="time model of the server and the robot (default: navida-g1)")
    loop.add_argument("--episodes", type=_positive, default=3,
                      help="val_unseen episodes per runtime (default: 3)")
    loop.add_argument("--seed", type=int, default=0, help="noise and timing seed (default: 0)")
    loop.add_argument("--time-scale", type=_time_scale, default=0.2,
                      help="shorten every duration by this factor, > 0 and at most 100 "
                           "(default: 0.2)")
    _quiet_option(loop)
    loop.add_argument("--out", type=Path, default=Path("runs/loopback"),
                      help="run folder (default: runs/loopback)")
    _motion_options(loop, "committed units are crossed at speed, in real time by a velocity "
                          "base and in the virtual-time comparison")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.cli import deploy

    return deploy.loopback(args.runtimes, args.profile, args.episodes, args.seed,
                           args.time_scale, args.out, command, args.motion, args.quiet)
