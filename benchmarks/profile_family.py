"""A generated family of latency profiles, split in two halves: choose on one, report on the other.

The schedulers are judged on the shipped profiles, which their parameters were chosen on. This
draws a family of profiles no parameter was chosen on: each member is a paper profile
(`navida-g1` or `streamvln-g1`, the robot and its handoff dead time kept) with its latency
replaced by one of six conditions, its parameters drawn from a seeded generator:

- heavy-tail: model time Pareto (median 0.15-0.6 s, tail index 1.3-2.5);
- bimodal: model time from two modes (85% around 0.1-0.4 s, 15% 3-8 times slower), an
  empirical distribution of 400 draws;
- slow-server: model time 0.8-2.0 s median, prefill 0.1-0.3 s per frame;
- drifting: model time growing 0.2-1.0 s per minute of the episode;
- bursty: 5-20% of requests 0.5-3 s slower, a link of 30-150 ms and 10-80 ms jitter;
- outage: the link down for 1-6 s, starting 3-20 s into every episode.

Members 0..N-1 cycle through the six conditions and the two robots; the split is by index:
the first half (``--tune``) is where a runtime's parameters may be chosen, the second half
(``held out``) is reported and was not looked at to choose anything. Every figure is simulated
(timing-only episodes, virtual time), the same episodes and draws for every runtime of a member.

Printed per held-out member: each runtime's after-boot waiting (``t_wait_after_boot``), the
part of it a scheduler can remove (each after-boot round's gap less the profile's
``handoff_s``, which no runtime can hide), staleness and late rounds; then for each of ours
whether it meets the goal of docs/schedulers.md against the best peer (after-boot waiting at
most half the best peer's or at most 0.02 s; the same on the removable part), and whether its
plans are no staler than `livevln`'s.

    python benchmarks/profile_family.py                  # 24 members, 40 episodes, discrete
    python benchmarks/profile_family.py --motion continuous
    python benchmarks/profile_family.py --quick          # 2 members, 3 episodes
"""

from __future__ import annotations

import argparse
import math
import random
import tomllib
from importlib import resources
from typing import Any

from livevln.adapters.timemodel.profile import Profile, parse_profile
from livevln.eval.runner import episodes_for, run_episode
from livevln.motion.chain import MotionMode

KINDS = ("heavy-tail", "bimodal", "slow-server", "drifting", "bursty", "outage")
BASES = ("navida-g1", "streamvln-g1")
PEERS = ("livevln", "lerobot-async-adapted", "lerobot-async-literal", "rtc-freeze",
         "lerobot-rtc-adapted", "lerobot-rtc-literal")
OURS = ("livevln-adaptive", "livevln-ours", "livevln-srtt", "livevln-jit")
GOAL_RATIO = 0.5  # of the best peer's after-boot waiting ...
GOAL_FLOOR_S = 0.02  # ... or at most this (docs/schedulers.md)
QUICK = {"members": 2, "episodes": 3}


def _shipped(name: str) -> dict[str, Any]:
    path = resources.files("livevln.adapters.timemodel").joinpath("profiles", f"{name}.toml")
    return tomllib.loads(path.read_text())


def member(index: int) -> Profile:
    """Member ``index`` of the family (the same on every machine)."""
    kind = KINDS[index % len(KINDS)]
    base = BASES[(index // len(KINDS)) % len(BASES)]
    rng = random.Random(f"family:{index}")
    data = _shipped(base)
    data["name"] = f"family-{index:02d}-{kind}-{base.split('-')[0]}"
    data["description"] = f"generated: {kind} latency on the {base} robot"
    inference = data["inference"]
    if kind == "heavy-tail":
        inference.update(distribution="pareto", median_s=rng.uniform(0.15, 0.6),
                         spread=rng.uniform(1.3, 2.5))
    elif kind == "bimodal":
        fast = rng.uniform(0.1, 0.4)
        slow = fast * rng.uniform(3.0, 8.0)
        values = [(slow if rng.random() < 0.15 else fast) * math.exp(rng.gauss(0.0, 0.15))
                  for _ in range(400)]
        for key in ("median_s", "spread"):
            inference.pop(key, None)
        inference.update(distribution="empirical", values=[round(v, 4) for v in values])
    elif kind == "slow-server":
        inference.update(median_s=rng.uniform(0.8, 2.0), per_frame_s=rng.uniform(0.1, 0.3))
    elif kind == "drifting":
        inference.update(median_s=rng.uniform(0.1, 0.4))
        data["drift"] = {"per_minute_s": rng.uniform(0.2, 1.0)}
    elif kind == "bursty":
        data["spikes"] = {"probability": rng.uniform(0.05, 0.2), "extra_s": rng.uniform(0.5, 3.0)}
        data["network"] = {"distribution": "normal", "median_s": rng.uniform(0.03, 0.15),
                           "spread": rng.uniform(0.01, 0.08)}
    else:  # outage
        data["outage"] = {"at_s": rng.uniform(3.0, 20.0), "duration_s": rng.uniform(1.0, 6.0)}
    return parse_profile(data, f"<family member {index}>")


def _removable(result: Any, handoff_s: float) -> float:
    """After-boot waiting a scheduler could remove: each round's gap less the dead time."""
    gaps = [r.l_gap for r in result.record.rounds if r.l_gap is not None]
    return sum(max(0.0, g - handoff_s) for g in gaps[1:])


def measure(profile: Profile, runtimes: tuple[str, ...], episodes: int, seed: int,
            motion: MotionMode) -> dict[str, dict[str, float]]:
    """Episode means of every runtime on ``profile`` (each runtime's episodes in order, so a
    runtime that carries its latency model from episode to episode does)."""
    handoff = profile.motion.handoff_s if profile.motion is not None else 0.0
    routes = episodes_for(profile, episodes, seed)
    out: dict[str, dict[str, float]] = {}
    for name in runtimes:
        carried: dict[str, Any] = {}
        rows = []
        for route in routes:
            result = run_episode(name, profile, route, seed, motion, carried=carried)
            metrics = dict(result.metrics)
            metrics["removable"] = _removable(result, handoff)
            rows.append(metrics)
        keys = ("t_wait_after_boot", "removable", "staleness", "n_late", "n_round", "t_episode")
        out[name] = {k: sum(r[k] for r in rows) / len(rows) for k in keys}
    return out


def meets(ours: float, best_peer: float) -> bool:
    return ours <= GOAL_FLOOR_S or ours <= GOAL_RATIO * best_peer


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--members", type=int, default=24,
                        help="family members, half to tune on, half held out (default: 24)")
    parser.add_argument("--episodes", type=int, default=40,
                        help="episodes per member and runtime (default: 40)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (default: 0)")
    parser.add_argument("--motion", choices=[m.value for m in MotionMode], default="discrete",
                        help="motion mode (default: discrete)")
    parser.add_argument("--tune", action="store_true",
                        help="report the tuning half instead of the held-out half")
    parser.add_argument("--quick", action="store_true",
                        help=f"a smoke run: --members {QUICK['members']} --episodes "
                             f"{QUICK['episodes']}; tests/test_benchmarks.py runs it")
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args(argv)
    half = max(1, args.members // 2)
    indices = range(half) if args.tune else range(half, max(args.members, half + 1))
    motion = MotionMode(args.motion)
    runtimes = PEERS + OURS
    which = "tuning" if args.tune else "held-out"
    print(f"## {which} members {indices.start}-{indices.stop - 1} of the family "
          f"({args.episodes} episodes each, seed {args.seed}, {motion.value} motion)\n")
    print("| member | runtime | after-boot wait s | removable s | staleness s | late rounds | "
          "T_episode s |")
    print("|---|---|---|---|---|---|---|")
    tally = {name: [0, 0, 0] for name in OURS}  # goal as written, removable goal, fresher
    for index in indices:
        profile = member(index)
        means = measure(profile, runtimes, args.episodes, args.seed, motion)
        for name in runtimes:
            m = means[name]
            late = m["n_late"] / m["n_round"] if m["n_round"] else 0.0
            print(f"| {profile.name} | {name} | {m['t_wait_after_boot']:.3f} | "
                  f"{m['removable']:.3f} | {m['staleness']:.2f} | {late:.1%} | "
                  f"{m['t_episode']:.2f} |")
        best_wait = min(means[p]["t_wait_after_boot"] for p in PEERS)
        best_removable = min(means[p]["removable"] for p in PEERS)
        for name in OURS:
            m = means[name]
            tally[name][0] += meets(m["t_wait_after_boot"], best_wait)
            tally[name][1] += meets(m["removable"], best_removable)
            tally[name][2] += m["staleness"] <= means["livevln"]["staleness"] + 1e-9
    n = len(indices)
    print(f"\nGoals on the {n} {which} members (after-boot waiting <= {GOAL_RATIO:g}x the best "
          f"peer's or <= {GOAL_FLOOR_S:g} s; peers: {', '.join(PEERS)}):\n")
    for name, (written, removable, fresher) in tally.items():
        print(f"- {name}: goal as written on {written}/{n}; on the removable part on "
              f"{removable}/{n}; plans no staler than livevln's on {fresher}/{n}")


if __name__ == "__main__":
    main()
