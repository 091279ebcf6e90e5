"""Tables in the layouts of the paper (I: task, II: continuity, III: ablation), and their output:
rich tables fitted to the terminal's width, JSON, CSV, Markdown or HTML."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from livevln.core.errors import ConfigError
from livevln.eval.floor import FLOOR, floor_ratio
from livevln.eval.paper import (
    CALIBRATED_PROFILES,
    CALIBRATION_METRICS,
    OUR_ABLATIONS,
    PAPER_ABLATION,
    PAPER_PAIRS,
    PAPER_ROWS,
)


@dataclass(slots=True)
class TableData:
    title: str
    headers: list[str]
    rows: list[list[str]] = field(default_factory=list)
    dim_rows: set[int] = field(default_factory=set)  # reference rows (the paper's numbers)


def _fmt(fmt: str, value: Any) -> str:
    return "-" if value is None else fmt.format(value)


TABLE2_COLUMNS = (
    ("n_round", "N_round", "{:.2f}"),
    ("t_execution", "T_exec s", "{:.2f}"),
    ("t_wait", "T_wait s", "{:.2f}"),
    ("t_episode", "T_episode s", "{:.2f}"),
    ("eta_wait", "eta_wait", "{:.1%}"),
    ("n_pause", "N_pause", "{:.2f}"),
    ("stop_within_2m", "stop<=2m", "{:.1%}"),
    ("l_infer", "l_infer", "{:.2f}"),
    ("l_gap", "l_gap", "{:.2f}"),
    ("l_exec", "l_exec", "{:.2f}"),
    ("l_total", "l_total", "{:.2f}"),
)

BOOT_COLUMNS = (
    ("t_wait_boot", "T_wait boot s", "{:.2f}"),
    ("t_wait_after_boot", "T_wait after boot s", "{:.3f}"),
    ("n_pause_after_boot", "N_pause after boot", "{:.3f}"),
    ("n_miss", "misses", "{:.2f}"),
    ("n_backup", "backups", "{:.2f}"),
    ("n_halt", "halts", "{:.2f}"),
    ("n_request", "requests", "{:.2f}"),
    ("n_discarded", "discarded", "{:.2f}"),
    ("n_disagree", "disagreed", "{:.2f}"),
)

FRESHNESS_COLUMNS = (
    ("staleness", "staleness s", "{:.2f}"),
    ("staleness_m", "staleness m", "{:.3f}"),
    ("staleness_deg", "staleness deg", "{:.1f}"),
)
"""Freshness measured two ways: the observation's age at each unit's start, and how far the
robot was commanded to move in that time (docs/metrics.md)."""


def _name(doc: dict[str, Any]) -> str:
    return str(doc["config"]["profile"]["name"])


def provenance(doc: dict[str, Any]) -> str:
    """Where a document's numbers come from. Only episodes run on a real robot are measured;
    everything else, gains over blocking included, is a simulator's and says so."""
    config = doc["config"]
    scenario = str(config.get("scenario", ""))
    if scenario == "field" or (scenario.startswith("realtime") and config.get("robot") == "http"):
        return f"measured in real time on the {config.get('robot')} robot"
    if scenario == "timing-only":
        return "simulated: timing-only"
    if scenario == "world":
        return "simulated: MuJoCo world, virtual time"
    return "simulated robot, real time"


def measured(doc: dict[str, Any]) -> bool:
    """Whether the document's numbers were measured on a real robot (``provenance``)."""
    return provenance(doc).startswith("measured")


def continuity_table(doc: dict[str, Any]) -> TableData:
    """Table II: one row per runtime, the paper's rows first for the calibrated profiles. A
    run measured on a real robot gets none: the paper's Unitree G1 numbers say nothing of
    the user's robot, and beside its rows they would read as if they did."""
    has_task = any("stop_within_2m" in e["episode_mean"] for e in doc["runtimes"].values())
    columns = [c for c in TABLE2_COLUMNS if has_task or c[0] != "stop_within_2m"]
    floored = FLOOR in doc["runtimes"]  # T_episode / floor beside T_episode
    at = [k for k, _, _ in columns].index("t_episode") + 1
    headers = [h for _, h, _ in columns]
    if floored:
        headers.insert(at, "/ floor")
    field_run = measured(doc)
    navigator = None if field_run else CALIBRATED_PROFILES.get(_name(doc))
    paper = "; paper rows: Unitree G1" if navigator is not None else ""
    table = TableData(f"Continuity (Table II layout), profile {_name(doc)}, "
                      f"{doc['config']['episodes']} episodes ({provenance(doc)}{paper})",
                      ["runtime", *headers])
    # Each paper row goes just above the runtime it is comparable to (at the top if absent).
    beside: dict[str, list[list[str]]] = {}
    if navigator is not None:
        for key, (runtime, label) in PAPER_PAIRS[navigator].items():
            row = PAPER_ROWS[navigator][key]
            cells = [f"paper {navigator} {label}", *(_fmt(f, row.get(k)) for k, _, f in columns)]
            if floored:
                cells.insert(at + 1, "-")
            beside.setdefault(runtime if runtime in doc["runtimes"] else "", []).append(cells)

    def add_paper(runtime: str) -> None:
        for cells in beside.get(runtime, []):
            table.dim_rows.add(len(table.rows))
            table.rows.append(cells)

    add_paper("")
    for name, entry in doc["runtimes"].items():
        add_paper(name)
        means = entry["episode_mean"]
        cells = [name, *(_fmt(f, means.get(k)) for k, _, f in columns)]
        if floored:
            cells.insert(at + 1, _fmt("{:.3f}", floor_ratio(doc, name)))
        table.rows.append(cells)
    return table


def boot_table(doc: dict[str, Any]) -> TableData:
    """Waiting split into the bootstrap round and the rest, and reductions against blocking."""
    table = TableData(f"Waiting after the bootstrap round, reductions vs blocking, {_name(doc)} "
                      f"({provenance(doc)})",
                      ["runtime", *(h for _, h, _ in BOOT_COLUMNS), "T_wait cut",
                       "after-boot cut", "T_episode cut", "T_wait 95% CI"])
    for name, entry in doc["runtimes"].items():
        means = entry["episode_mean"]
        red = entry.get("reduction_vs_blocking", {})
        lo, hi = entry["ci95"]["t_wait"]
        table.rows.append([
            name,
            *(_fmt(f, means.get(k)) for k, _, f in BOOT_COLUMNS),
            _fmt("{:.1%}", red.get("t_wait")),
            _fmt("{:.1%}", red.get("t_wait_after_boot")),
            _fmt("{:.1%}", red.get("t_episode")),
            f"[{lo:.2f}, {hi:.2f}]",
        ])
    return table


def freshness_table(doc: dict[str, Any]) -> TableData:
    """How old each unit's observation is when the unit starts: in seconds, and in the
    commanded motion since (metres forward, degrees turned); episode means. Beside them, what
    a scheduler pays for fresher plans: the share of rounds sensed under a guard whose reply
    came after the guard ran out (pooled over the episodes: late rounds / guarded rounds)."""
    table = TableData(f"Freshness at each unit's start: observation age and the commanded "
                      f"motion since it, and late replies, {_name(doc)} ({provenance(doc)})",
                      ["runtime", *(h for _, h, _ in FRESHNESS_COLUMNS), "late rounds"])
    for name, entry in doc["runtimes"].items():
        means = entry["episode_mean"]
        covered = means.get("n_covered")
        late = None if not covered else means.get("n_late", 0.0) / covered
        table.rows.append([name, *(_fmt(f, means.get(k)) for k, _, f in FRESHNESS_COLUMNS),
                           _fmt("{:.1%}", late)])
    return table


MOTION_COLUMNS = (
    ("n_stop", "stops", "{:.2f}"),
    ("mean_speed", "mean speed m/s", "{:.3f}"),
    ("peak_accel", "peak accel m/s^2", "{:.2f}"),
    ("rms_jerk", "RMS jerk m/s^3", "{:.2f}"),
)
"""The motion of a base with a velocity model, episode means (docs/motion.md)."""


def motion_table(doc: dict[str, Any]) -> TableData | None:
    """How the base moved: velocity stops after the first motion, mean speed, peak
    acceleration and RMS jerk, for runs whose episodes measured them (a profile with
    ``[motion]``: continuous motion, velocity bases, real velocity robots); else None."""
    runtimes = doc["runtimes"]
    if not any("n_stop" in e["episode_mean"] for e in runtimes.values()):
        return None
    table = TableData(f"Motion of the base: stops, speed, acceleration, jerk, {_name(doc)} "
                      f"({provenance(doc)})", ["runtime", *(h for _, h, _ in MOTION_COLUMNS)])
    for name, entry in runtimes.items():
        means = entry["episode_mean"]
        table.rows.append([name, *(_fmt(f, means.get(k)) for k, _, f in MOTION_COLUMNS)])
    return table


def task_table(doc: dict[str, Any]) -> TableData:
    """Table I: NE, OS, SR, SPL, nDTW, SDTW with 95% bootstrap intervals (in points)."""
    table = TableData(f"Task metrics (Table I layout), profile {_name(doc)}, "
                      f"{doc['config']['episodes']} episodes of {doc['config'].get('split', '')} "
                      f"({provenance(doc)})",
                      ["runtime", "NE m", "OS", "SR [95% CI]", "SPL [95% CI]", "nDTW [95% CI]",
                       "SDTW", "path m", "collisions", "dSR vs blocking", "dSPL", "dnDTW"])

    def ci(entry: dict[str, Any], key: str) -> str:
        lo, hi = entry["ci95"].get(key, (0.0, 0.0))
        return f"{100 * entry['episode_mean'][key]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"

    def paired(entry: dict[str, Any], key: str) -> str:
        diff = entry.get("paired_vs_blocking", {}).get(key)
        if diff is None:
            return "-"
        mean, lo, hi = diff
        return f"{100 * mean:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"

    for name, entry in doc["runtimes"].items():
        m = entry["episode_mean"]
        table.rows.append([name, f"{m['ne']:.2f}", f"{100 * m['os']:.1f}", ci(entry, "sr"),
                           ci(entry, "spl"), ci(entry, "ndtw"), f"{100 * m['sdtw']:.1f}",
                           f"{m['path_length']:.2f}", f"{m.get('collisions', 0.0):.1f}",
                           paired(entry, "sr"), paired(entry, "spl"), paired(entry, "ndtw")])
    return table


def ablation_table(doc: dict[str, Any]) -> TableData:
    """Table III: the paper's NaVIDA ablation variants, ours beside the paper's numbers (the
    paper's columns only for a NaVIDA profile: its ablation is NaVIDA's)."""
    navida = doc["config"]["profile"].get("navigator") == "navida"
    table = TableData(f"Ablation (Table III layout), profile {_name(doc)} ({provenance(doc)}; "
                      "paper: R2R val_unseen)",
                      ["variant", "SR", "N_round", "eta_wait", "N_pause",
                       "paper SR", "paper N_round", "paper eta_wait", "paper N_pause"])
    for name in (*PAPER_ABLATION, *OUR_ABLATIONS):
        entry = doc["runtimes"].get(name)
        if entry is None:
            continue
        m = entry["episode_mean"]
        sr = _fmt("{:.1f}", 100 * m["sr"]) if "sr" in m else "-"
        paper = PAPER_ABLATION.get(name)
        ref = ([f"{paper['sr']:.1f}", f"{paper['n_round']:.2f}", f"{paper['eta_wait']:.1%}",
                f"{paper['n_pause']:.2f}"] if navida and paper else ["-"] * 4)
        table.rows.append([name, sr, f"{m['n_round']:.2f}", f"{m['eta_wait']:.1%}",
                           f"{m['n_pause']:.2f}", *ref])
    return table


def calibration_table(doc: dict[str, Any]) -> TableData | None:
    """Blocking against the paper's native row, for the calibrated profiles."""
    navigator = CALIBRATED_PROFILES.get(_name(doc))
    if navigator is None or "blocking" not in doc["runtimes"]:
        return None
    paper = PAPER_ROWS[navigator]["native"]
    ours = doc["runtimes"]["blocking"]["episode_mean"]
    table = TableData(f"Calibration: blocking on {_name(doc)} ({provenance(doc)}) vs paper "
                      f"native {navigator}",
                      ["metric", "paper", "ours", "deviation"])
    for key in CALIBRATION_METRICS:
        dev = ours[key] / paper[key] - 1.0
        table.rows.append([key, f"{paper[key]:.3f}", f"{ours[key]:.3f}", f"{dev:+.1%}"])
    return table


# ---- rendering -----------------------------------------------------------------------------

TABLE_FORMATS = ("table", "json", "csv", "markdown")
"""What ``render_tables`` and ``format_tables`` write: rich tables fitted to the width, or text."""

_RULE = 3
"""Characters a rich column costs beyond its content: one space of padding each side and one
vertical rule (the table's left edge is one more)."""


def _words(text: str) -> list[str]:
    return text.split() or [text]


def _cell_len(text: str) -> int:
    from rich.cells import cell_len

    return int(cell_len(text))


def _content_widths(data: TableData) -> tuple[list[int], list[int]]:
    """Per column: the width that shows every header on one line (natural) and the narrowest
    that wraps headers between words and never wraps a cell (minimal). The first column (the
    runtime) is never wrapped: its minimal width is its natural width."""
    natural, minimal = [], []
    for i, header in enumerate(data.headers):
        cells = max((_cell_len(row[i]) for row in data.rows if i < len(row)), default=0)
        natural.append(max(cells, _cell_len(header)))
        minimal.append(natural[-1] if i == 0 else
                       max(cells, max(_cell_len(w) for w in _words(header))))
    return natural, minimal


def _allocate(columns: list[int], natural: list[int], minimal: list[int], room: int
              ) -> list[int]:
    """Content widths for ``columns`` within ``room``: natural widths when they fit, else the
    minimal ones, widened to natural for as many columns as the room allows (fewest first)."""
    if sum(natural[c] for c in columns) <= room:
        return [natural[c] for c in columns]
    widths = {c: minimal[c] for c in columns}
    left = room - sum(widths.values())
    for c in sorted(columns, key=lambda c: natural[c] - minimal[c]):
        need = natural[c] - widths[c]
        if 0 < need <= left:
            widths[c], left = natural[c], left - need
    return [widths[c] for c in columns]


def _groups(rest: list[int], cost: list[int], room: int) -> list[list[int]]:
    """Split ``rest`` (in order) into as few groups as fit ``room`` (each holds at least one
    column), then even out the column counts when the same number of groups still fits."""
    greedy: list[list[int]] = []
    used = room + 1
    for c in rest:
        if greedy and used + cost[c] <= room:
            greedy[-1].append(c)
            used += cost[c]
        else:
            greedy.append([c])
            used = cost[c]
    n = len(greedy)
    if n <= 1:
        return greedy
    size, extra = divmod(len(rest), n)
    even, start = [], 0
    for i in range(n):
        stop = start + size + (1 if i < extra else 0)
        even.append(rest[start:stop])
        start = stop
    return even if all(sum(cost[c] for c in g) <= room for g in even) else greedy


def layout(data: TableData, width: int) -> list[list[tuple[int, int]]]:
    """How ``data`` fits ``width`` characters: a list of parts, each a list of (column index,
    content width). One part when the table fits (headers wrapped between words if needed);
    else several, each repeating the first column (the runtime) at its full width."""
    natural, minimal = _content_widths(data)
    n = len(data.headers)
    if n == 0:
        return [[]]
    outer = 1 + _RULE * n  # the left edge, then padding and a rule per column
    if sum(minimal) + outer <= width:
        columns = list(range(n))
        return [list(zip(columns, _allocate(columns, natural, minimal, width - outer),
                         strict=True))]
    key = natural[0]
    room = width - 1 - (key + _RULE)  # what the other columns of one part may use
    cost = [w + _RULE for w in minimal]
    parts = []
    for group in _groups(list(range(1, n)), cost, room):
        widths = _allocate(group, natural, minimal, room - _RULE * len(group))
        parts.append([(0, key), *zip(group, widths, strict=True)])
    return parts


def _part_width(part: list[tuple[int, int]]) -> int:
    return 1 + sum(content + _RULE for _, content in part)


def to_rich_parts(data: TableData, width: int) -> list[Any]:
    """``data`` as rich renderables that fit ``width`` (see ``layout``): one titled Table, or
    for a split table its title once, then its parts titled "part i of n". Cells are plain
    text (no markup); reference rows are dim."""
    from rich.constrain import Constrain
    from rich.table import Table
    from rich.text import Text

    parts = layout(data, width)
    out: list[Any] = []
    if len(parts) > 1:
        widest = min(width, max(_part_width(p) for p in parts))
        out.append(Constrain(Text(data.title, style="table.title", justify="center"), widest))
    for number, part in enumerate(parts, start=1):
        title = data.title if len(parts) == 1 else f"part {number} of {len(parts)}"
        table = Table(title=Text(title))
        for index, content in part:
            table.add_column(Text(data.headers[index]), justify="left" if index == 0 else "right",
                             width=content, overflow="fold")
        for i, row in enumerate(data.rows):
            style = "dim" if i in data.dim_rows else ""
            table.add_row(*(Text(row[index], style=style) for index, _ in part))
        out.append(table)
    return out


class FittedTable:
    """A rich renderable: ``data`` split into as many tables as the width it is printed at
    needs (``console.print(FittedTable(data))``)."""

    def __init__(self, data: TableData) -> None:
        self.data = data

    def __rich_console__(self, console: Any, options: Any) -> Iterator[Any]:
        yield from to_rich_parts(self.data, options.max_width)


def to_rich(data: TableData) -> FittedTable:
    """What the CLI prints: fits the console's width when printed."""
    return FittedTable(data)


def to_json(tables: Sequence[TableData]) -> str:
    """A JSON list of ``{"title", "columns", "rows", "reference_rows"}`` (cells as printed;
    ``reference_rows``: indices of the paper's rows)."""
    return json.dumps([{"title": t.title, "columns": t.headers, "rows": t.rows,
                        "reference_rows": sorted(t.dim_rows)} for t in tables], indent=1)


def to_csv(tables: Sequence[TableData]) -> str:
    """Each table as a CSV block: a ``# title`` comment line, the header row, the rows; blocks
    are separated by a blank line."""
    blocks = []
    for t in tables:
        buf = io.StringIO()
        buf.write(f"# {t.title}\n")
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(t.headers)
        writer.writerows(t.rows)
        blocks.append(buf.getvalue())
    return "\n".join(blocks)


def format_tables(tables: Sequence[TableData], fmt: str, width: int = 80) -> str:
    """``tables`` as text in ``fmt`` (one of ``TABLE_FORMATS``); ``width`` is used by "table"
    only (rich tables without colour, fitted to it)."""
    if fmt == "table":
        from rich.console import Console

        buf = io.StringIO()
        console = Console(file=buf, width=width, color_system=None, force_terminal=False)
        for t in tables:
            console.print(to_rich(t))
        return buf.getvalue()
    if fmt == "json":
        return to_json(tables) + "\n"
    if fmt == "csv":
        return to_csv(tables)
    if fmt == "markdown":
        return "\n".join(to_markdown(t) for t in tables)
    raise ConfigError(f"unknown table format {fmt!r}; known: {', '.join(TABLE_FORMATS)}")


def render_tables(tables: Sequence[TableData], fmt: str, console: Any) -> None:
    """Print ``tables`` to a rich ``console`` in ``fmt`` (one of ``TABLE_FORMATS``): "table"
    fits them to ``console.width`` (never cutting a runtime name); "json", "csv" and
    "markdown" are written as they are, neither wrapped nor highlighted."""
    if fmt not in TABLE_FORMATS:
        raise ConfigError(f"unknown table format {fmt!r}; known: {', '.join(TABLE_FORMATS)}")
    if fmt == "table":
        for t in tables:
            console.print(to_rich(t))
        return
    console.out(format_tables(tables, fmt).rstrip("\n"), highlight=False)


def to_markdown(data: TableData) -> str:
    lines = [f"### {data.title}", "", "| " + " | ".join(data.headers) + " |",
             "|" + "|".join("---" for _ in data.headers) + "|"]
    for i, row in enumerate(data.rows):
        cells = [f"*{c}*" if i in data.dim_rows else c for c in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_html(data: TableData) -> str:
    import html

    head = "".join(f"<th>{html.escape(h)}</th>" for h in data.headers)
    body = []
    for i, row in enumerate(data.rows):
        cls = ' class="paper"' if i in data.dim_rows else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    return (f"<h3>{html.escape(data.title)}</h3>\n<table><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table>\n")


def tables_for(doc: dict[str, Any], verdict: bool = True) -> list[TableData]:
    """Every table that applies to one profile's document, in reading order: the verdict
    first (unless ``verdict`` is False: a report that shows it above everything)."""
    from livevln.eval.verdict import verdict_tables  # it builds on this module's tables

    out: list[TableData] = verdict_tables(doc) if verdict else []
    if any("sr" in e["episode_mean"] for e in doc["runtimes"].values()):
        out.append(task_table(doc))
    out += [continuity_table(doc), boot_table(doc), freshness_table(doc)]
    motion = motion_table(doc)
    if motion is not None:
        out.append(motion)
    if any("sr" in e["episode_mean"] for e in doc["runtimes"].values()) and any(
            name in doc["runtimes"]
            for name in (*PAPER_ABLATION, *OUR_ABLATIONS) if name != "blocking"):
        out.append(ablation_table(doc))
    calib = calibration_table(doc)
    if calib is not None and doc["config"].get("scenario") == "timing-only":
        out.append(calib)
    return out
