"""The verdict that opens the tables and the report: which runtime to use, on this run's numbers.

The rule: among the runtimes that ran beside ``blocking`` on the same episodes, the one that
waits least (episode mean ``t_wait``), provided it loses neither task quality nor freshness:
its SR and SPL are not significantly below blocking's (the upper end of the paired 95%
bootstrap interval of the difference, ``paired_vs_blocking``, is not below 0; only where the
run measured them) and its ``staleness`` is at most ``STALENESS_SLACK`` above blocking's. If
no runtime waits less than blocking under that rule, the verdict is to keep blocking. The
verdict gives the winner's waiting cut and episode time against blocking with their paired
intervals, and what it costs: requests per episode and staleness.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from livevln.eval.floor import FLOOR
from livevln.eval.tables import TableData, provenance

BASELINE = "blocking"
STALENESS_SLACK = 0.05
"""How much staler than blocking (a share of its staleness) still counts as fresh: the
episode mean moves by a few percent between seeds."""

TASK = (("sr", "SR"), ("spl", "SPL"))


@dataclass(slots=True)
class Verdict:
    """What the rule found on one profile's document."""

    profile: str
    chosen: str | None = None  # None: keep blocking (or no blocking to compare with)
    why: dict[str, str] = field(default_factory=dict)  # per other runtime: why (not) chosen
    task_measured: bool = False
    baseline: bool = True  # blocking ran

    @property
    def headline(self) -> str:
        """The verdict in a few words."""
        if not self.baseline:
            return "no verdict: blocking did not run, so nothing says what waiting was cut"
        if not self.why:
            return "no verdict: blocking ran alone"
        if self.chosen is None:
            return (f"keep blocking: no runtime waits less without losing "
                    f"{'SR/SPL or ' if self.task_measured else ''}freshness on this run")
        return (f"use {self.chosen}: it waits least without losing "
                f"{'SR/SPL or ' if self.task_measured else ''}freshness on this run")


def _paired(entry: dict[str, Any], key: str) -> tuple[float, float, float] | None:
    found = entry.get("paired_vs_blocking", {}).get(key)
    if found is None:
        return None
    mean, lo, hi = found
    return float(mean), float(lo), float(hi)


def _loss(entry: dict[str, Any], base: dict[str, Any]) -> str | None:
    """Why ``entry`` loses task quality or freshness against blocking, or None."""
    means, base_means = entry["episode_mean"], base["episode_mean"]
    for key, label in TASK:
        if key not in means or key not in base_means:
            continue
        paired = _paired(entry, key)
        if paired is not None and paired[2] < 0:
            return (f"loses {label}: {100 * paired[0]:+.1f} points "
                    f"[{100 * paired[1]:+.1f}, {100 * paired[2]:+.1f}]")
        if paired is None and means[key] < base_means[key]:
            return f"loses {label}: {100 * means[key]:.1f} vs {100 * base_means[key]:.1f}"
    stale, base_stale = means.get("staleness"), base_means.get("staleness")
    if stale is not None and base_stale is not None and (
            stale > base_stale * (1 + STALENESS_SLACK) + 1e-9):
        return f"staler: {stale:.2f} s vs {base_stale:.2f} s"
    return None


def judge(doc: dict[str, Any]) -> Verdict:
    """The rule applied to one profile's document."""
    runtimes: dict[str, Any] = doc["runtimes"]
    found = Verdict(str(doc["config"]["profile"]["name"]))
    base = runtimes.get(BASELINE)
    if base is None:
        found.baseline = False
        return found
    found.task_measured = any(key in base["episode_mean"] for key, _ in TASK)
    base_wait = base["episode_mean"]["t_wait"]
    fair: list[tuple[float, float, str]] = []
    for name, entry in runtimes.items():
        if name == BASELINE:
            continue
        if name == FLOOR:  # a reference with every latency zero, not a runtime to deploy
            found.why[name] = "the floor: instant inference"
            continue
        loss = _loss(entry, base)
        means = entry["episode_mean"]
        if loss is not None:
            found.why[name] = loss
        elif means["t_wait"] >= base_wait:
            found.why[name] = f"waits no less: T_wait {means['t_wait']:.2f} s"
        else:
            fair.append((means["t_wait"], means["t_episode"], name))
    if fair:
        best = min(fair)[2]
        found.chosen = best
        kept = "keeps quality" if found.task_measured else "keeps freshness"
        for wait, _, name in fair:
            found.why[name] = (f"chosen: waits least, {kept}" if name == best else
                               f"{kept}, waits more: T_wait {wait:.2f} s")
    return found


def _change(entry: dict[str, Any], base: dict[str, Any], key: str, scale: float, unit: str
            ) -> list[str]:
    """The chosen runtime's ``key`` against blocking's: both means, the change (as a share of
    blocking's for seconds), and the paired difference's 95% interval ("-" without one)."""
    mine, theirs = scale * entry["episode_mean"][key], scale * base["episode_mean"][key]
    digits = 2 if unit == " s" else 1
    diff = mine - theirs
    change = f"{diff:+.{digits}f}{unit}"
    if unit == " s" and theirs > 0:
        change = f"{diff / theirs:+.0%} ({diff:+.2f} s)"
    paired = _paired(entry, key)
    ci = ("-" if paired is None else
          f"[{scale * paired[1]:+.{digits}f}, {scale * paired[2]:+.{digits}f}]")
    return [f"{mine:.{digits}f}", f"{theirs:.{digits}f}", change, ci]


def verdict_tables(doc: dict[str, Any]) -> list[TableData]:
    """The verdict: its headline in the first table's title, then the chosen runtime against
    blocking (T_wait, T_episode, SR and SPL where measured, and what it costs: staleness and
    requests per episode), and a table of the other runtimes with why each was or was not
    chosen, the rule in its title."""
    found = judge(doc)
    title = f"Verdict, profile {found.profile} ({provenance(doc)}): {found.headline}"
    costs = "; what it costs: staleness and requests per episode"
    runtimes, chosen = doc["runtimes"], found.chosen
    if not found.baseline or not found.why:
        why = ("blocking did not run: nothing to compare with" if not found.baseline
               else "blocking ran alone")
        return [TableData(title, ["verdict", "why"], [["none", why]])]
    out: list[TableData] = []
    if chosen is not None:
        entry, base = runtimes[chosen], runtimes[BASELINE]
        table = TableData(title + costs, ["verdict", chosen, "blocking", "change", "95% CI"])
        table.rows.append(["T_wait s", *_change(entry, base, "t_wait", 1.0, " s")])
        table.rows.append(["T_episode s", *_change(entry, base, "t_episode", 1.0, " s")])
        for key, label in TASK:
            if key in entry["episode_mean"] and key in base["episode_mean"]:
                table.rows.append([label, *_change(entry, base, key, 100.0, " points")])
        for key, label in (("staleness", "staleness s"), ("n_request", "requests")):
            if key in entry["episode_mean"] and key in base["episode_mean"]:
                mine, theirs = entry["episode_mean"][key], base["episode_mean"][key]
                table.rows.append([label, f"{mine:.2f}", f"{theirs:.2f}",
                                   f"{mine - theirs:+.2f}", "-"])
        out.append(table)
    rule = ("the least mean T_wait among the runtimes whose SR and SPL are not significantly "
            "below blocking's (paired 95% CI) and whose staleness is at most "
            f"{STALENESS_SLACK:.0%} above it" if found.task_measured else
            "the least mean T_wait among the runtimes whose staleness is at most "
            f"{STALENESS_SLACK:.0%} above blocking's; SR and SPL not measured here")
    head = title if chosen is None else f"Verdict, profile {found.profile}"
    others = TableData(f"{head}: the runtimes against "
                       f"blocking (rule: {rule})", ["runtime", "verdict"])
    for name, why in sorted(found.why.items(), key=lambda item: item[0] != chosen):
        others.rows.append([name, why])
    out.append(others)
    return out
