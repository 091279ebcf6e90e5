"""The benchmark matrix on the embedded world: runtimes x profiles x episodes, in processes."""

from __future__ import annotations

import csv
import json
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.profile import Profile, load_profile
from livevln.experiments.aggregate import summarize
from livevln.experiments.world_runner import WorldCache, WorldConfig, run_world_episode
from livevln.world.episodes import Episode, load_episodes


@dataclass(frozen=True, slots=True)
class BenchConfig:
    runtimes: tuple[str, ...]
    profiles: tuple[str, ...] = ("navida-g1", "streamvln-g1")
    split: str = "val_unseen"  # a shipped split or a VLN-CE json.gz path
    episodes: int | None = None  # the first N of the split (None: all)
    seed: int = 0
    workers: int = 1
    world: WorldConfig = field(default_factory=WorldConfig)


_CACHE: WorldCache | None = None


def _task(args: tuple[Profile, int, Episode, tuple[str, ...], int, WorldConfig]
          ) -> tuple[str, int, dict[str, dict[str, Any]], float]:
    """One episode under one profile, every runtime (the world is built once for all)."""
    global _CACHE
    profile, index, episode, runtimes, seed, world_config = args
    if _CACHE is None or _CACHE.config != world_config:
        _CACHE = WorldCache(world_config)
    started = time.perf_counter()
    out = {name: run_world_episode(name, profile, episode, index, seed, _CACHE)
           for name in runtimes}
    return profile.name, index, out, time.perf_counter() - started


def run_bench(config: BenchConfig, progress: Callable[[int], None] | None = None
              ) -> tuple[dict[str, dict[str, Any]], dict[str, float]]:
    """Run the matrix; returns one document per profile (simulate's schema plus task metrics)
    and timing facts (wall seconds, episodes per second per worker)."""
    episodes = load_episodes(config.split)
    if config.episodes is not None:
        episodes = episodes[: config.episodes]
    profiles = [load_profile(p) for p in config.profiles]
    tasks = [(p, i, ep, config.runtimes, config.seed, config.world)
             for p in profiles for i, ep in enumerate(episodes)]
    results: dict[str, dict[int, dict[str, dict[str, Any]]]] = {p.name: {} for p in profiles}
    busy = 0.0
    started = time.perf_counter()
    if config.workers <= 1:
        outputs = map(_task, tasks)
        for name, index, out, spent in outputs:
            results[name][index] = out
            busy += spent
            if progress is not None:
                progress(len(config.runtimes))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx) as pool:
            for name, index, out, spent in pool.map(_task, tasks, chunksize=1):
                results[name][index] = out
                busy += spent
                if progress is not None:
                    progress(len(config.runtimes))
    wall = time.perf_counter() - started
    n_runs = len(tasks) * len(config.runtimes)
    docs: dict[str, dict[str, Any]] = {}
    for profile in profiles:
        per_index = results[profile.name]
        entries = {name: [per_index[i][name] for i in sorted(per_index)]
                   for name in config.runtimes}
        settings = {"runtimes": list(config.runtimes), "episodes": len(episodes),
                    "seed": config.seed, "split": config.split, "scenario": "world",
                    "world": asdict(config.world)}
        docs[profile.name] = summarize(profile, settings, entries)
    timing = {"wall_s": wall, "episodes": float(n_runs),
              "episodes_per_s": n_runs / wall if wall > 0 else 0.0,
              "episodes_per_s_per_worker": n_runs / busy if busy > 0 else 0.0,
              "workers": float(max(1, config.workers))}
    return docs, timing


METRIC_COLUMNS = (
    "ne", "os", "sr", "spl", "ndtw", "sdtw", "path_length", "stop_within_2m", "collisions",
    "n_round", "t_execution", "t_wait", "t_episode", "eta_wait", "n_pause", "t_wait_boot",
    "t_wait_after_boot", "n_pause_after_boot", "n_miss", "n_backup", "n_halt", "staleness",
    "l_infer", "l_gap", "l_exec", "l_total", "n_steps",
)


def write_run(out: Path, docs: dict[str, dict[str, Any]], timing: dict[str, float],
              manifest: dict[str, Any]) -> list[Path]:
    """Results as files: one JSON per profile, a per-episode CSV, and the run manifest."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, doc in docs.items():
        path = out / f"{name}.json"
        path.write_text(json.dumps(doc))
        written.append(path)
    csv_path = out / "episodes.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["profile", "runtime", "episode", "episode_id", "outcome",
                         *METRIC_COLUMNS])
        for name, doc in docs.items():
            for runtime, entry in doc["runtimes"].items():
                for ep in entry["episodes"]:
                    m = ep["metrics"]
                    writer.writerow([name, runtime, ep["episode"], ep.get("episode_id", ""),
                                     ep.get("outcome"), *(f"{m.get(k, 0.0):.6g}"
                                                          for k in METRIC_COLUMNS)])
    written.append(csv_path)
    manifest_path = out / "manifest.json"
    manifest_path.write_text(json.dumps({**manifest, "timing": timing,
                                         "profiles": list(docs)}, indent=1))
    written.append(manifest_path)
    return written


def load_run(run_dir: Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The documents and manifest a bench wrote into ``run_dir``."""
    manifest_path = run_dir / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a bench run folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text())
    docs = {}
    for name in manifest["profiles"]:
        docs[name] = json.loads((run_dir / f"{name}.json").read_text())
    return docs, manifest


def default_runtimes() -> Sequence[str]:
    from livevln.core.variants import VARIANTS

    return tuple(VARIANTS)
