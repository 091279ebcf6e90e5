"""What the runtimes decide, as hashes: one sha256 over every round and unit record of a run.

A refactoring of the core (or of the drivers, the motion chain, the world) that must not change
behaviour keeps these hashes: save them before (``--save before.json``), check after
(``--check before.json``, exit 1 naming every run that changed). Two sets of runs:

- timing-only, in virtual time: every named runtime x every shipped profile x ``--episodes``
  route episodes (200 by default), each runtime's episodes in order (runtimes that carry their
  latency model carry it through them, as ``livevln simulate`` runs them);
- the embedded world, as ``livevln bench`` runs it: every named runtime on the first
  ``--world-episodes`` episodes of val_unseen (100 by default) under navida-g1.

A hash covers each episode's outcome, reason, every ``RoundRecord`` and every ``UnitRecord``
(their ``to_dict``, floats written exactly by ``repr``), in order. Nothing is timed.

    python benchmarks/record_hashes.py --save /tmp/before.json   # about 20 minutes on 2 cores
    python benchmarks/record_hashes.py --check /tmp/before.json   # runtimes added since: "new"
    python benchmarks/record_hashes.py --quick                   # 3 episodes of each, seconds
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.profile import builtin_profiles, load_profile
from livevln.core.records import EpisodeRecord
from livevln.core.variants import VARIANTS, canonical
from livevln.deploy.motion import Carried
from livevln.eval.runner import episodes_for, run_episode


def renamed(key: str) -> str:
    """A saved key under its runtime's name today (``variants.ALIASES``: an old name)."""
    head, _, runtime = key.rpartition("/")
    return f"{head}/{canonical(runtime)}"


def record_lines(record: EpisodeRecord) -> Iterable[str]:
    yield json.dumps([record.outcome.value if record.outcome else None, record.reason])
    for r in record.rounds:
        yield json.dumps(r.to_dict(), sort_keys=True, default=str)
    for u in record.units:
        yield json.dumps(u.to_dict(), sort_keys=True)


def entry_lines(entry: dict[str, Any]) -> Iterable[str]:
    """A world episode's entry (``run_world_episode``): its outcome, rounds, units and path."""
    yield json.dumps([entry.get("outcome"), entry.get("reason")])
    for key in ("rounds", "units", "trajectory"):
        for item in entry.get(key, []):
            yield json.dumps(item, sort_keys=True, default=str)


def timing_hashes(episodes: int, seed: int = 0) -> dict[str, str]:
    out = {}
    for name in builtin_profiles():
        profile = load_profile(name)
        routes = episodes_for(profile, episodes, seed)
        carried: Carried = {}
        for runtime in VARIANTS:
            digest = hashlib.sha256()
            for episode in routes:
                result = run_episode(runtime, profile, episode, seed, carried=carried)
                for line in record_lines(result.record):
                    digest.update(line.encode() + b"\n")
            out[f"timing/{name}/{runtime}"] = digest.hexdigest()
        print(f"timing-only {name}: {len(VARIANTS)} runtimes x {episodes} episodes",
              file=sys.stderr)
    return out


def world_hashes(episodes: int, seed: int = 0) -> dict[str, str]:
    from livevln.eval.world_runner import WorldCache, WorldConfig, run_world_episode
    from livevln.world.episodes import load_episodes

    profile = load_profile("navida-g1")
    cache = WorldCache(WorldConfig())
    chosen = load_episodes("val_unseen")[:episodes]
    out = {}
    for runtime in VARIANTS:
        digest = hashlib.sha256()
        carried: Carried = {}
        for index, episode in enumerate(chosen):
            entry = run_world_episode(runtime, profile, episode, index, seed, cache,
                                      carried=carried)
            for line in entry_lines(entry):
                digest.update(line.encode() + b"\n")
        out[f"world/navida-g1/{runtime}"] = digest.hexdigest()
        print(f"world {runtime}: {len(chosen)} episodes", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200,
                        help="route episodes per runtime and profile (default 200)")
    parser.add_argument("--world-episodes", type=int, default=100,
                        help="val_unseen episodes per runtime in the world (default 100; 0: none)")
    parser.add_argument("--quick", action="store_true", help="3 episodes of each")
    parser.add_argument("--save", type=Path, help="write the hashes to this JSON file")
    parser.add_argument("--check", type=Path,
                        help="compare with hashes saved by --save; exit 1 on any difference")
    args = parser.parse_args(argv)
    episodes, world = (3, 3) if args.quick else (args.episodes, args.world_episodes)
    hashes = timing_hashes(episodes)
    if world > 0:
        hashes |= world_hashes(world)
    total = hashlib.sha256("".join(f"{k} {v}\n" for k, v in sorted(hashes.items())).encode())
    print(f"{len(hashes)} runs, combined sha256 {total.hexdigest()}")
    if args.save is not None:
        args.save.write_text(json.dumps({"episodes": episodes, "world_episodes": world,
                                         "hashes": hashes}, indent=1, sort_keys=True))
    if args.check is not None:
        saved = json.loads(args.check.read_text())
        if (saved["episodes"], saved["world_episodes"]) != (episodes, world):
            print(f"{args.check} was saved with {saved['episodes']} and "
                  f"{saved['world_episodes']} episodes: run with the same", file=sys.stderr)
            return 2
        before = {renamed(k): v for k, v in saved["hashes"].items()}
        changed = sorted(k for k in before if before[k] != hashes.get(k))
        for key in changed:
            print(f"changed: {key}")
        for key in sorted(hashes.keys() - before.keys()):
            print(f"new: {key}")
        print(f"{len(before) - len(changed)} of {len(before)} saved runs identical")
        return 1 if changed else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
