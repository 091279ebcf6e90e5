"""``livevln export --mcap``: one episode of a run folder (bench, demo, run, loopback), or one
event log, as an MCAP recording for Foxglove."""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from livevln.core.errors import ConfigError
from livevln.deploy.client import episode_log
from livevln.deploy.mcap_file import McapFile
from livevln.deploy.timeline import Tape, tape_from_log, units_from_rows, write_tape
from livevln.drivers.eventlog import read_log


@dataclass(slots=True)
class Exported:
    """What was written: the episode, its messages per topic, its time span."""

    label: str
    counts: dict[str, int]
    duration_s: float
    t0: float  # the episode's time 0 on the file's clock (0: virtual time)
    notes: list[str] = field(default_factory=list)  # what the file lacks, and why


@dataclass(frozen=True, slots=True)
class Source:
    """The episode to export: its bench entry and document config (when the run has them)
    and its event log (when it was logged)."""

    profile: str
    runtime: str
    episode: int
    entry: dict[str, Any] | None
    config: dict[str, Any]
    log: Path | None


def export_mcap(run: Path, out: Path, *, profile: str | None = None,
                runtime: str | None = None, episode: int | None = None,
                frames: bool = True) -> Exported:
    """Write the episode of ``run`` (a run folder or an event log) chosen by ``profile``,
    ``runtime`` and ``episode`` (defaults: the first of each) to ``out``."""
    source = find_source(run, profile, runtime, episode)
    notes: list[str] = []
    tape = episode_tape(source, frames, notes)
    t0, scale = _t0(source)
    with McapFile(out) as mcap:
        write_tape(mcap, tape, t0, scale)
        counts = dict(mcap.counts)
    return Exported(tape.label, counts, tape.t_end, t0, notes)


def find_source(run: Path, profile: str | None, runtime: str | None, episode: int | None
                ) -> Source:
    if run.is_file():
        return _from_log(run, profile, runtime, episode)
    if not run.is_dir():
        raise ConfigError(f"{run}: no such run folder or event log")
    from livevln.eval.bench import load_run

    docs, manifest = load_run(run)
    name = _choose("--profile", profile, list(docs))
    doc = docs[name]
    ran = _choose("--runtime", runtime, list(doc["runtimes"]))
    entries = doc["runtimes"][ran]["episodes"]
    indices = [int(e["episode"]) for e in entries]
    index = indices[0] if episode is None else episode
    if index not in indices:
        raise ConfigError(f"--episode must be one of {ran}'s episodes "
                          f"({', '.join(map(str, indices))}), got {index}")
    entry = entries[indices.index(index)]
    config = {**doc.get("config", {}), **({"split": manifest["split"]}
                                           if isinstance(manifest.get("split"), str) else {})}
    log = episode_log(run, name, ran, index)
    return Source(name, ran, index, entry, config, log if log.is_file() else None)


def _from_log(path: Path, profile: str | None, runtime: str | None, episode: int | None
              ) -> Source:
    """An event log; its run folder's document too when it sits in one (``RUN/logs/``)."""
    try:
        meta = read_log(path).meta
    except (UnicodeDecodeError, AttributeError, TypeError):  # text that is not JSON objects
        meta = {}
    if not meta:
        raise ConfigError(f"{path} is not a livevln event log (no episode line)")
    asked = {"--profile": (profile, meta.get("profile")), "--runtime": (runtime,
                                                                        meta.get("runtime")),
             "--episode": (episode, meta.get("episode"))}
    for option, (wanted, logged) in asked.items():
        if wanted is not None and wanted != logged:
            raise ConfigError(f"{option} {wanted}: the event log {path.name} is of {logged}")
    name, ran, index = str(meta.get("profile")), str(meta.get("runtime")), int(
        meta.get("episode", 0))
    entry, config = None, {}
    run_dir = path.parent.parent
    if path.parent.name == "logs" and (run_dir / f"{name}.json").is_file():
        try:
            found = find_source(run_dir, name, ran, index)
            entry, config = found.entry, found.config
        except ConfigError:  # the log alone still makes a recording
            pass
    return Source(name, ran, index, entry, config, path)


def _choose(option: str, wanted: str | None, names: list[str]) -> str:
    if wanted is None:
        return names[0]
    if wanted not in names:
        raise ConfigError(f"{option} {wanted}: the run has {', '.join(names)}")
    return wanted


def episode_tape(source: Source, frames: bool, notes: list[str]) -> Tape:
    """The episode's tape: its log's rounds, units and halts (or its bench entry's), its speed
    trace, and its poses and camera frames where the world can replay it."""
    label = f"{source.runtime} ep {source.episode + 1}"
    entry = source.entry
    if source.log is not None:
        contents = read_log(source.log)
        tape = tape_from_log(contents, label)
    elif entry is not None:
        tape = Tape(label, rounds=list(entry.get("rounds", [])),
                    units=units_from_rows(entry.get("units", [])),
                    meta={k: entry.get(k) for k in ("episode", "episode_id", "outcome",
                                                    "reason", "metrics")})
        end = float(entry.get("metrics", {}).get("t_episode", 0.0) or 0.0)
        level = "error" if entry.get("outcome") == "error" else "info"
        tape.notes.append((end, level, f"episode ended: {entry.get('outcome')} "
                                       f"({entry.get('reason', '')})"))
    else:
        raise ConfigError("nothing to export: neither an event log nor a bench entry")
    tape.meta.update(profile=source.profile, runtime=source.runtime)
    if entry is None:
        notes.append("no poses: the event log's run folder has no bench document")
        return tape
    tape.speeds = [(float(t), float(v), float(w)) for t, v, w in entry.get("speeds", [])]
    if not _replayed(tape, source, entry, frames, notes):
        tape.path = headed(entry.get("trajectory", []))
    return tape


def _replayed(tape: Tape, source: Source, entry: dict[str, Any], frames: bool,
              notes: list[str]) -> bool:
    """Timed poses (and frames) from the world, for a simulated robot's units base."""
    scenario = source.config.get("scenario")
    if scenario == "field" or source.config.get("robot", "sim") != "sim":
        notes.append("no timed poses: a real robot's trajectory is its odometry's path, "
                     "kept without times (record with `run --record-mcap` for poses and "
                     "frames)")
        return False
    if importlib.util.find_spec("mujoco") is None:
        notes.append("no timed poses or frames: replaying the world needs the [sim] extra")
        return False
    from livevln.eval.replay import add_world

    if add_world(tape, source.config, entry, frames):
        return True
    notes.append("no timed poses or frames: the episode does not replay in the world (a "
                 "velocity base's path comes from its physics)")
    return False


def headed(points: list[Any]) -> list[tuple[float, float, float]]:
    """A path of (x, y) points with the heading of travel at each (the last one's kept where
    the robot did not move)."""
    out: list[tuple[float, float, float]] = []
    yaw = 0.0
    for i, (x, y) in enumerate(points):
        if i + 1 < len(points):
            nx, ny = points[i + 1]
            if math.hypot(nx - x, ny - y) > 1e-6:
                yaw = math.atan2(ny - y, nx - x)
        out.append((float(x), float(y), yaw))
    return out


def _t0(source: Source) -> tuple[float, float]:
    """Where the episode starts on the wall clock, and the wall seconds of its profile
    second: a real-time run's ``t0_unix`` (summary line or bench entry) and time scale; (0,
    1) for virtual time."""
    scale = float(source.config.get("time_scale", 1.0) or 1.0)
    if source.log is not None:
        contents = read_log(source.log)
        scale = float(contents.meta.get("time_scale", scale) or 1.0)
        summary = contents.summary or {}
        if isinstance(summary.get("t0_unix"), int | float):
            return float(summary["t0_unix"]), scale
    if source.entry is not None and isinstance(source.entry.get("t0_unix"), int | float):
        return float(source.entry["t0_unix"]), scale
    return 0.0, 1.0
