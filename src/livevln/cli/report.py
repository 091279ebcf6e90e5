"""``livevln report``: rebuild the tables and the HTML report of a run folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from livevln.cli.options import _index, _runtime_list
from livevln.core.errors import ConfigError
from livevln.core.text import printable


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``report``'s options."""
    report = sub.add_parser(
        "report",
        help="rebuild tables and the HTML report of a bench run folder",
        description=(
            "Rebuild tables.md, img/ and report.html from the JSON files in RUN_DIR. A run cut "
            "at any point is read as far as it goes (a profile without its JSON from the event "
            "logs); what could not be read is said on stderr. Exits 0 when a report was built, "
            "2 when nothing of RUN_DIR could be read."
        ),
    )
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="a folder written by bench, demo, run or loopback (a killed run "
                             "is read up to its last complete log line)")
    report.add_argument("--episode", type=_index, default=0,
                        help="episode for the timeline and trajectory plots (default: 0)")
    report.add_argument("--runtimes", "--runtime", dest="runtimes", type=_runtime_list,
                        default=None,
                        help="runtimes in the timeline and trajectory plots "
                             "(default: blocking, livevln, livevln-ours)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    return report(args.run_dir, args.episode, args.runtimes)


def report(run_dir: Path, episode: int, runtimes: tuple[str, ...] | None) -> int:
    """``livevln report``: what can be read of the run is rebuilt and what cannot is said (on
    stderr); 0 when a report was built, 2 (an error) when nothing of the run can be read."""
    from livevln.eval.bench import load_run
    from livevln.eval.report import build_report

    docs, manifest = load_run(run_dir)
    indices = sorted({ep["episode"] for doc in docs.values()
                      for entry in doc["runtimes"].values() for ep in entry["episodes"]})
    if indices and episode not in indices:
        raise ConfigError(f"--episode must be one of the run's episodes "
                          f"({_spans(indices)}), got {episode}")
    ran = {name for doc in docs.values() for name in doc["runtimes"]}
    if runtimes is not None and not ran & set(runtimes):
        raise ConfigError(f"--runtimes: none of {', '.join(runtimes)} is in the run (it has "
                          f"{', '.join(sorted(ran))})")
    figures: list[str] = []
    path = build_report(run_dir, docs, manifest, episode=episode, runtimes=runtimes,
                        notes=figures)
    for note in [*manifest.get("notes", []), *figures]:
        # A run folder may come from anywhere: its notes' control characters are escaped.
        print(f"livevln report: note: {printable(str(note))}", file=sys.stderr)
    print(f"report rebuilt: {path}")
    return 0


def _spans(indices: list[int]) -> str:
    """0,1,2,5 as '0..2, 5'."""
    spans: list[list[int]] = []
    for i in indices:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(f"{a}..{b}" if b > a else f"{a}" for a, b in spans)
