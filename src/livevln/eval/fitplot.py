"""The figure of ``profile fit --plot``: measured CDFs against what the fitted profiles draw."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.fit import ProfileFit
from livevln.adapters.timemodel.profile import Distribution, Profile
from livevln.core.units import ActionUnit, Kind
from livevln.eval.plots import _pyplot, _save

DRAWS = 20_000
"""Draws of each model per panel (its CDF is theirs: what the simulator would draw)."""
COLOURS = {"measured": "#222222", "lognormal": "#dd8452", "empirical": "#4c72b0"}


def _ecdf(ax: Any, values: list[float], label: str, colour: str, *, step: bool) -> None:
    xs = sorted(values)
    ys = [(i + 1) / len(xs) for i in range(len(xs))]
    if step:
        ax.step(xs, ys, where="post", color=colour, lw=1.4, label=label)
    else:  # wide and pale: the empirical model lies on the measured steps
        ax.plot(xs, ys, color=colour, lw=3.0, alpha=0.6, label=label)


def _part(profile: Profile, part: str, rng: random.Random) -> float:
    """One draw of a part as the profile draws it (the model time with its spikes)."""
    dist: Distribution = getattr(profile, part)
    value = dist.sample(rng)
    if part == "inference" and profile.spike_probability > 0 \
            and rng.random() < profile.spike_probability:
        value += profile.spike_extra_s
    return value


def _requests(fit: ProfileFit, profile: Profile) -> list[float]:
    """``sense + l_infer`` drawn by ``profile`` for the measured requests' frames and units
    (through the profile's own timing model, as ``simulate`` draws them)."""
    m = fit.measured
    shapes = [(r.frames, r.units) for r in m.requests] or [(1, 0)] * len(m.latency)
    per = max(1, DRAWS // len(shapes))
    out: list[float] = []
    for k in range(per):
        timing = profile.for_episode(seed=0, episode=k)
        out += [timing.sense_s() + timing.inference_s(frames=f, units=u, t=0.0)
                for f, u in shapes]
    return out


def _measured_requests(fit: ProfileFit) -> list[float]:
    m = fit.measured
    if m.requests:
        return [s + r.l_infer for s, r in zip(m.sense, m.requests, strict=True)]
    parts = [v for v in (m.sense, m.network, m.latency) if v]
    return [sum(p[i] for p in parts) for i in range(len(m.latency))]


def plot_fit(fit: ProfileFit, path: Path) -> Path:
    """Panels: the latency the guard covers per request, each measured part, and (from a
    log) unit durations; each the measured CDF against the lognormal and empirical fits."""
    plt = _pyplot()
    first = "sense + l_infer per request (s)" if fit.measured.requests \
        else "latency per request, the parts summed (s)"
    panels: list[tuple[str, list[float], list[float], list[float]]] = [(
        first, _measured_requests(fit),
        _requests(fit, fit.parametric), _requests(fit, fit.empirical))]
    for part in ("sense", "network", "inference"):
        if fit.measured.whole:
            break  # one column: the part is the whole latency, drawn above
        if part in fit.parts and fit.parts[part].lognormal.kind != "constant":
            rng = random.Random(f"plot:{part}")
            title = ("model time, per-frame terms taken out (s)" if part == "inference"
                     and fit.measured.requests else f"{part} (s)")
            panels.append((title, list(fit.parts[part].values),
                           [_part(fit.parametric, part, rng) for _ in range(DRAWS)],
                           [_part(fit.empirical, part, rng) for _ in range(DRAWS)]))
    units = fit.measured.units if fit.measured.motion == "discrete" else []
    count = len(panels) + (1 if units else 0)
    cols = 2 if count > 1 else 1
    rows = (count + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.2 * cols, 4.2 * rows), squeeze=False)
    flat = [ax for row in axes for ax in row]
    for ax, (title, measured, lognormal, empirical) in zip(flat, panels, strict=False):
        _ecdf(ax, lognormal, "lognormal fit" + (" + [spikes]" if fit.parametric
                                                   .spike_probability > 0 else ""),
              COLOURS["lognormal"], step=False)
        smooth = fit.empirical.inference.spread
        _ecdf(ax, empirical, "empirical (resampled" + (f", smoothed {smooth:g}" if smooth
                                                       else "") + ")",
              COLOURS["empirical"], step=False)
        _ecdf(ax, measured, f"measured ({len(measured)})", COLOURS["measured"], step=True)
        hi = sorted(measured)[-1] * 1.3
        ax.set_xlim(0.0, max(hi, 1e-3))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("seconds")
        ax.set_ylabel("fraction of requests at or below")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    if units:
        ax = flat[len(panels)]
        model = fit.parametric
        for kind, k, colour in (("forward", Kind.FORWARD, "#55a868"),
                                ("turn", Kind.TURN_LEFT, "#8172b3")):
            runs = [u for u in units if u.kind == kind]
            if not runs:
                continue
            ax.scatter([u.steps + (0.08 if kind == "turn" else -0.08) for u in runs],
                       [u.duration_s for u in runs], s=14, alpha=0.6, color=colour,
                       label=f"{kind}, measured ({len(runs)})")
            steps = sorted({u.steps for u in runs})
            nominal = [model.motion.discrete_s(ActionUnit(k, s)) if model.motion is not None
                       else (model.forward if kind == "forward" else model.turn).overhead_s
                       + s * (model.forward if kind == "forward" else model.turn).per_step_s
                       for s in steps]
            ax.plot(steps, nominal, color=colour, lw=1.5, marker="o",
                    label=f"{kind}, fitted (no noise)")
        ax.set_title("unit durations from rest (s)", fontsize=10)
        ax.set_xlabel("primitive steps in the unit")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in flat[count:]:
        ax.set_visible(False)
    fig.suptitle(f"{fit.profile.name}: {fit.measured.source}, measured against the fitted "
                 "profiles", fontsize=11)
    return _save(plt, fig, path)
