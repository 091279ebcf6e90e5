"""``livevln episodes``: generate R2R-style episodes on generated apartments."""

from __future__ import annotations

import argparse
from pathlib import Path

from livevln.cli.options import _positive, _scene_seeds


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``episodes``'s options."""
    episodes = sub.add_parser(
        "episodes",
        help="generate R2R-style episodes on generated apartments (VLN-CE json.gz)",
        description="Generate episodes: PER_SCENE episodes on each scene seed, saved as json.gz.",
    )
    episodes.add_argument("--scenes", type=_scene_seeds, default="0-19",
                          help="scene seeds, e.g. 0-19 or 3,5,8 (default: 0-19)")
    episodes.add_argument("--per-scene", type=_positive, default=5,
                          help="episodes per scene (default: 5)")
    episodes.add_argument("--seed", type=int, default=0, help="episode seed (default: 0)")
    episodes.add_argument("--out", type=Path, required=True, help="output .json.gz file")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.world.episodes import generate_split, save_episodes

    made = generate_split(args.scenes, args.per_scene, args.seed)
    save_episodes(made, args.out)
    print(f"{len(made)} episodes written to {args.out}")
    return 0
