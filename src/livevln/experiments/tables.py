"""Tables in the layout of the paper's Table II (continuity) with our after-bootstrap split."""

from __future__ import annotations

from typing import Any

from rich.table import Table

from livevln.experiments.paper import CALIBRATED_PROFILES, CALIBRATION_METRICS, PAPER_ROWS

TABLE2_COLUMNS = (
    ("n_round", "N_round", "{:.2f}"),
    ("t_execution", "T_exec s", "{:.2f}"),
    ("t_wait", "T_wait s", "{:.2f}"),
    ("t_episode", "T_episode s", "{:.2f}"),
    ("eta_wait", "eta_wait", "{:.1%}"),
    ("n_pause", "N_pause", "{:.2f}"),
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
    ("staleness", "staleness s", "{:.2f}"),
)


def _fmt(fmt: str, value: Any) -> str:
    return "-" if value is None else fmt.format(value)


def continuity_table(doc: dict[str, Any]) -> Table:
    profile = doc["config"]["profile"]["name"]
    table = Table(title=f"Continuity, profile {profile} ({doc['config']['episodes']} episodes)")
    table.add_column("runtime")
    for _, header, _ in TABLE2_COLUMNS:
        table.add_column(header, justify="right")
    navigator = CALIBRATED_PROFILES.get(profile)
    if navigator is not None:
        for label, row in PAPER_ROWS[navigator].items():
            table.add_row(
                f"[dim]paper {navigator} {label}[/dim]",
                *(f"[dim]{_fmt(f, row.get(k))}[/dim]" for k, _, f in TABLE2_COLUMNS),
            )
    for name, entry in doc["runtimes"].items():
        means = entry["episode_mean"]
        table.add_row(name, *(_fmt(f, means.get(k)) for k, _, f in TABLE2_COLUMNS))
    return table


def boot_table(doc: dict[str, Any]) -> Table:
    profile = doc["config"]["profile"]["name"]
    table = Table(title=f"Waiting after the bootstrap round and reductions vs blocking, {profile}")
    table.add_column("runtime")
    for _, header, _ in BOOT_COLUMNS:
        table.add_column(header, justify="right")
    for header in ("T_wait cut", "after-boot cut", "T_episode cut", "T_wait 95% CI"):
        table.add_column(header, justify="right")
    for name, entry in doc["runtimes"].items():
        means = entry["episode_mean"]
        red = entry.get("reduction_vs_blocking", {})
        lo, hi = entry["ci95"]["t_wait"]
        table.add_row(
            name,
            *(_fmt(f, means.get(k)) for k, _, f in BOOT_COLUMNS),
            _fmt("{:.1%}", red.get("t_wait")),
            _fmt("{:.1%}", red.get("t_wait_after_boot")),
            _fmt("{:.1%}", red.get("t_episode")),
            f"[{lo:.2f}, {hi:.2f}]",
        )
    return table


def calibration_table(doc: dict[str, Any]) -> Table | None:
    """Blocking against the paper's native row, for the calibrated profiles."""
    profile = doc["config"]["profile"]["name"]
    navigator = CALIBRATED_PROFILES.get(profile)
    if navigator is None or "blocking" not in doc["runtimes"]:
        return None
    paper = PAPER_ROWS[navigator]["native"]
    ours = doc["runtimes"]["blocking"]["episode_mean"]
    table = Table(title=f"Calibration: blocking on {profile} vs paper native {navigator}")
    for header in ("metric", "paper", "ours", "deviation"):
        table.add_column(header, justify="right")
    for key in CALIBRATION_METRICS:
        dev = ours[key] / paper[key] - 1.0
        colour = "green" if abs(dev) <= 0.10 else "red"
        table.add_row(key, f"{paper[key]:.3f}", f"{ours[key]:.3f}", f"[{colour}]{dev:+.1%}[/]")
    return table
