"""What a profile is fitted from: the rounds and units of `livevln run` event logs, or a CSV of
measured latencies, read into plain samples (``profile fit``; docs/profiles.md)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

from livevln.core.errors import ProfileError
from livevln.drivers.eventlog import LogContents, read_log

CSV_PARTS = ("sense", "network", "inference")
"""The named columns a CSV of latencies may have (with or without an ``_s`` suffix); a CSV of
one column is the whole latency of a request, whatever its header."""
MIN_SAMPLES = 5
"""Fewer measurements of a part than this fit nothing: refused."""
MAX_CSV_BYTES = 16 << 20


@dataclass(frozen=True, slots=True)
class Request:
    """One answered request of a log: its round-trip time and what it carried."""

    l_infer: float  # t_recv - t_send: the round trip and the model time together
    frames: int  # the current frame plus one per primitive step run since the last request
    units: int  # units in the reply


@dataclass(frozen=True, slots=True)
class UnitRun:
    """One unit the robot ran from start to end: its kind (forward or turn), steps, seconds."""

    kind: str
    steps: int
    duration_s: float


@dataclass(slots=True)
class Measured:
    """Everything a fit reads. ``requests`` carry frame and unit counts (logs); ``latency``
    holds plain latencies without them (a CSV's inference column, or its only column)."""

    source: str  # for humans: "2 event logs (24 rounds, 70 units)"
    sense: list[float] = field(default_factory=list)
    network: list[float] = field(default_factory=list)
    requests: list[Request] = field(default_factory=list)
    latency: list[float] = field(default_factory=list)
    whole: bool = False  # the CSV's one column: sense + network + inference in one number
    units: list[UnitRun] = field(default_factory=list)
    handoffs: list[float] = field(default_factory=list)  # first unit's start - max(reply, empty)
    profile: str | None = None  # the profile the logs' run named (the default --base)
    motion: str = "discrete"  # the logs' motion mode: unit durations fit only when discrete


def log_paths(paths: list[Path]) -> list[Path]:
    """The JSONL logs named: files as given, a folder's ``*.jsonl`` (a run folder's
    ``logs/``); a path that is neither is refused."""
    out: list[Path] = []
    for path in paths:
        if path.is_dir():
            folder = path / "logs" if (path / "logs").is_dir() else path
            found = sorted(folder.glob("*.jsonl"))
            if not found:
                raise ProfileError(f"{path}: no *.jsonl event log in it")
            out.extend(found)
        elif path.is_file():
            out.append(path)
        else:
            raise ProfileError(f"{path}: no such file or folder")
    return out


def from_logs(paths: list[Path]) -> Measured:
    """The requests, sensing times, unit runs and handoff dead times of event logs."""
    files = log_paths(paths)
    measured = Measured(source="")
    modes: set[str] = set()
    profiles: set[str] = set()
    n_rounds = 0
    for path in files:
        try:
            contents = read_log(path)
        except UnicodeDecodeError:
            raise ProfileError(f"{path}: not a livevln event log (not UTF-8 text)") from None
        if not contents.meta:
            raise ProfileError(f"{path}: not a livevln event log (its first line is not an "
                               "'episode' line)")
        modes.add(str(contents.meta.get("motion", "discrete")))
        if isinstance(contents.meta.get("profile"), str):
            profiles.add(contents.meta["profile"])
        try:
            n_rounds += _read_episode(contents, measured)
        except (KeyError, TypeError, ValueError) as exc:
            raise ProfileError(f"{path}: a round or unit line is not one `livevln run` writes "
                               f"({type(exc).__name__}: {exc})") from None
    measured.motion = "continuous" if "continuous" in modes else "discrete"
    measured.profile = profiles.pop() if len(profiles) == 1 else None
    measured.source = (f"{len(files)} event log{'s' if len(files) != 1 else ''} "
                       f"({n_rounds} answered rounds, {len(measured.units)} units)")
    if len(measured.requests) < MIN_SAMPLES:
        raise ProfileError(f"{measured.source}: at least {MIN_SAMPLES} answered rounds are "
                           "needed to fit a profile")
    return measured


def _read_episode(contents: LogContents, measured: Measured) -> int:
    """Add one log's requests, sensing times, unit runs and handoffs; its answered rounds."""
    n_rounds = 0
    done = sorted((float(u["t_done"]), int(u["steps"])) for u in contents.units
                  if u.get("t_done") is not None)
    for u in contents.units:
        if u.get("t_done") is None or u.get("kind") == "stop":
            continue
        kind = "forward" if u["kind"] == "forward" else "turn"
        measured.units.append(UnitRun(kind, int(u["steps"]),
                                      float(u["t_done"]) - float(u["t_issue"])))
    steps_before = 0
    for r in sorted(contents.rounds, key=lambda line: int(line["round"])):
        t_sense = float(r["t_sense"])
        steps = sum(s for t, s in done if t <= t_sense + 1e-9)
        frames, steps_before = max(0, steps - steps_before) + 1, steps
        if r.get("t_send") is None or r.get("t_recv") is None:
            continue  # failed or never answered: nothing measured
        l_infer = float(r["t_recv"]) - float(r["t_send"])
        if not (math.isfinite(l_infer) and math.isfinite(t_sense)) or l_infer < 0:
            raise ValueError(f"round {r['round']} was answered before it was sent")
        n_rounds += 1
        measured.sense.append(max(0.0, float(r["t_send"]) - t_sense))
        measured.requests.append(Request(l_infer, frames, int(r.get("n_units") or 0)))
        if r.get("applied") and None not in (r.get("t_issue"), r.get("t_done"),
                                              r.get("t_empty")):
            t_issue, t_done = float(r["t_issue"]), float(r["t_done"])
            ready = max(float(r["t_recv"]), float(r["t_empty"]))
            if t_done > t_issue >= ready:  # a round whose first unit moved
                measured.handoffs.append(t_issue - ready)
    return n_rounds


def _number(cell: str, where: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise ProfileError(f"{where}: {cell.strip()!r} is not a number of seconds") from None
    if not math.isfinite(value) or not 0.0 <= value <= 3600.0:
        raise ProfileError(f"{where}: {cell.strip()!r} is not a latency (seconds between 0 "
                           "and 3600)")
    return value


def _header(cells: list[str], path: Path, line: int) -> list[str]:
    names = [c.strip().lower().removesuffix("_s") for c in cells]
    if len(names) == 1:
        return ["latency"]
    for name in names:
        if name not in CSV_PARTS:
            raise ProfileError(f"{path}:{line}: column {name!r} is not one of "
                               f"{', '.join(CSV_PARTS)} (a CSV of one column is the whole "
                               "latency of a request, whatever its name)")
    if len(set(names)) != len(names):
        raise ProfileError(f"{path}:{line}: a column is named twice")
    return names


def from_csv(path: Path) -> Measured:
    """Measured latencies in seconds, one request a line: one column (the whole latency:
    capture to reply), or named columns among sense, network, inference. A header line is
    optional for one column; blank lines and lines starting with '#' are skipped."""
    if not path.is_file():
        raise ProfileError(f"{path}: no such file")
    if path.stat().st_size > MAX_CSV_BYTES:
        raise ProfileError(f"{path}: over {MAX_CSV_BYTES >> 20} MiB: not a CSV of latencies")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not UTF-8 text") from None
    columns: list[str] | None = None
    values: dict[str, list[float]] = {}
    for line, cells in enumerate(csv.reader(text.splitlines()), start=1):
        if not cells or not "".join(cells).strip() or cells[0].lstrip().startswith("#"):
            continue
        if columns is None:
            try:
                [float(c) for c in cells]
            except ValueError:
                columns = _header(cells, path, line)
                continue
            if len(cells) > 1:
                raise ProfileError(f"{path}:{line}: several columns need a header line naming "
                                   f"them ({', '.join(CSV_PARTS)})")
            columns = ["latency"]
        if len(cells) != len(columns):
            raise ProfileError(f"{path}:{line}: {len(cells)} values, the header names "
                               f"{len(columns)}")
        for name, cell in zip(columns, cells, strict=True):
            values.setdefault(name, []).append(_number(cell, f"{path}:{line}"))
    if columns is None:
        raise ProfileError(f"{path}: no measurements in it")
    n = len(next(iter(values.values()), []))
    if n < MIN_SAMPLES:
        raise ProfileError(f"{path}: {n} measurement{'s' if n != 1 else ''}: at least "
                           f"{MIN_SAMPLES} are needed to fit a profile")
    if "latency" not in values and "inference" not in values:
        raise ProfileError(f"{path}: no inference column: the model time is what a profile "
                           "needs most (name it, or give one column of whole latencies)")
    measured = Measured(source=f"{path.name} ({n} measured latencies)")
    measured.sense = values.get("sense", [])
    measured.network = values.get("network", [])
    measured.latency = values.get("latency", values.get("inference", []))
    measured.whole = "latency" in values
    return measured
