"""Append-only JSONL event log of one episode (flushed line by line) and its reader."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from livevln.core.events import End as EndCommand
from livevln.core.events import Execute, Halt, Outcome, Role, Sense
from livevln.core.records import EpisodeRecord, RoundRecord, UnitRecord
from livevln.core.units import ActionUnit, Kind


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class EventLog:
    """One line per event, command, finished unit and round; every line is flushed at once, so
    a run killed half-way leaves a log readable up to its last complete line."""

    def __init__(self, path: Path, meta: dict[str, Any] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh: IO[str] = path.open("a", encoding="utf-8")
        self._written_rounds: set[int] = set()
        self.write({"line": "episode", **(meta or {})})

    def write(self, line: dict[str, Any]) -> None:
        self._fh.write(json.dumps({k: _clean(v) for k, v in line.items()}) + "\n")
        self._fh.flush()

    def event(self, t: float, name: str, **fields: Any) -> None:
        self.write({"line": "event", "t": t, "event": name, **fields})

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

    def rounds(self, record: EpisodeRecord, final: bool = False) -> None:
        """Log every round that is complete (its last unit done), or all of them at the end."""
        for r in record.rounds:
            if r.round in self._written_rounds:
                continue
            newest = record.rounds[-1].round
            complete = r.t_done is not None and r.round < newest
            if final or complete or r.failed is not None:
                self.write({"line": "round", **r.to_dict()})
                self._written_rounds.add(r.round)

    def close(self, record: EpisodeRecord | None = None, summary: dict[str, Any] | None = None
              ) -> None:
        if record is not None:
            self.rounds(record, final=True)
        if summary is not None:
            self.write({"line": "summary", **summary})
        self._fh.close()


@dataclass(slots=True)
class LogContents:
    meta: dict[str, Any]
    rounds: list[dict[str, Any]] = field(default_factory=list)
    units: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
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
            else:
                contents.events.append(item)
    return contents


_ROUND_FIELDS = set(RoundRecord.__slots__)


def record_from_log(contents: LogContents) -> EpisodeRecord:
    """Rebuild the core's record from a (possibly partial) log: complete rounds and units."""
    record = EpisodeRecord(runtime=str(contents.meta.get("runtime", "?")))
    for r in contents.rounds:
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
    else:
        # Cut short: the episode ends at the last thing the log is sure of.
        record.t_end = max(last) if last else 0.0
        record.outcome = Outcome.ERROR
        record.reason = "log ends before the episode did"
        t_exec = sum(u.t_done - u.t_issue for u in record.units if u.t_done is not None)
        record.t_wait = max(0.0, record.t_end - t_exec)
    record.n_halt = sum(1 for e in contents.events if e.get("command") == "Halt")
    return record
