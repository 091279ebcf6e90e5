"""Reports from a bench run folder: Markdown tables, figures and one HTML page."""

from __future__ import annotations

import html
import importlib.util
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from livevln import __version__
from livevln.core.errors import LiveVLNError
from livevln.eval.tables import provenance, tables_for, to_html, to_markdown
from livevln.eval.verdict import verdict_tables
from livevln.files.atomic import run_folder, subfolder, write_text

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 1400px; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.paper td { color: #888; font-style: italic; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
code { background: #f4f4f4; padding: 1px 4px; }
"""


def write_tables(run_dir: Path, docs: dict[str, dict[str, Any]],
                 heading: str = "livevln bench tables") -> Path:
    parts = [f"# {heading}", ""]
    for doc in docs.values():
        parts += [to_markdown(t) for t in tables_for(doc)]
    return write_text(run_dir / "tables.md", "\n".join(parts))


def no_figures() -> str:
    """The note of a report written without its figures, for want of matplotlib."""
    from livevln.adapters.extras import install_hint

    return (f"no figures: they need matplotlib, which is not installed here ("
            f"{install_hint('report')}); the tables are in tables.md and report.html")


SIMULATE_JSON = "simulate.json"
"""What marks a folder as a ``livevln simulate --report`` folder (what ``--json`` writes)."""

PARETO_TITLE = "After-boot waiting vs freshness (Pareto frontier)"
PARETO_XLABEL = "waiting after the bootstrap round, T_wait after boot (s, episode mean)"
PARETO_YLABEL = "staleness: observation age at each unit's start (s, episode mean)"


def pareto_name(profile: str) -> str:
    """The Pareto figure's file name under img/."""
    return f"pareto-{profile}.png"


def pareto_figure(doc: dict[str, Any], path: Path) -> Path:
    """One profile's runtimes, after-boot waiting against staleness, with their frontier."""
    from livevln.eval.pareto import chart_title, frontier, runtime_points
    from livevln.eval.plots import pareto_chart

    points = runtime_points(doc)
    if not points:
        raise ValueError("no runtime has both t_wait_after_boot and staleness")
    return pareto_chart(points, frontier(points), path, chart_title(doc), PARETO_XLABEL,
                        PARETO_YLABEL, xname="T_wait after boot", xunit=" s")


def _pictures(figs: list[tuple[str, Path]]) -> str:
    return "".join(
        f"<h3>{html.escape(title)}</h3><img src='img/{p.name}' alt='{html.escape(title)}'>"
        for title, p in figs)


def _page(title: str, intro: str, notes: list[str], body: str) -> str:
    """The report page: ``intro`` and ``body`` are HTML already; ``notes`` are plain text."""
    return f"""<!doctype html><html><head><meta charset="utf-8">
<title>{html.escape(title)}</title><style>{STYLE}</style></head><body>
<h1>{html.escape(title)}</h1>
{intro}
{"".join(f"<p><b>note:</b> {html.escape(n)}</p>" for n in notes)}
{body}
</body></html>
"""


REPORT_COMMANDS = ("bench", "run", "demo", "loopback")
"""The commands whose run folder ``build_report`` reads; the report is titled after its own."""


def report_title(manifest: dict[str, Any], docs: dict[str, dict[str, Any]]) -> str:
    """``livevln <command>`` of the command that wrote the run (``livevln run`` for a run
    rebuilt from event logs of a real-time run, whose command line is not known)."""
    words = str(manifest.get("command", "")).split()
    if len(words) >= 2 and words[0] == "livevln" and words[1] in REPORT_COMMANDS:
        return f"livevln {words[1]}"
    scenarios = {str(doc["config"].get("scenario", "")) for doc in docs.values()}
    if any(s == "field" or s.startswith("realtime") for s in scenarios):
        return "livevln run"
    return "livevln bench"


def verdict_html(docs: dict[str, dict[str, Any]]) -> str:
    """The verdicts of every profile, to open a report with."""
    return "<h2>Verdict</h2>" + "".join(to_html(t) for doc in docs.values()
                                        for t in verdict_tables(doc))


def _episode(doc: dict[str, Any], runtime: str, index: int) -> dict[str, Any] | None:
    entry = doc["runtimes"].get(runtime)
    if entry is None:
        return None
    for ep in entry["episodes"]:
        if ep["episode"] == index:
            return dict(ep)
    return None


EPISODE_FIGURES = ("timeline", "trajectory", "speed")
"""The report's figures of one episode, ``img/<kind>_<profile>_ep<N>.png``."""


def build_report(run_dir: Path, docs: dict[str, dict[str, Any]], manifest: dict[str, Any],
                 episode: int = 0, runtimes: tuple[str, ...] | None = None,
                 notes: list[str] | None = None) -> Path:
    """Write tables.md, img/*.png and report.html into ``run_dir``; returns the HTML path.
    A figure that cannot be drawn (the run's split or profile is gone, say) is left out, and
    why is appended to ``notes`` and said on the page beside ``manifest["notes"]``. Without
    matplotlib (the robot computer's ``[robot]`` install) the tables are written alone and a
    note says how to get the figures."""
    from livevln.eval.plots import waiting_bars

    left_out: list[str] = [] if notes is None else notes
    draw = importlib.util.find_spec("matplotlib") is not None
    run_folder(run_dir)
    title = report_title(manifest, docs)
    write_tables(run_dir, docs, heading=f"{title} tables")
    if not draw:
        left_out.append(no_figures())
    img = subfolder(run_dir, "img") if draw else run_dir / "img"
    if draw:  # an earlier report's episode figures (another --episode): not left beside these
        for stale in (p for kind in EPISODE_FIGURES for p in img.glob(f"{kind}_*_ep*.png")):
            stale.unlink()
    first = next(iter(docs.values()))
    names = runtimes or tuple(n for n in ("blocking", "livevln", "livevln-ours")
                              if n in first["runtimes"]) or tuple(first["runtimes"])[:3]
    sections: list[str] = []
    bars = {p: {r: e["episode_mean"]["eta_wait"] for r, e in doc["runtimes"].items()}
            for p, doc in docs.items()}
    if draw:
        waiting_bars(bars, img / "waiting_ratio.png")
    for profile, doc in docs.items():
        figs = _figures(doc, profile, names, episode, img, manifest, left_out) if draw else []
        tables = "".join(to_html(t) for t in tables_for(doc, verdict=False))
        sections.append(f"<h2>Profile {html.escape(profile)}</h2>{tables}{_pictures(figs)}")
    timing = manifest.get("timing", {})
    facts = ", ".join(f"{k} {v:.3g}" for k, v in timing.items())
    sources = "; ".join(dict.fromkeys(f"{p}: {provenance(doc)}" for p, doc in docs.items()))
    version = str(manifest.get("livevln_version", "")) or "(version not recorded)"
    intro = (f"<p>Command: <code>{html.escape(manifest.get('command', ''))}</code><br>\n"
             f"livevln {html.escape(version)}; {html.escape(sources)}"
             f"{'; ' + html.escape(facts) if facts else ''}.</p>")
    body = verdict_html(docs) + ('<h2>Waiting ratio</h2><img src="img/waiting_ratio.png" '
                                 'alt="waiting ratio per runtime, lower is better">\n'
                                 if draw else "") + "".join(sections)
    return write_text(run_dir / "report.html",
                      _page(title, intro,
                            [*manifest.get("notes", []), *left_out], body))


def _figures(doc: dict[str, Any], profile: str, names: tuple[str, ...], episode: int,
             img: Path, manifest: dict[str, Any], left_out: list[str]
             ) -> list[tuple[str, Path]]:
    """One profile's figures of a bench or run report: the Pareto chart, and for ``episode``
    the timeline, the trajectories and the speeds (each one that cannot be drawn: a note)."""
    from livevln.eval.plots import timeline

    chosen = [(n, ep) for n in names if (ep := _episode(doc, n, episode)) is not None]
    figs: list[tuple[str, Path]] = []
    _figure(figs, left_out, f"profile {profile}", PARETO_TITLE, pareto_figure, doc,
            img / pareto_name(profile))
    where = f"profile {profile}, episode {episode}"
    if chosen:
        _figure(figs, left_out, where,
                f"Per-round timeline, episode {chosen[0][1].get('episode_id', episode)}",
                timeline, chosen, img / f"timeline_{profile}_ep{episode}.png")
        if "trajectory" in chosen[0][1]:
            _figure(figs, left_out, where, "Trajectories", _trajectory_plot, doc, chosen,
                    img, profile, episode)
        _figure(figs, left_out, where, "Speed against time, discrete vs continuous motion",
                _speed_figure, doc, chosen, img, profile, episode, manifest)
    return figs


def build_simulate_report(out: Path, docs: Sequence[dict[str, Any]], command: str,
                          notes: list[str] | None = None) -> Path:
    """A timing-only run's report folder: simulate.json (one document, or a list for several
    profiles, as ``--json`` writes), tables.md, img/pareto-<profile>.png and report.html;
    returns the HTML path. A figure that cannot be drawn is left out and said (``notes``)."""
    from livevln.eval.simulate import write_documents

    left_out: list[str] = [] if notes is None else notes
    img = subfolder(run_folder(out), "img")
    write_documents(out / SIMULATE_JSON, docs)  # in pieces: the episodes streamed
    by_profile = {str(doc["config"]["profile"]["name"]): doc for doc in docs}
    for stale in img.glob("pareto-*.png"):  # a previous report's profiles
        if stale.name not in {pareto_name(p) for p in by_profile}:
            stale.unlink()
    write_tables(out, by_profile, heading="livevln simulate tables")
    sections: list[str] = []
    for profile, doc in by_profile.items():
        figs: list[tuple[str, Path]] = []
        _figure(figs, left_out, f"profile {profile}", PARETO_TITLE, pareto_figure, doc,
                img / pareto_name(profile))
        tables = "".join(to_html(t) for t in tables_for(doc, verdict=False))
        sections.append(f"<h2>Profile {html.escape(profile)}</h2>{tables}{_pictures(figs)}")
    intro = (f"<p>Command: <code>{html.escape(command)}</code><br>\n"
             f"livevln {html.escape(__version__)}; timing-only simulation in virtual time: "
             "every number on this page is simulated.</p>")
    return write_text(out / "report.html",
                      _page("livevln simulate", intro, left_out,
                            verdict_html(by_profile) + "".join(sections)))


def _figure(figs: list[tuple[str, Path]], notes: list[str], where: str, title: str,
            draw: Callable[..., Path | None], *args: Any) -> None:
    """Draw one figure of a document read from disk into ``figs``; one that cannot be drawn
    from it (the run's split or profile gone, a field missing) leaves a note instead."""
    try:
        path = draw(*args)
    except (LiveVLNError, OSError, LookupError, TypeError, ValueError) as exc:
        notes.append(f"{where}: figure '{title}' left out ({type(exc).__name__}: {exc})")
        return
    if path is not None:
        figs.append((title, path))


def _trajectory_plot(doc: dict[str, Any], chosen: list[tuple[str, dict[str, Any]]], img: Path,
                     profile: str, episode: int) -> Path:
    out = img / f"trajectory_{profile}_ep{episode}.png"
    paths = {name: e["trajectory"] for name, e in chosen if "trajectory" in e}
    if doc["config"].get("scenario") == "field":  # a real robot: its odometry, no world
        from livevln.eval.plots import clipped, odometry_paths

        instruction = next((e.get("instruction", "") for _, e in chosen), "")
        return odometry_paths(paths, out, f"{clipped(instruction, 200)} (odometry, measured)")
    from livevln.eval.plots import trajectories
    from livevln.world.episodes import load_episodes
    from livevln.world.sim import World

    split = doc["config"].get("split", "val_unseen")
    episodes = load_episodes(split)
    ep = episodes[episode]
    world = World.from_seed(ep.scene_seed, width=64, height=48)
    try:
        return trajectories(world.scene, world.grid, ep.reference_path, ep.goal, paths, out,
                            ep.instruction)
    finally:
        world.close()


def _speed_figure(doc: dict[str, Any], chosen: list[tuple[str, dict[str, Any]]], img: Path,
                  profile: str, episode: int, manifest: dict[str, Any]) -> Path | None:
    """One runtime's speeds in this run's motion mode and, run again here on the same base, in
    the other."""
    from livevln.adapters.timemodel.profile import load_profile
    from livevln.deploy.motion import parse_mode
    from livevln.eval.plots import speed_plot
    from livevln.eval.world_runner import WorldCache, run_world_episode, scaled_noise
    from livevln.motion.chain import MotionMode
    from livevln.world.episodes import load_episodes

    name, entry = next(((n, e) for n, e in chosen if n == "livevln"), chosen[0])
    if not entry.get("speeds"):
        return None
    config = doc["config"]
    mode = parse_mode(str(config.get("motion", "discrete")))
    other = MotionMode.CONTINUOUS if mode is MotionMode.DISCRETE else MotionMode.DISCRETE
    loaded = load_profile(config["profile"].get("name", profile))
    noise = float(manifest.get("config", {}).get("noise_scale", 1.0))
    cache = WorldCache(scaled_noise(noise))
    try:
        ep = load_episodes(str(config.get("split", "val_unseen")))[episode]
        again = run_world_episode(name, loaded, ep, episode, int(config.get("seed", 0)), cache,
                                  other, base=str(config.get("base", "units")))
    finally:
        cache.close()
    series = {mode: entry["speeds"], other: again["speeds"]}
    rows = [(f"{name}, {m.value}: T_exec {e['metrics']['t_execution']:.1f} s, "
             f"{e['metrics'].get('n_stop', 0):.0f} stops", series[m])
            for m, e in ((mode, entry), (other, again))]
    return speed_plot(rows, img / f"speed_{profile}_ep{episode}.png",
                      f"{profile}, episode {entry.get('episode_id', episode)} (simulated)")
