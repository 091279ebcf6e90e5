"""Discrete against continuous motion on the embedded world, in one run: the same episodes,
seeds and runtimes in both modes, with paired 95% bootstrap intervals (continuous - discrete).

All numbers are simulated (MuJoCo world, oracle navigator, virtual time).

    python benchmarks/motion_modes.py --episodes 100 --base velocity --blend-turns
    python benchmarks/motion_modes.py --quick       # 2 episodes, in seconds
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from livevln.deploy.aggregate import paired_difference_ci
from livevln.eval.bench import BenchConfig, run_bench
from livevln.eval.spool import iter_json
from livevln.files.atomic import write_chunks
from livevln.motion.chain import MotionMode

RUNTIMES = ("blocking", "livevln", "livevln-fixed", "rtc-freeze")
SHOWN = ("t_execution", "n_stop", "t_episode", "mean_speed", "peak_accel", "rms_jerk", "sr", "spl",
         "ndtw", "collisions", "path_deviation")
POINTS = ("sr", "spl", "ndtw")  # printed in points (x 100)


QUICK = {"episodes": 2}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100,
                        help="episodes per profile, runtime and mode (default: 100)")
    parser.add_argument("--workers", type=int, default=2,
                        help="worker processes (default: 2)")
    parser.add_argument("--profiles", default="navida-g1,streamvln-g1",
                        help="timing profiles, comma-separated (default: navida-g1,"
                             "streamvln-g1)")
    parser.add_argument("--json", type=Path, default=None, help="write both documents here")
    parser.add_argument("--base", choices=("units", "velocity"), default="units",
                        help="units: analytic timing, units applied to the world at once; "
                             "velocity: the integrated velocity base (collisions from physics)")
    parser.add_argument("--blend-turns", action="store_true",
                        help="continuous runs start a committed turn while braking into it")
    parser.add_argument("--quick", action="store_true",
                        help=f"a smoke run in seconds: --episodes {QUICK['episodes']} (an "
                             f"--episodes given as well wins); tests/test_benchmarks.py runs it")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args(argv)
    started = time.perf_counter()
    docs = {mode: run_bench(BenchConfig(runtimes=RUNTIMES,
                                        profiles=tuple(args.profiles.split(",")),
                                        episodes=args.episodes, workers=args.workers,
                                        motion=mode, base=args.base,
                                        blend_turns=args.blend_turns
                                        and mode is MotionMode.CONTINUOUS))[0]
            for mode in MotionMode}
    wall = time.perf_counter() - started
    for profile in docs[MotionMode.DISCRETE]:
        print(f"\n## {profile}: {args.episodes} episodes per runtime and mode, {args.base} base"
              f"{', blended turns' if args.blend_turns else ''} (simulated)\n")
        print("| runtime | " + " | ".join(f"{k} disc / cont" for k in SHOWN)
              + " | cut in T_exec | cut in stops | dSR [95% CI] | dSPL | dnDTW |")
        print("|---|" + "---|" * (len(SHOWN) + 5))
        for name in RUNTIMES:
            d = docs[MotionMode.DISCRETE][profile]["runtimes"][name]
            c = docs[MotionMode.CONTINUOUS][profile]["runtimes"][name]
            dm, cm = d["episode_mean"], c["episode_mean"]

            def fmt(key: str, value: float) -> str:
                return f"{100 * value:.1f}" if key in POINTS else f"{value:.2f}"

            cells = [f"{fmt(k, dm[k])} / {fmt(k, cm[k])}" if k in dm else "-" for k in SHOWN]
            cuts = [f"{1 - cm[k] / dm[k]:.0%}" if dm[k] else "-"
                    for k in ("t_execution", "n_stop")]
            paired = []
            for key in POINTS:
                mean, lo, hi = paired_difference_ci(
                    [e["metrics"][key] for e in c["episodes"]],
                    [e["metrics"][key] for e in d["episodes"]])
                paired.append(f"{100 * mean:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]")
            print(f"| {name} | " + " | ".join(cells + cuts + paired) + " |")
    print(f"\n{2 * len(RUNTIMES) * args.episodes * len(docs[MotionMode.DISCRETE])} episodes "
          f"in {wall:.1f} s")
    if args.json is not None:
        # the same text as json.dumps, the spooled episodes written one at a time
        write_chunks(args.json, iter_json({m.value: d for m, d in docs.items()}))


if __name__ == "__main__":
    main()
