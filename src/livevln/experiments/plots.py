"""Report figures: per-round timelines, top-down trajectories, waiting-ratio bars (matplotlib)."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - the [report] extra is missing
        raise RuntimeError("plots need matplotlib: pip install 'livevln[report]'") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


LANE_COLOURS = {"sense": "#4c72b0", "infer": "#dd8452", "guard": "#55a868", "backup": "#c44e52",
                "gap": "#f2c4c4"}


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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    ax.set_title(textwrap.fill(title, 80), fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    ax.set_title(textwrap.fill(title, 80), fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    top.set_title("\n".join(textwrap.wrap(title, 120)), fontsize=9, loc="left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
