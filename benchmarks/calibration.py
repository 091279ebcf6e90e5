"""The paper's rows against the simulator: native rows fitted, LiveVLN rows predicted.

The profiles `navida-g1` and `streamvln-g1` were fitted so that `blocking` reproduces the paper's
native rows (Table I of arXiv 2604.19536). Nothing was fitted to the LiveVLN rows: this prints
what the same profiles predict for them (NaVIDA with the adaptive guard, StreamVLN with the
fixed two-action guard the paper used on the robot), with the error of each figure, in the
motion mode the paper's robot ran (every unit from rest: discrete), and for reference what
continuous motion would give. Every figure of ours is simulated.

The paper gives no alpha or delta. The LiveVLN rows are predicted twice in discrete mode: with
the runtime's defaults (alpha 0.3, delta 0.2) and with the margin the paper's setup implies
(``--delta``, 0.1 s: twice its stated Wi-Fi jitter bound of 50 ms; alpha stays 0.3). Under each
table, the goals: native rows within 10% (fitted), LiveVLN rows within 15% on N_round, T_wait,
l_gap, l_exec, T_episode and eta_wait, and N_pause within 0.3 absolute.

    python benchmarks/calibration.py            # 200 episodes: about 7 s on 2 cores
    python benchmarks/calibration.py --quick    # 3 episodes
"""

from __future__ import annotations

import argparse

from livevln.adapters.timemodel import load_profile
from livevln.core.config import BudgetConfig
from livevln.eval.paper import PAPER_ROWS
from livevln.eval.runner import run_episode
from livevln.eval.simulate import SimulateConfig, episodes_for, simulate_profile
from livevln.motion.chain import MotionMode

METRICS = ("n_round", "t_execution", "t_wait", "l_gap", "l_exec", "l_infer", "t_episode",
           "eta_wait", "n_pause")
ROWS = {"navida-g1": ("navida", {"native": "blocking", "livevln": "livevln"}),
        "streamvln-g1": ("streamvln", {"native": "blocking", "livevln": "livevln-fixed"})}


QUICK = {"episodes": 3}
NATIVE_GOAL = 0.10  # relative, every metric of the native row
PREDICTED_GOAL = 0.15  # relative, on these metrics of the LiveVLN row
PREDICTED_GOAL_METRICS = ("n_round", "t_wait", "l_gap", "l_exec", "t_episode", "eta_wait")
PAUSE_GOAL = 0.3  # absolute, N_pause of the LiveVLN row


def goals(label: str, ours: dict[str, float], paper: dict[str, float]) -> list[str]:
    """The goals this row misses (empty: all met)."""
    metrics = METRICS if label == "native" else PREDICTED_GOAL_METRICS
    bound = NATIVE_GOAL if label == "native" else PREDICTED_GOAL
    missed = [k for k in metrics if abs(ours[k] / paper[k] - 1) > bound]
    if label != "native" and abs(ours["n_pause"] - paper["n_pause"]) > PAUSE_GOAL:
        missed.append("n_pause")
    return missed


def means(runtime: str, profile_name: str, episodes: int, seed: int,
          budget: BudgetConfig) -> dict[str, float]:
    """Episode means of ``runtime`` with ``budget`` (discrete motion), as simulate runs it."""
    profile = load_profile(profile_name)
    rows = [run_episode(runtime, profile, episode, seed, MotionMode.DISCRETE, carried={},
                        budget=budget).metrics
            for episode in episodes_for(profile, episodes, seed, "short")]
    return {k: sum(r[k] for r in rows) / len(rows) for k in METRICS}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200,
                        help="simulated episodes per profile, runtime and mode (default: 200)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default: 0)")
    parser.add_argument("--quick", action="store_true",
                        help=f"a smoke run in a second: --episodes {QUICK['episodes']} (an "
                             f"--episodes given as well wins); tests/test_benchmarks.py runs it")
    parser.add_argument("--alpha", type=float, default=0.3,
                        help="EMA gain of the paper-implied prediction (default: 0.3)")
    parser.add_argument("--delta", type=float, default=0.1,
                        help="safety margin (s) of the paper-implied prediction (default: 0.1)")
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
        verdicts: list[str] = []
        for label, runtime in rows.items():
            paper = PAPER_ROWS[navigator][label]
            print(f"| paper {label} | G1 | " + " | ".join(f"{paper[k]:.2f}" for k in METRICS)
                  + " |")
            kind = "fitted" if label == "native" else "predicted"
            predictions: list[tuple[str, dict[str, float]]] = [
                (f"{kind}, {mode.value}", doc["runtimes"][runtime]["episode_mean"])
                for mode, doc in docs.items()]
            if label != "native":
                implied = BudgetConfig(alpha=args.alpha, delta_s=args.delta)
                predictions.append((f"{kind}, discrete, alpha {args.alpha:g} delta "
                                    f"{args.delta:g}", means(runtime, profile_name,
                                                             args.episodes, args.seed,
                                                             implied)))
            for row, ours in predictions:
                cells = [f"{ours[k]:.2f} ({ours[k] / paper[k] - 1:+.0%})" for k in METRICS]
                print(f"| {row} | {runtime} | " + " | ".join(cells) + " |")
                if "continuous" not in row:
                    missed = goals(label, ours, paper)
                    verdicts.append(f"- {row}: " + ("all goals met" if not missed else
                                                    "missed: " + ", ".join(missed)))
        print("\nGoals (discrete rows):\n")
        print("\n".join(verdicts))


if __name__ == "__main__":
    main()
