"""The benchmark matrix on the embedded world: runtimes x profiles x episodes, in processes."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable, Generator, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.profile import Profile, load_profile
from livevln.core.errors import ConfigError, LiveVLNError
from livevln.deploy.aggregate import MetricTable, document, summarize
from livevln.deploy.client import unit_rows
from livevln.deploy.motion import Carried, blended, runtime_config
from livevln.eval.floor import resolve
from livevln.eval.navigators import ORACLE, navigator_for, parse_navigator, world_for
from livevln.eval.ray_tasks import LOCAL, ray_map
from livevln.eval.spool import EpisodeSpool, SpooledEpisodes, iter_json
from livevln.eval.world_runner import (
    WorldCache,
    WorldConfig,
    check_base,
    run_world_episode,
)
from livevln.files.atomic import run_folder, write_chunks, write_text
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
    # None: the tasks run here, in `workers` processes; "local": as Ray tasks on a Ray instance
    # started on this machine with `workers` CPUs; otherwise a running cluster's address
    # (auto, host:6379, ray://host:10001), whose CPUs decide (needs the [ray] extra)
    ray: str | None = None
    # eval.navigators: "oracle", or "learned:PATH" (a checkpoint each worker loads once; the
    # world then renders the frames it reads)
    navigator: str = ORACLE

    def __post_init__(self) -> None:
        check_base(self.base)
        parse_navigator(self.navigator)
        if self.ray is not None and not self.ray.strip():
            raise ConfigError("--ray: the address is empty (leave it out to start a local "
                              "Ray instance)")
        if self.ray not in (None, LOCAL) and self.workers > 1:
            raise ConfigError(f"--workers {self.workers} with --ray {self.ray}: the cluster's "
                              "CPUs decide how many tasks run at once; --workers only sizes "
                              "a Ray instance started here (--ray alone)")


_CACHE: WorldCache | None = None


_Task = tuple[Profile, tuple[tuple[int, Episode], ...], tuple[str, ...], int, WorldConfig,
              MotionMode, str, str]
_Done = tuple[str, list[tuple[int, dict[str, dict[str, Any]]]], float]


def _episodes(args: _Task) -> Iterator[tuple[int, dict[str, dict[str, Any]]]]:
    """Episodes under one profile, in order, every runtime of the task on each (the world is
    built once for all); a runtime that carries its latency model carries it through them."""
    global _CACHE
    profile, episodes, runtimes, seed, world_config, motion, base, spec = args
    if _CACHE is None or _CACHE.config != world_config:
        _CACHE = WorldCache(world_config)
    navigator = navigator_for(spec)
    carried: Carried = {}
    for index, episode in episodes:
        yield index, {name: run_world_episode(name, profile, episode, index, seed, _CACHE, motion,
                                              base=base, carried=carried, navigator=navigator)
                      for name in runtimes}


def _task(args: _Task) -> _Done:
    """``_episodes`` of one task, their entries whole (a Ray task: its machine may be another)."""
    started = time.perf_counter()
    out = list(_episodes(args))
    return args[0].name, out, time.perf_counter() - started


_Filed = tuple[str, list[tuple[int, dict[str, dict[str, Any]]]], float, str]


def _filed_task(args: tuple[_Task, str]) -> _Filed:
    """``_task`` on this machine: each entry is written to a JSONL file in the folder given the
    moment it is done (one line an entry, in the order of the rows), and only each episode's
    metrics and outcome come back, with the file's path (so that neither this process nor
    the one that reads the results holds a long task's episodes)."""
    task, folder = args
    started = time.perf_counter()
    fd, path = tempfile.mkstemp(dir=folder, prefix="task-", suffix=".jsonl")
    rows: list[tuple[int, dict[str, dict[str, Any]]]] = []
    with os.fdopen(fd, "wb") as fh:
        for index, out in _episodes(task):
            for entry in out.values():
                fh.write(json.dumps(entry).encode("utf-8") + b"\n")
            rows.append((index, {name: {"metrics": entry["metrics"],
                                        "outcome": entry.get("outcome")}
                                 for name, entry in out.items()}))
    return task[0].name, rows, time.perf_counter() - started, path


def _lines(path: str) -> Generator[bytes, None, None]:
    """The lines of a task's file (``_filed_task``), one at a time; the file removed after."""
    try:
        with open(path, "rb") as fh:
            yield from fh
    finally:
        os.unlink(path)


def _tasks(config: BenchConfig, profiles: list[Profile], episodes: list[Episode]
           ) -> list[_Task]:
    """One task per episode of each profile for every runtime that starts each episode
    afresh; one per profile for each runtime that carries its latency model from episode to
    episode (its episodes run in order, so that a run is the same with any --workers, in
    processes or on Ray). The long tasks, a profile's episodes each, come first: started last,
    one would run alone after the others (the documents do not depend on the order)."""
    def carries(name: str, profile: Profile) -> bool:
        return runtime_config(*resolve(name, profile), config.motion).budget.carry

    long: list[_Task] = []
    short: list[_Task] = []
    numbered = tuple(enumerate(episodes))
    world = world_for(config.navigator, config.world)
    rest = (config.seed, world, config.motion, config.base, config.navigator)
    for p in profiles:
        fresh = tuple(n for n in config.runtimes if not carries(n, p))
        if fresh:
            short += [(p, (item,), fresh, *rest) for item in numbered]
        long += [(p, numbered, (n,), *rest) for n in config.runtimes if carries(n, p)]
    return long + short


def _abandon(pool: ProcessPoolExecutor) -> None:
    """An interrupted bench's pool: the tasks not started cancelled, the workers ended now."""
    # _processes is private: read defensively (a pool without it ends as shutdown says)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


def run_bench(config: BenchConfig, progress: Callable[[int], None] | None = None
              ) -> tuple[dict[str, dict[str, Any]], dict[str, float]]:
    """Run the matrix; returns one document per profile (simulate's schema plus task metrics)
    and timing facts (wall seconds, episodes per second per worker). The tasks run here, in
    processes or as Ray tasks (``config.ray``); the documents are the same in every case."""
    episodes = load_episodes(config.split)
    if config.episodes is not None:
        episodes = episodes[: config.episodes]
    profiles = [blended(load_profile(p), config.blend_turns) for p in config.profiles]
    if config.base == "velocity" or config.motion is MotionMode.CONTINUOUS:
        for profile in profiles:
            profile.require_motion()  # refused here, in one line, not inside a worker
    tasks = _tasks(config, profiles, episodes)
    # Each episode's entry goes to its profile's spool as it comes back from a worker; only its
    # metrics row (MetricTable) and its offset stay here, whatever the number of episodes.
    spools = {p.name: EpisodeSpool() for p in profiles}
    tables: dict[str, dict[str, MetricTable]] = {
        p.name: {name: MetricTable() for name in config.runtimes} for p in profiles}
    offsets: dict[str, dict[str, dict[int, int]]] = {
        p.name: {name: {} for name in config.runtimes} for p in profiles}
    busy = 0.0
    n_runs = 0
    slots = max(1, config.workers)
    startup: dict[str, float] = {}
    started = time.perf_counter()
    pool: ProcessPoolExecutor | None = None
    with contextlib.ExitStack() as stack:
        outputs: Iterator[_Done | _Filed]
        if config.ray is not None:  # ray is imported there, and only then
            cpus = config.workers if config.ray == LOCAL else None
            outputs, slots = stack.enter_context(ray_map(_task, tasks, config.ray, cpus))
            startup["ray_startup_s"] = time.perf_counter() - started  # start or join, submit
        else:  # on this machine: the tasks write their entries to files here
            folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="livevln-bench-"))
            filed = [(task, folder) for task in tasks]
            if config.workers <= 1:
                outputs = map(_filed_task, filed)
            else:
                ctx = multiprocessing.get_context("spawn")
                pool = stack.enter_context(ProcessPoolExecutor(max_workers=config.workers,
                                                               mp_context=ctx))
                outputs = pool.map(_filed_task, filed, chunksize=1)
        try:
            for name, done, spent, *filed_at in outputs:
                lines = _lines(filed_at[0]) if filed_at else None
                for index, out in done:
                    for runtime, entry in out.items():
                        offsets[name][runtime][index] = (
                            spools[name].append(entry) if lines is None
                            else spools[name].append_line(next(lines)))
                        tables[name][runtime].add(index, entry)
                    n_runs += len(out)
                    if progress is not None:
                        progress(len(out))
                if lines is not None:
                    lines.close()  # the task's file removed
                del done  # the task's entries are on disk: not held while the next one runs
                busy += spent
        except BaseException:  # Ctrl-C, SIGTERM: not after every queued task has run
            if pool is not None:
                _abandon(pool)
            raise
    wall = time.perf_counter() - started
    docs: dict[str, dict[str, Any]] = {}
    for profile in profiles:
        spooled = {name: SpooledEpisodes(spools[profile.name],
                                         (by_index[i] for i in sorted(by_index)),
                                         tables[profile.name][name].names)
                   for name, by_index in offsets[profile.name].items()}
        settings = {"runtimes": list(config.runtimes), "episodes": len(episodes),
                    "seed": config.seed, "split": config.split, "scenario": "world",
                    "world": asdict(world_for(config.navigator, config.world)),
                    "motion": config.motion.value, "base": config.base,
                    "navigator": config.navigator}
        docs[profile.name] = document(profile, settings, tables[profile.name], spooled)
    timing = {"wall_s": wall, "episodes": float(n_runs),
              "episodes_per_s": n_runs / wall if wall > 0 else 0.0,
              "episodes_per_s_per_worker": n_runs / busy if busy > 0 else 0.0,
              "workers": float(slots), **startup}
    return docs, timing


METRIC_COLUMNS = (
    "ne", "os", "sr", "spl", "ndtw", "sdtw", "path_length", "stop_within_2m", "collisions",
    "n_round", "t_execution", "t_wait", "t_episode", "eta_wait", "n_pause", "t_wait_boot",
    "t_wait_after_boot", "n_pause_after_boot", "n_miss", "n_backup", "n_halt", "n_covered",
    "n_late", "n_hedge", "staleness",
    "staleness_m", "staleness_deg", "l_infer", "l_gap", "l_exec", "l_total", "n_steps",
    "n_request", "n_failed", "n_discarded", "n_disagree", "n_stop", "mean_speed", "peak_accel",
    "rms_jerk",
)
OPTIONAL_COLUMNS = ("path_deviation",)
"""Metrics only some runs have (the velocity base's): a column only when an episode has them."""


def metric_columns(docs: dict[str, dict[str, Any]]) -> tuple[str, ...]:
    """``METRIC_COLUMNS``, then the optional metrics any episode of ``docs`` reports."""
    seen = {k for doc in docs.values() for entry in doc["runtimes"].values()
            for k in _metric_names(entry["episodes"])}
    return (*METRIC_COLUMNS, *(k for k in OPTIONAL_COLUMNS if k in seen))


def _metric_names(episodes: Sequence[dict[str, Any]]) -> Iterator[str]:
    """Every metric name of the episodes (of a spooled list: as it was written, unread)."""
    if isinstance(episodes, SpooledEpisodes):
        yield from episodes.metric_names
        return
    for ep in episodes:
        yield from ep["metrics"]


def write_run(out: Path, docs: dict[str, dict[str, Any]], timing: dict[str, float],
              manifest: dict[str, Any]) -> list[Path]:
    """Results as files: one JSON per profile, a per-episode CSV, and the run manifest. The
    JSON is written in pieces, a spooled document's episodes streamed from its spool."""
    run_folder(out, "--out")
    written = [write_chunks(out / f"{name}.json", iter_json(doc)) for name, doc in docs.items()]
    columns = metric_columns(docs)
    with io.StringIO(newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["profile", "runtime", "episode", "episode_id", "outcome", *columns])
        for name, doc in docs.items():
            for runtime, entry in doc["runtimes"].items():
                for ep in entry["episodes"]:
                    m = ep["metrics"]
                    writer.writerow([name, runtime, ep["episode"], ep.get("episode_id", ""),
                                     ep.get("outcome"), *(f"{m.get(k, 0.0):.6g}"
                                                          for k in columns)])
        written.append(write_text(out / "episodes.csv", fh.getvalue()))
    written.append(write_text(out / "manifest.json", json.dumps(
        {**manifest, "timing": timing, "profiles": list(docs)}, indent=1)))
    return written


RUN_FILES = ("manifest.json", "episodes.csv", "tables.md", "report.html")
"""What a bench run writes into its folder besides ``<profile>.json`` and ``img/*.png``."""


def clear_run(out: Path, manifest: dict[str, Any]) -> list[Path]:
    """Remove what an earlier bench run (its ``manifest``) wrote into ``out``: its profiles'
    JSON, ``RUN_FILES`` and the images of ``img/``, so that none is left beside a new run's
    (``bench --force``); files it did not write stay. The paths removed."""
    profiles = manifest.get("profiles")
    names = [n for n in profiles if isinstance(n, str)] if isinstance(profiles, list) else []
    doomed = [out / f"{n}.json" for n in names if n and Path(n).name == n and n[0] != "."]
    doomed += [out / name for name in RUN_FILES]
    img = out / "img"
    if img.is_dir() and not img.is_symlink():
        doomed += sorted(img.glob("*.png"))
    removed = []
    for path in doomed:
        if path.is_symlink() or path.is_file():
            path.unlink()
            removed.append(path)
    return removed


REPORT_METRICS = ("t_wait", "eta_wait", "n_round", "n_pause")
"""Episode means every table and the report's waiting figure read: a document without them is
not one."""
TASK_METRICS = ("ne", "os", "sr", "spl", "ndtw", "sdtw", "path_length")
"""The task table's means: every runtime of a document has all of them, or none has any."""
NOT_PROFILES = ("manifest.json", "comparison.json")


def load_run(run_dir: Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The documents and manifest a bench or a real-time run wrote into ``run_dir``, read as far
    as they go (a run may have been killed at any point): a profile whose ``<profile>.json`` is
    missing or cut is rebuilt from the run's event logs when it has them, and left out
    otherwise; a missing manifest is replaced by what the files say. ``manifest["notes"]``
    says what was incomplete or left out; ``ConfigError`` when nothing can be read."""
    notes: list[str] = []
    manifest: dict[str, Any] = {}
    manifest_path = run_dir / "manifest.json"
    if manifest_path.is_file():
        loaded, why = _read_json(manifest_path)
        if isinstance(loaded, dict):
            manifest = loaded
        else:
            notes.append(f"manifest.json: {why or 'not an object'}; the run's command and "
                         "timing are unknown")
    names = manifest.get("profiles")
    if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        names = sorted(p.stem for p in run_dir.glob("*.json") if p.name not in NOT_PROFILES)
    docs: dict[str, dict[str, Any]] = {}
    unread: dict[str, str] = {}
    for name in names:
        path = run_dir / f"{name}.json"
        loaded, why = _read_json(path) if path.is_file() else (None, "missing")
        why = why or _unusable(loaded)
        if why is None and isinstance(loaded, dict):
            docs[name], dropped = _task_metrics_whole(loaded)
            if dropped:
                notes.append(f"{name}.json: task metrics missing for {', '.join(dropped)}; "
                             "the task table is left out")
        else:
            unread[name] = why or "not a bench document"
    if (run_dir / "logs").is_dir():
        rebuilt, log_notes = docs_from_logs(run_dir, skip=set(docs))
        docs.update(rebuilt)
        notes += log_notes
        notes += [f"{name}.json: {why}; rebuilt from the event logs" for name, why in
                  unread.items() if name in rebuilt]
    notes += [f"{name}.json: {why}; left out" for name, why in unread.items()
              if name not in docs]
    if not docs:
        found = "; ".join(notes) or "no manifest.json, no <profile>.json, no logs/"
        raise ConfigError(f"{run_dir} is not a bench run folder, or nothing of it can be "
                          f"read: {found}")
    if not manifest_path.is_file():
        notes.insert(0, "no manifest.json (the run did not finish): its command and timing "
                        "are unknown")
    if not manifest:
        from_logs = (run_dir / "logs").is_dir()
        manifest = {"command": "(rebuilt from event logs)" if from_logs else "(unknown)"}
    manifest = _checked_manifest(manifest, notes)
    manifest = {**manifest, "profiles": list(docs), "notes": [*manifest["notes"], *notes]}
    return docs, manifest


def _checked_manifest(manifest: dict[str, Any], notes: list[str]) -> dict[str, Any]:
    """The manifest's fields that the tables and the report read, as the types they read them
    as (a run folder may come from anywhere): a field of another type is left out, and said in
    ``notes``; a note that is not a string is kept as its JSON."""
    checked = dict(manifest)
    for key in ("command", "livevln_version"):
        if key in checked and not isinstance(checked[key], str):
            notes.append(f"manifest.json: '{key}' is not a string; left out")
            del checked[key]
    timing = checked.get("timing", {})
    if not (isinstance(timing, dict) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in timing.values())):
        notes.append("manifest.json: 'timing' is not an object of numbers; left out")
        checked.pop("timing")
    if "config" in checked and not isinstance(checked["config"], dict):
        notes.append("manifest.json: 'config' is not an object; left out")
        del checked["config"]
    given = checked.get("notes", [])
    if not isinstance(given, list):
        notes.append("manifest.json: 'notes' is not a list; left out")
        given = []
    checked["notes"] = [n if isinstance(n, str) else json.dumps(n) for n in given]
    return checked


def _read_json(path: Path) -> tuple[Any, str | None]:
    """A JSON file's contents, or None and why not (cut, not JSON, unreadable)."""
    try:
        return json.loads(path.read_text(encoding="utf-8")), None
    except json.JSONDecodeError as exc:
        return None, f"cut or not JSON ({exc})"
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"unreadable ({exc})"


def _unusable(doc: Any) -> str | None:
    """Why ``doc`` is not a bench document the tables and the report can read (None: it is)."""
    if not isinstance(doc, dict) or not isinstance(doc.get("runtimes"), dict) \
            or not isinstance(doc.get("config"), dict):
        return "not a bench document (no 'config' and 'runtimes')"
    config = doc["config"]
    if not isinstance(config.get("profile"), dict) or not isinstance(
            config["profile"].get("name"), str) or not isinstance(config.get("episodes"), int):
        return "not a bench document ('config' lacks the profile name or 'episodes')"
    if not doc["runtimes"]:
        return "no runtime in it"
    for runtime, entry in doc["runtimes"].items():
        means = entry.get("episode_mean") if isinstance(entry, dict) else None
        ci95 = entry.get("ci95") if isinstance(entry, dict) else None
        missing = [k for k in REPORT_METRICS if not isinstance(means, dict)
                   or not isinstance(means.get(k), int | float)]
        if missing or not isinstance(ci95, dict) or "t_wait" not in ci95 \
                or not isinstance(entry.get("episodes"), list):
            what = ", ".join(missing) if missing else "ci95.t_wait or its episodes"
            return f"runtime {runtime} lacks {what}"
        if not all(isinstance(e, dict) and isinstance(e.get("episode"), int)
                   for e in entry["episodes"]):
            return f"runtime {runtime} has an episode without its index"
    return None


def _task_metrics_whole(doc: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """``doc``, with the task metrics removed from every runtime's means when one runtime
    lacks any of them (the task table reads all of them of every runtime); the runtimes that
    lacked them."""
    runtimes = doc["runtimes"]
    if not any("sr" in e["episode_mean"] for e in runtimes.values()):
        return doc, []
    short = [name for name, e in runtimes.items()
             if not all(isinstance(e["episode_mean"].get(k), int | float) for k in TASK_METRICS)]
    if not short:
        return doc, []
    cut = {name: {**e, "episode_mean": {k: v for k, v in e["episode_mean"].items()
                                        if k not in TASK_METRICS}}
           for name, e in runtimes.items()}
    return {**doc, "runtimes": cut}, short


def docs_from_logs(run_dir: Path, skip: set[str] | frozenset[str] = frozenset()
                   ) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Rebuild per-profile documents (those not in ``skip``) from the event logs of
    ``run_dir``, each log up to its last complete line, and notes on what was incomplete.

    Per runtime, the complete episodes make the tables; when a runtime has none, its cut
    episodes do (continuity metrics up to the kill). Every episode of a document then keeps the
    metrics all of them have, so that a cut episode never leaves a mean half-made."""
    from livevln.core.metrics import continuity_metrics
    from livevln.drivers.eventlog import read_log, record_from_log

    # profile -> runtime -> (complete episodes, cut episodes), in the logs' order
    grouped: dict[str, dict[str, tuple[list[dict[str, Any]], list[dict[str, Any]]]]] = {}
    notes: list[str] = []
    for path in sorted((run_dir / "logs").glob("*.jsonl")):
        try:
            contents = read_log(path)
            meta = contents.meta
            if not meta:
                notes.append(f"{path.name}: no episode line (cut at its start); left out")
                continue
            record = record_from_log(contents)
            profile_name = str(meta.get("profile", "navida-g1"))
            if profile_name in skip:
                continue
            summary_metrics = (contents.summary or {}).get("metrics")
            entry = {
                "episode": int(meta.get("episode", 0)),
                "episode_id": meta.get("episode_id", path.stem),
                "outcome": record.outcome.value if record.outcome else None,
                "reason": record.reason,
                "metrics": dict(summary_metrics or continuity_metrics(record)),
                "rounds": [r.to_dict() for r in record.rounds],
                "units": unit_rows(record),
            }
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError,
                AttributeError) as exc:  # a log another program wrote, or damaged
            notes.append(f"{path.name}: unreadable ({type(exc).__name__}: {exc}); left out")
            continue
        runtime = str(meta.get("runtime", "?"))
        if contents.summary is None:
            last = record.rounds[-1].round if record.rounds else "-"
            notes.append(f"{path.name}: incomplete, read up to round {last}")
        done, cut = grouped.setdefault(profile_name, {}).setdefault(runtime, ([], []))
        (done if contents.summary is not None else cut).append(entry)
    docs: dict[str, dict[str, Any]] = {}
    for profile_name, runtimes in grouped.items():
        entries = {runtime: done or cut for runtime, (done, cut) in runtimes.items()}
        left = [f"{profile_name}_{runtime}_ep{e['episode']}"
                for runtime, (done, cut) in runtimes.items() if done for e in cut]
        if left:
            notes.append(f"left out of the tables (incomplete, beside complete episodes of "
                         f"the same runtime): {', '.join(left)}")
        keys = set.intersection(*(set(e["metrics"]) for eps in entries.values() for e in eps))
        dropped = {k for eps in entries.values() for e in eps for k in e["metrics"]} - keys
        if dropped & set(TASK_METRICS):
            notes.append(f"{profile_name}: task metrics left out (a runtime has only "
                         "incomplete episodes)")
        missing = [k for k in REPORT_METRICS if k not in keys]
        try:
            profile = load_profile(profile_name)
        except LiveVLNError as exc:
            notes.append(f"{profile_name}: cannot rebuild from the logs ({exc}); left out")
            continue
        if missing:
            notes.append(f"{profile_name}: the logs lack {', '.join(missing)}; left out")
            continue
        for eps in entries.values():
            eps.sort(key=lambda e: e["episode"])
            for e in eps:
                e["metrics"] = {k: v for k, v in e["metrics"].items() if k in keys}
        settings = {"runtimes": list(entries), "episodes": max(len(v) for v in entries.values()),
                    "scenario": "realtime (from logs)", "split": "val_unseen"}
        docs[profile_name] = summarize(profile, settings, entries)
    return docs, notes
