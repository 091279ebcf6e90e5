"""Report figures: per-round timelines, top-down trajectories, waiting-ratio bars, Pareto charts
(matplotlib)."""

from __future__ import annotations

import io
import itertools
import math
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - the [report] extra is missing
        from livevln.adapters.extras import install_hint

        raise RuntimeError(f"plots need matplotlib: {install_hint('report')}") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


MAX_TITLE_CHARS = 240
"""The most characters of a title a figure draws (an instruction can be a megabyte: laying out
300 KB of title took 23 s); a longer one is cut, an ellipsis where it was."""


def clipped(text: str, limit: int = MAX_TITLE_CHARS) -> str:
    """``text`` cut to ``limit`` characters, its end an ellipsis where it was cut."""
    return text if len(text) <= limit else text[:limit - 1].rstrip() + "\u2026"


LANE_COLOURS = {"sense": "#4c72b0", "infer": "#dd8452", "guard": "#55a868", "backup": "#c44e52",
                "gap": "#f2c4c4"}


def _save(plt: Any, fig: Any, path: Path, layout: bool = True) -> Path:
    """Lay ``fig`` out (unless its labels were already placed on the laid-out figure), write
    it to ``path`` and free it."""
    if layout:
        fig.tight_layout()
    from livevln.files.atomic import write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    png = io.BytesIO()
    try:
        fig.savefig(png, format="png", dpi=110)
    finally:
        plt.close(fig)
    return write_bytes(path, png.getvalue())


def timeline(episodes: Sequence[tuple[str, dict[str, Any]]], path: Path, until: float | None = None
             ) -> Path:
    """Sense / inference / execution lanes per runtime for one episode (like the paper's Fig. 1).

    ``episodes`` pairs a runtime name with its episode entry (rounds and units).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(len(episodes), 1, figsize=(12, 1.9 * len(episodes) + 0.6),
                             squeeze=False, sharex=True)
    for ax, (name, ep) in zip(axes[:, 0], episodes, strict=True):
        lanes = {"sense": 2, "inference": 1, "execution": 0}
        for r in ep["rounds"]:
            if r["t_send"] is not None:
                ax.broken_barh([(r["t_sense"], r["t_send"] - r["t_sense"])], (1.6, 0.8),
                               color=LANE_COLOURS["sense"])
            if r["t_send"] is not None and r["t_recv"] is not None:
                ax.broken_barh([(r["t_send"], r["t_recv"] - r["t_send"])], (0.6, 0.8),
                               color=LANE_COLOURS["infer"])
            if r["l_gap"] and r["l_gap"] > 0:
                ax.axvspan(r["t_empty"], r["t_issue"], color=LANE_COLOURS["gap"], zorder=0)
        for t_issue, t_done, role, _kind, _steps in ep["units"]:
            colour = LANE_COLOURS["backup" if role == "backup" else "guard"]
            ax.broken_barh([(t_issue, max(t_done - t_issue, 0.02))], (-0.4, 0.8), color=colour,
                           edgecolor="white", linewidth=0.6)
        ax.set_yticks(list(lanes.values()), list(lanes))
        m = ep["metrics"]
        ax.set_title(f"{name}: T_wait {m['t_wait']:.2f} s of {m['t_episode']:.2f} s "
                     f"({m['eta_wait']:.1%}), {m['n_pause']:.0f} pauses", fontsize=9, loc="left")
        if until is not None:
            ax.set_xlim(0, until)
    axes[-1, 0].set_xlabel("time since episode start (s); shaded: visible gap, red: backup unit")
    return _save(plt, fig, path)


def trajectories(scene: Any, grid: Any, reference: Sequence[tuple[float, float]],
                 goal: tuple[float, float], paths: dict[str, Sequence[Sequence[float]]],
                 path: Path, title: str = "") -> Path:
    """Top-down map: free space, furniture labels, the reference path and each runtime's path."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    ny, nx = grid.shape
    extent = (grid.x0, grid.x0 + nx * grid.cell, grid.y0, grid.y0 + ny * grid.cell)
    ax.imshow(grid.free, origin="lower", extent=extent, cmap="Greys_r", alpha=0.35,
              vmin=0, vmax=1)
    for item in scene.items:
        ax.plot(item.x, item.y, "s", color=item.rgb, markersize=7, markeredgecolor="k")
        ax.annotate(item.name, (item.x, item.y), fontsize=6, xytext=(3, 3),
                    textcoords="offset points")
    for room in scene.rooms:
        cx, cy = room.centre
        ax.text(cx, cy, room.name, fontsize=8, color="0.35", ha="center", style="italic")
    rx, ry = zip(*reference, strict=True)
    ax.plot(rx, ry, "k--", linewidth=2, label="reference")
    for name, pts in paths.items():
        xs = [p[0] for p in pts]
        ys = [p[1] for p in pts]
        ax.plot(xs, ys, linewidth=1.4, label=name)
    ax.plot(*reference[0], "o", color="k", markersize=8, label="start")
    ax.plot(*goal, "*", color="gold", markersize=16, markeredgecolor="k", label="goal")
    ax.add_patch(plt.Circle(goal, 3.0, fill=False, linestyle=":", color="goldenrod"))
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(textwrap.fill(clipped(title), 80), fontsize=8)
    return _save(plt, fig, path)


def odometry_paths(paths: dict[str, Sequence[Sequence[float]]], path: Path, title: str = ""
                   ) -> Path:
    """Each runtime's path from the robot's odometry, with no map: a real robot's run, where
    nothing knows the scene or the goal."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    for name, pts in paths.items():
        if not pts:
            continue
        ax.plot([p[0] for p in pts], [p[1] for p in pts], linewidth=1.4, label=name)
        ax.plot(pts[0][0], pts[0][1], "o", color="k", markersize=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, odometry)")
    ax.set_ylabel("y (m, odometry)")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(textwrap.fill(clipped(title), 80), fontsize=8)
    return _save(plt, fig, path)


WAITING_TITLE = ("Waiting ratio eta_wait: the share of each episode the robot stood waiting "
                 "(lower is better)")


def waiting_bars(values: dict[str, dict[str, float]], path: Path) -> Path:
    """eta_wait per runtime, one group of bars per profile."""
    plt = _pyplot()
    profiles = list(values)
    runtimes = list(next(iter(values.values())))
    fig, ax = plt.subplots(figsize=(min(12, max(6, 0.6 * len(runtimes) * len(profiles))), 4))
    width = 0.8 / len(profiles)
    for j, prof in enumerate(profiles):
        xs = [i + j * width for i in range(len(runtimes))]
        ax.bar(xs, [100 * values[prof][r] for r in runtimes], width, label=prof)
    ax.set_xticks([i + width * (len(profiles) - 1) / 2 for i in range(len(runtimes))], runtimes,
                  rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("waiting ratio eta_wait (%)")
    # Wrapped to the figure's width (about 11 characters an inch at this size).
    ax.set_title("\n".join(textwrap.wrap(WAITING_TITLE, int(11 * fig.get_figwidth()))),
                 fontsize=10, loc="left")
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def speed_plot(series: Sequence[tuple[str, list[list[float]]]], path: Path, title: str) -> Path:
    """Linear and angular speed against time, one line per (label, [t, v, omega] rows)."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(12, 4.6), sharex=True)
    for label, rows in series:
        t = [r[0] for r in rows]
        top.plot(t, [r[1] for r in rows], label=label, linewidth=1.1)
        bottom.plot(t, [r[2] for r in rows], label=label, linewidth=1.1)
    top.set_ylabel("v (m/s)")
    bottom.set_ylabel("omega (rad/s)")
    bottom.set_xlabel("time since episode start (s)")
    top.legend(fontsize=8, loc="upper right")
    top.set_title("\n".join(textwrap.wrap(clipped(title), 120)), fontsize=9, loc="left")
    return _save(plt, fig, path)


FRONTIER_COLOUR = "#c44e52"

ZOOM_SHARE = 0.05
"""The Pareto chart zooms on the points within this share of the x range from its left end,
when there are at least three of them and others beyond (overlapped runtimes all wait ~0 s
after the bootstrap round, while blocking waits seconds)."""


def _zoom_cut(xs: Sequence[float]) -> float | None:
    lo, hi = min(xs, default=0.0), max(xs, default=0.0)
    if hi <= lo:
        return None
    cut = lo + ZOOM_SHARE * (hi - lo)
    inside = sum(1 for x in xs if x <= cut)
    return cut if 3 <= inside < len(xs) else None


def _limits(values: Sequence[float], low: float, high: float) -> tuple[float, float]:
    lo, hi = min(values), max(values)
    span = (hi - lo) or max(abs(hi), 1.0) * 0.1
    return lo - low * span, hi + high * span


def _pareto_panel(ax: Any, points: Sequence[tuple[str, float, float]],
                  on_frontier: Sequence[str], xlabel: str, ylabel: str) -> None:
    """The points, the frontier's step line and its emphasised points (no labels yet)."""
    front = _frontier_order(points, on_frontier)
    rest = [p for p in points if p[0] not in set(on_frontier)]
    if rest:  # drawn over the frontier's larger markers, so that none is hidden
        ax.scatter([p[1] for p in rest], [p[2] for p in rest], s=36, color="0.55",
                   edgecolor="0.2", linewidth=0.6, zorder=4, label="dominated")
    if front:
        fx, fy = [p[1] for p in front], [p[2] for p in front]
        ax.step(fx, fy, where="post", color=FRONTIER_COLOUR, linewidth=1.8, zorder=2,
                label="Pareto frontier (lower-left is better)")
        ax.scatter(fx, fy, s=110, color=FRONTIER_COLOUR, edgecolor="k", linewidth=1.0,
                   zorder=3, label="on the frontier")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, color="0.9", zorder=0)


def pareto_chart(points: Sequence[tuple[str, float, float]], on_frontier: Sequence[str],
                 path: Path, title: str, xlabel: str, ylabel: str, xname: str = "x",
                 xunit: str = "") -> Path:
    """One labelled point per (name, x, y), both axes lower-is-better; the names of
    ``on_frontier`` (in x order) are emphasised and joined by the frontier's step line.
    Points at the same place share one label; labels are moved off each other, the points and
    the line (with a leader line when moved far). When most runtimes crowd the left end of the
    x range (see ``ZOOM_SHARE``), a second panel zooms on them and labels them there (its title
    says "``xname`` <= cut ``xunit``")."""
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    points = [p for p in points if math.isfinite(p[1]) and math.isfinite(p[2])]
    cut = _zoom_cut([p[1] for p in points])
    if cut is None:
        fig, ax = plt.subplots(figsize=(8.5, 5.8), dpi=110)
        axes = [ax]
    else:
        fig, axes = plt.subplots(1, 2, figsize=(13.5, 5.8), dpi=110,
                                 gridspec_kw={"width_ratios": [1.1, 1.0]})
    ax = axes[0]
    _pareto_panel(ax, points, on_frontier, xlabel, ylabel)
    xs, ys = [p[1] for p in points] or [0.0], [p[2] for p in points] or [0.0]
    ax.set_xlim(*_limits(xs, 0.06, 0.30))
    ax.set_ylim(*_limits(ys, 0.10, 0.14))
    ax.legend(fontsize=8, loc="best")
    labelled = list(points)
    if cut is not None:
        near = [p for p in points if p[1] <= cut]
        labelled = [p for p in points if p[1] > cut]
        zoom = axes[1]
        _pareto_panel(zoom, points, on_frontier, xlabel, ylabel)  # the rest falls outside
        zx = _limits([p[1] for p in near], 0.08, 0.9)
        zy = _limits([p[2] for p in near], 0.08, 0.10)
        zoom.set_xlim(*zx)
        zoom.set_ylim(*zy)
        zoom.set_title(f"zoom: the {len(near)} runtimes with {xname} <= {cut:.3g}{xunit}",
                       fontsize=9, loc="left")
        ax.add_patch(Rectangle((zx[0], zy[0]), zx[1] - zx[0], zy[1] - zy[0], fill=False,
                               linestyle="--", edgecolor="0.4", linewidth=0.8, zorder=1))
    fig.suptitle("\n".join(textwrap.wrap(clipped(title), 130, break_on_hyphens=False)),
                 fontsize=10, x=0.01, ha="left")
    fig.tight_layout()
    avoid: list[Any] = []
    if cut is not None:
        avoid.append(ax.annotate("zoom at right", (zx[1], zy[1]), xytext=(3, 2),
                                 textcoords="offset points", ha="left", va="bottom",
                                 fontsize=8, color="0.35", style="italic"))
        # Every point the zoom shows gets its label there, also one past the cut.
        shown = [p for p in points if zx[0] <= p[1] <= zx[1] and zy[0] <= p[2] <= zy[1]]
        _place_labels(fig, axes[1], shown, points, on_frontier)
    _place_labels(fig, ax, labelled, points, on_frontier, avoid)
    return _save(plt, fig, path, layout=False)


def _frontier_order(points: Sequence[tuple[str, float, float]], on_frontier: Sequence[str]
                    ) -> list[tuple[str, float, float]]:
    return [p for name in on_frontier for p in points if p[0] == name]


Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in display pixels


def _box_gap(box: Box, x: float, y: float) -> float:
    """Pixels from a point to the nearest edge of a box (0 inside it)."""
    return math.hypot(max(box[0] - x, 0.0, x - box[2]), max(box[1] - y, 0.0, y - box[3]))


def _place_labels(fig: Any, ax: Any, points: Sequence[tuple[str, float, float]],
                  everyone: Sequence[tuple[str, float, float]], on_frontier: Sequence[str],
                  avoid: Sequence[Any] = ()) -> None:
    """Greedy label placement in display space, frontier labels first: for each group of
    (nearly) coincident ``points``, the first candidate offset (rings of growing radius around
    it) whose box overlaps no label, marker or frontier line (of ``everyone`` drawn), legend or
    ``avoid`` artist, stays inside the axes and, without a leader line, is nearer its own point
    than any other; else the candidate that breaks these the least."""
    from matplotlib.text import Text

    front = set(on_frontier)
    renderer = fig.canvas.get_renderer()
    def to_display(point: tuple[float, float]) -> tuple[float, float]:
        px, py = ax.transData.transform(point)
        return float(px), float(py)

    scale = fig.dpi / 100.0
    groups: list[tuple[float, float, list[str]]] = []
    for name, x, y in points:  # points closer than 3 px share a label (a bold one: all bold)
        px, py = to_display((x, y))
        for gx, gy, names in groups:
            qx, qy = to_display((gx, gy))
            if (name in front) == (names[0] in front) and max(abs(px - qx),
                                                              abs(py - qy)) <= 3 * scale:
                names.append(name)
                break
        else:
            groups.append((x, y, [name]))
    bounds = ax.get_window_extent(renderer)
    frame = (float(bounds.x0), float(bounds.y0), float(bounds.x1), float(bounds.y1))
    taken: list[Box] = []
    legend = ax.get_legend()
    for artist in [*([legend] if legend is not None else []), *avoid]:
        bb = artist.get_window_extent(renderer)
        taken.append((bb.x0 - 2, bb.y0 - 2, bb.x1 + 2, bb.y1 + 2))
    markers = [(name, *to_display((x, y))) for name, x, y in everyone]
    for name, px, py in markers:  # the markers, and a little room around them
        pad = (9.0 if name in front else 6.0) * scale
        taken.append((px - pad, py - pad, px + pad, py + pad))
    corners = [to_display((x, y)) for _, x, y in _frontier_order(everyone, on_frontier)]
    for (x0, y0), (x1, y1) in itertools.pairwise(corners):  # the step line: across, down
        taken.append((min(x0, x1), y0 - 2, max(x0, x1), y0 + 2))
        taken.append((x1 - 2, min(y0, y1), x1 + 2, max(y0, y1)))
    angles = (0, 30, -30, 60, -60, 90, -90, 150, -150, 180, 120, -120)
    candidates = [(r * math.cos(math.radians(a)), r * math.sin(math.radians(a)))
                  for r in (9, 16, 26, 38, 52, 68) for a in angles]

    def clash(box: Box, own: tuple[float, float], names: list[str], leader: bool) -> float:
        area = 0.0
        for other in taken:
            w = min(box[2], other[2]) - max(box[0], other[0])
            h = min(box[3], other[3]) - max(box[1], other[1])
            if w > 0 and h > 0:
                area += w * h
        outside = (max(0.0, frame[0] - box[0]) + max(0.0, box[2] - frame[2])
                   + max(0.0, frame[1] - box[1]) + max(0.0, box[3] - frame[3]))
        mine = _box_gap(box, *own)
        closer = not leader and any(_box_gap(box, px, py) < mine
                                    for name, px, py in markers if name not in names)
        return area + 1e4 * outside + (50.0 if closer else 0.0)

    def text_box(label: Any) -> Box:
        label.update_positions(renderer)  # where its offset puts it, at this layout
        bb = Text.get_window_extent(label, renderer)  # the text alone, not its leader line
        return (bb.x0 - 2, bb.y0 - 2, bb.x1 + 2, bb.y1 + 2)

    order = sorted(groups, key=lambda g: (not any(n in front for n in g[2]), g[0], g[1]))
    for x, y, names in order:
        own = tuple(to_display((x, y)))
        best: tuple[float, Any] | None = None
        for dx, dy in candidates:
            leader = math.hypot(dx, dy) > 20
            label = ax.annotate(
                ", ".join(names), (x, y), xytext=(dx, dy), textcoords="offset points",
                ha="left" if dx > 1 else "right" if dx < -1 else "center",
                va="bottom" if dy > 1 else "top" if dy < -1 else "center", fontsize=8,
                fontweight="bold" if names[0] in front else "normal", zorder=5,
                arrowprops={"arrowstyle": "-", "color": "0.5", "linewidth": 0.6,
                            "shrinkA": 0, "shrinkB": 4} if leader else None)
            bad = clash(text_box(label), (own[0], own[1]), names, leader)
            score = bad + 0.01 * math.hypot(dx, dy)
            if bad == 0 or best is None or score < best[0]:
                if best is not None:
                    best[1].remove()
                best = (score, label)
            else:
                label.remove()
            if bad == 0:
                break
        if best is not None:
            taken.append(text_box(best[1]))


def capacity_chart(curves: dict[str, Sequence[tuple[int, float]]], limit: float, path: Path,
                   title: str) -> Path:
    """eta_wait (%) against robots per server, one line per runtime, the limit dashed (both
    axes logarithmic; a ratio under 0.5% is drawn at 0.5%)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, points in curves.items():
        xs = [n for n, _ in points]
        ax.plot(xs, [max(0.5, 100 * eta) for _, eta in points], marker="o", markersize=3,
                label=name)
    ax.axhline(100 * limit, color="grey", linestyle="--", linewidth=1,
               label=f"capacity limit {100 * limit:g}%")
    # Log scales: the limit's neighbourhood and the saturated end both stay readable.
    sizes = sorted({n for points in curves.values() for n, _ in points})
    ax.set_xscale("log", base=2)
    ax.set_xticks(sizes, [str(n) for n in sizes], fontsize=8)
    ax.minorticks_off()
    ax.set_yscale("log")
    ticks = [0.5, 1, 2, 5, 10, 20, 50, 100]
    ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax.set_xlabel("robots sharing the server")
    ax.set_ylabel("waiting ratio eta_wait (%, log scale)")
    ax.set_title(clipped(title), fontsize=10)
    ax.legend(fontsize=8)
    return _save(plt, fig, path)
