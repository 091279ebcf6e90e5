"""The benchmark matrix on the embedded world: runtimes x profiles x episodes, in processes."""

from __future__ import annotations

import csv
import json
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.profile import Profile, load_profile
from livevln.experiments.aggregate import summarize
from livevln.experiments.client import unit_rows
from livevln.experiments.motion import blended
from livevln.experiments.world_runner import (
    WorldCache,
    WorldConfig,
    check_base,
    run_world_episode,
)
from livevln.motion.chain import MotionMode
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
    motion: MotionMode = MotionMode.DISCRETE
    blend_turns: bool = False  # continuous: start a committed turn while braking into it
    base: str = "units"  # world_runner.BASES: units applied at their ends, or a velocity base

    def __post_init__(self) -> None:
        check_base(self.base)


_CACHE: WorldCache | None = None


_Task = tuple[Profile, int, Episode, tuple[str, ...], int, WorldConfig, MotionMode, str]


def _task(args: _Task) -> tuple[str, int, dict[str, dict[str, Any]], float]:
    """One episode under one profile, every runtime (the world is built once for all)."""
    global _CACHE
    profile, index, episode, runtimes, seed, world_config, motion, base = args
    if _CACHE is None or _CACHE.config != world_config:
        _CACHE = WorldCache(world_config)
    started = time.perf_counter()
    out = {name: run_world_episode(name, profile, episode, index, seed, _CACHE, motion,
                                   base=base)
           for name in runtimes}
    return profile.name, index, out, time.perf_counter() - started


def run_bench(config: BenchConfig, progress: Callable[[int], None] | None = None
              ) -> tuple[dict[str, dict[str, Any]], dict[str, float]]:
    """Run the matrix; returns one document per profile (simulate's schema plus task metrics)
    and timing facts (wall seconds, episodes per second per worker)."""
    episodes = load_episodes(config.split)
    if config.episodes is not None:
        episodes = episodes[: config.episodes]
    profiles = [blended(load_profile(p), config.blend_turns) for p in config.profiles]
    if config.base == "velocity" or config.motion is MotionMode.CONTINUOUS:
        for profile in profiles:
            profile.require_motion()  # refused here, in one line, not inside a worker
    tasks: list[_Task] = [(p, i, ep, config.runtimes, config.seed, config.world,
                           config.motion, config.base)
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
                    "world": asdict(config.world), "motion": config.motion.value,
                    "base": config.base}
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
    "l_infer", "l_gap", "l_exec", "l_total", "n_steps", "n_request", "n_failed", "n_discarded",
    "n_disagree", "n_stop", "mean_speed", "peak_accel", "rms_jerk",
)
OPTIONAL_COLUMNS = ("path_deviation",)
"""Metrics only some runs have (the velocity base's): a column only when an episode has them."""


def metric_columns(docs: dict[str, dict[str, Any]]) -> tuple[str, ...]:
    """``METRIC_COLUMNS``, then the optional metrics any episode of ``docs`` reports."""
    seen = {k for doc in docs.values() for entry in doc["runtimes"].values()
            for ep in entry["episodes"] for k in ep["metrics"]}
    return (*METRIC_COLUMNS, *(k for k in OPTIONAL_COLUMNS if k in seen))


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
    columns = metric_columns(docs)
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["profile", "runtime", "episode", "episode_id", "outcome", *columns])
        for name, doc in docs.items():
            for runtime, entry in doc["runtimes"].items():
                for ep in entry["episodes"]:
                    m = ep["metrics"]
                    writer.writerow([name, runtime, ep["episode"], ep.get("episode_id", ""),
                                     ep.get("outcome"), *(f"{m.get(k, 0.0):.6g}"
                                                          for k in columns)])
    written.append(csv_path)
    manifest_path = out / "manifest.json"
    manifest_path.write_text(json.dumps({**manifest, "timing": timing,
                                         "profiles": list(docs)}, indent=1))
    written.append(manifest_path)
    return written


def load_run(run_dir: Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The documents and manifest a bench or a real-time run wrote into ``run_dir``; a run
    killed before writing them is rebuilt from its JSONL event logs."""
    manifest_path = run_dir / "manifest.json"
    if not manifest_path.is_file() and (run_dir / "logs").is_dir():
        return docs_from_logs(run_dir)
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a bench run folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text())
    docs = {}
    for name in manifest["profiles"]:
        docs[name] = json.loads((run_dir / f"{name}.json").read_text())
    return docs, manifest


def docs_from_logs(run_dir: Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Rebuild per-profile documents from event logs, up to each log's last complete line."""
    from livevln.core.metrics import continuity_metrics
    from livevln.drivers.eventlog import read_log, record_from_log

    grouped: dict[str, dict[str, list[dict[str, Any]]]] = {}
    notes: list[str] = []
    for path in sorted((run_dir / "logs").glob("*.jsonl")):
        contents = read_log(path)
        record = record_from_log(contents)
        meta = contents.meta
        profile = str(meta.get("profile", "navida-g1"))
        runtime = str(meta.get("runtime", "?"))
        entry = {
            "episode": int(meta.get("episode", 0)),
            "episode_id": meta.get("episode_id", path.stem),
            "outcome": record.outcome.value if record.outcome else None,
            "reason": record.reason,
            "metrics": (contents.summary or {}).get("metrics") or continuity_metrics(record),
            "rounds": [r.to_dict() for r in record.rounds],
            "units": unit_rows(record),
        }
        if contents.summary is None:
            notes.append(f"{path.name}: incomplete, read up to round "
                         f"{record.rounds[-1].round if record.rounds else '-'}")
        grouped.setdefault(profile, {}).setdefault(runtime, []).append(entry)
    docs = {}
    for profile_name, entries in grouped.items():
        for eps in entries.values():
            eps.sort(key=lambda e: e["episode"])
        settings = {"runtimes": list(entries), "episodes": max(len(v) for v in entries.values()),
                    "scenario": "realtime (from logs)", "split": "val_unseen"}
        docs[profile_name] = summarize(load_profile(profile_name), settings, entries)
    if not docs:
        raise FileNotFoundError(f"{run_dir}/logs holds no event logs")
    manifest = {"command": "(rebuilt from event logs)", "profiles": list(docs), "notes": notes}
    return docs, manifest

