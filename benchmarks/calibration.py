"""The paper's rows against the simulator: native rows fitted, LiveVLN rows predicted.

The profiles `navida-g1` and `streamvln-g1` were fitted so that `blocking` reproduces the paper's
native rows (Table I of arXiv 2604.19536). Nothing was fitted to the LiveVLN rows: this prints
what the same profiles predict for them (NaVIDA with the adaptive guard, StreamVLN with the
fixed two-action guard the paper used on the robot), with the error of each figure, in the
motion mode the paper's robot ran (every unit from rest: discrete), and for reference what
continuous motion would give. Every figure of ours is simulated.

    python benchmarks/calibration.py            # 200 episodes: about 7 s on 2 cores
    python benchmarks/calibration.py --quick    # 3 episodes
"""

from __future__ import annotations

import argparse

from livevln.adapters.timemodel import load_profile
from livevln.eval.paper import PAPER_ROWS
from livevln.eval.simulate import SimulateConfig, simulate_profile
from livevln.motion.chain import MotionMode

METRICS = ("n_round", "t_execution", "t_wait", "l_gap", "l_exec", "l_infer", "t_episode",
           "eta_wait", "n_pause")
ROWS = {"navida-g1": ("navida", {"native": "blocking", "livevln": "livevln"}),
        "streamvln-g1": ("streamvln", {"native": "blocking", "livevln": "livevln-fixed"})}


QUICK = {"episodes": 3}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200,
                        help="simulated episodes per profile, runtime and mode (default: 200)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default: 0)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a smoke run in a second: --episodes {QUICK['episodes']} (an "
                             f"--episodes given as well wins); tests/test_benchmarks.py runs it")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args(argv)
    for profile_name, (navigator, rows) in ROWS.items():
        profile = load_profile(profile_name)
        docs = {mode: simulate_profile(profile, SimulateConfig(
            tuple(rows.values()), episodes=args.episodes, seed=args.seed, motion=mode))
            for mode in MotionMode}
        print(f"\n## {profile_name} ({args.episodes} simulated episodes, seed {args.seed})\n")
        print("| row | runtime | " + " | ".join(METRICS) + " |")
        print("|---|---|" + "---|" * len(METRICS))
        for label, runtime in rows.items():
            paper = PAPER_ROWS[navigator][label]
            print(f"| paper {label} | G1 | " + " | ".join(f"{paper[k]:.2f}" for k in METRICS)
                  + " |")
            for mode, doc in docs.items():
                ours = doc["runtimes"][runtime]["episode_mean"]
                cells = [f"{ours[k]:.2f} ({ours[k] / paper[k] - 1:+.0%})" for k in METRICS]
                kind = "fitted" if label == "native" else "predicted"
                print(f"| {kind}, {mode.value} | {runtime} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
