"""Append-only JSONL event log of one episode (flushed line by line) and its reader."""

from __future__ import annotations

import errno
import json
import math
import os
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from livevln.core.errors import ConfigError
from livevln.core.events import End as EndCommand
from livevln.core.events import Execute, Halt, Outcome, Role, Sense
from livevln.core.records import EpisodeRecord, RoundRecord, UnitRecord
from livevln.core.units import ActionUnit, Kind


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


COUNTERS = ("n_miss", "n_halt", "n_stale", "n_disagree")
"""Episode counters that no round or unit line carries; a line is written when one changes."""


class EventLog:
    """One line per event, command, finished unit, final round and counter change; every line
    is flushed at once, so a run killed half-way leaves a log readable up to its last complete
    line, and every round or unit line in it is final (never rewritten by a later line)."""

    def __init__(self, path: Path, meta: dict[str, Any] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        try:  # never through a link put in the log's place (its target is someone's file)
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o666)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ConfigError(f"{path} is a symbolic link: the event log is not written "
                                  "through one") from exc
            raise
        self._fh: IO[str] = os.fdopen(fd, "a", encoding="utf-8")
        self._written: set[int] = set()  # rounds written
        self._rounds_done = 0
        self._units_written = 0
        self._counters: dict[str, int] | None = None
        self.write({"line": "episode", **(meta or {})})

    def write(self, line: dict[str, Any]) -> None:
        self._fh.write(json.dumps({k: _clean(v) for k, v in line.items()}) + "\n")
        self._fh.flush()

    def event(self, t: float, event: Any) -> None:
        """A core event, as it is handed to the core at ``t``."""
        fields = {k: getattr(event, k) for k in ("round", "seq", "reason") if hasattr(event, k)}
        if getattr(event, "t_start", None) is not None:  # a unit the robot began after its Execute
            fields["t_start"] = event.t_start
        self.write({"line": "event", "t": t, "event": type(event).__name__, **fields})

    def command(self, t: float, command: Any) -> None:
        line: dict[str, Any] = {"line": "command", "t": t, "command": type(command).__name__}
        if isinstance(command, Sense):
            line.update(round=command.round, pending=[str(u) for u in command.pending],
                        progress=command.progress)
        elif isinstance(command, Execute):
            line.update(seq=command.seq, unit=str(command.unit), role=command.role.value,
                        source_round=command.source_round)
        elif isinstance(command, Halt | EndCommand):
            line.update(reason=command.reason)
            if isinstance(command, EndCommand):
                line.update(outcome=command.outcome.value)
        self.write(line)

    def unit(self, record: UnitRecord) -> None:
        self.write({"line": "unit", **record.to_dict()})

    def sync(self, record: EpisodeRecord, open_rounds: Collection[int] = ()) -> None:
        """Write what became final since the last call: finished units (a STOP, a unit cut
        by the end), rounds not in ``open_rounds`` (the core's ``Runtime.open_rounds``: a
        round stays open while it may still run units), and the counters if they changed.
        Call it after every event the core handled; after the end, nothing is open."""
        units = record.units
        while self._units_written < len(units) and units[self._units_written].t_done is not None:
            self.unit(units[self._units_written])
            self._units_written += 1
        rounds = record.rounds
        while self._rounds_done < len(rounds) and rounds[self._rounds_done].round in self._written:
            self._rounds_done += 1  # every round before this one is written: skip them
        for r in rounds[self._rounds_done:]:
            if r.round not in self._written and r.round not in open_rounds:
                self.write({"line": "round", **r.to_dict()})
                self._written.add(r.round)
        counters = {name: int(getattr(record, name)) for name in COUNTERS}
        if counters != self._counters:
            self.write({"line": "counters", **counters})
            self._counters = counters

    def close(self, record: EpisodeRecord | None = None, extra: dict[str, Any] | None = None
              ) -> None:
        """End the log; with the ended episode's record, the rest of it and its summary line
        (``summary_of(record)`` and ``extra``)."""
        if record is not None:
            self.sync(record)
            self.write({"line": "summary", **summary_of(record), **(extra or {})})
        self._fh.close()


def summary_of(record: EpisodeRecord) -> dict[str, Any]:
    """What a log's summary line must hold for ``record_from_log`` to rebuild the record."""
    return {"t_end": record.t_end, "outcome": record.outcome.value if record.outcome else None,
            "reason": record.reason, "t_wait": record.t_wait}


@dataclass(slots=True)
class LogContents:
    meta: dict[str, Any]
    rounds: list[dict[str, Any]] = field(default_factory=list)
    units: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    counters: dict[str, Any] = field(default_factory=dict)  # the last counters line
    truncated: bool = False  # the last line was cut (the run was killed while writing)


def read_log(path: Path) -> LogContents:
    """Read a log, tolerating a cut last line; lines after it are not trusted."""
    contents = LogContents(meta={})
    with path.open(encoding="utf-8") as fh:
        for line in fh:
            try:
                item = json.loads(line)
            except json.JSONDecodeError:
                contents.truncated = True
                break
            kind = item.pop("line", None)
            if kind == "episode":
                contents.meta = item
            elif kind == "round":
                contents.rounds.append(item)
            elif kind == "unit":
                contents.units.append(item)
            elif kind == "summary":
                contents.summary = item
            elif kind == "counters":
                contents.counters = item
            else:
                contents.events.append(item)
    return contents


_ROUND_FIELDS = set(RoundRecord.__slots__)


def record_from_log(contents: LogContents) -> EpisodeRecord:
    """Rebuild the core's record from a (possibly partial) log: complete rounds and units."""
    record = EpisodeRecord(runtime=str(contents.meta.get("runtime", "?")))
    # Rounds are logged when they become final, which is not always in round order.
    for r in sorted(contents.rounds, key=lambda line: int(line["round"])):
        record.rounds.append(RoundRecord(**{k: v for k, v in r.items() if k in _ROUND_FIELDS}))
    for u in contents.units:
        unit = ActionUnit(Kind(u["kind"]), int(u["steps"]))
        record.units.append(UnitRecord(u["seq"], unit, Role(u["role"]), u["source_round"],
                                       u["t_issue"], u["t_obs"], u["t_done"]))
    last = [u.t_done for u in record.units if u.t_done is not None]
    if contents.summary is not None:
        record.t_end = contents.summary.get("t_end")
        outcome = contents.summary.get("outcome")
        record.outcome = Outcome(outcome) if outcome else None
        record.t_wait = float(contents.summary.get("t_wait", 0.0))
        record.reason = str(contents.summary.get("reason", ""))
    else:
        # Cut short: the episode ends at the last thing the log is sure of.
        record.t_end = max(last) if last else 0.0
        record.outcome = Outcome.ERROR
        record.reason = "log ends before the episode did"
        t_exec = sum(u.t_done - u.t_issue for u in record.units if u.t_done is not None)
        record.t_wait = max(0.0, record.t_end - t_exec)
    for name in COUNTERS:
        setattr(record, name, int(contents.counters.get(name, 0)))
    if "n_halt" not in contents.counters:  # a log written before counters lines existed
        record.n_halt = sum(1 for e in contents.events if e.get("command") == "Halt")
    return record
