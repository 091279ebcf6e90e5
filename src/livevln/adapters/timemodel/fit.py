"""Fit a profile to measurements (``livevln profile fit``): lognormal parts by maximum
likelihood, stalls pulled out as [spikes], an empirical alternative, unit durations and the
handoff's dead time from a log, written as a profile TOML with its reasons in its comments."""

from __future__ import annotations

import json
import math
import statistics
import textwrap
from dataclasses import dataclass, field, replace

from livevln.adapters.timemodel.measured import Measured, Request, UnitRun
from livevln.adapters.timemodel.profile import (
    MAX_EMPIRICAL_VALUES,
    Distribution,
    Profile,
    UnitTiming,
    parse_profile,
)
from livevln.core.errors import ProfileError
from livevln.core.units import ActionUnit, Kind
from livevln.motion.model import AxisLimits, MotionModel

FLOOR_S = 1e-3
"""A residual model time below 1 ms (the fitted per-frame term took more than a request's
whole latency: noise) is taken as 1 ms, so that its logarithm exists."""
SPIKE_FACTOR = 2.0
"""A stall is at least this many times the median of its part..."""
SPIKE_SIGMAS = 4.0
"""... and this many robust standard deviations (1.4826 MAD) of the log above it."""
MAX_SPIKE_SHARE = 0.25
"""An outlier mode holds at least 2 values and at most this share of them; more is a second
mode of the latency itself (its own lognormal would be wrong either way: say so, refit)."""
MIN_REGRESSION = 10
"""Requests needed before the per-frame or per-unit term is fitted (and 3 distinct counts)."""


@dataclass(frozen=True, slots=True)
class PartFit:
    """One random part of the latency: what was measured, and its two models."""

    name: str  # sense, network or inference
    values: tuple[float, ...]  # the measured seconds (inference: after the per-frame terms)
    lognormal: Distribution  # by maximum likelihood, on the values outside the outlier mode
    empirical: Distribution  # every value, resampled (smoothed by the kernel's sigma)
    spikes: tuple[float, ...] = ()  # the outlier mode's values ([spikes]), if there is one

    @property
    def spike_probability(self) -> float:
        return len(self.spikes) / len(self.values) if self.values else 0.0

    @property
    def spike_extra_s(self) -> float:
        if not self.spikes:
            return 0.0
        bulk = sorted(self.values)[: len(self.values) - len(self.spikes)]
        return max(0.0, statistics.median(self.spikes) - statistics.median(bulk))


@dataclass(slots=True)
class ProfileFit:
    """The outcome: the TOML written, the profile it parses to, the other kind's profile
    (both are compared in the plot) and every part's fit."""

    text: str
    profile: Profile
    parametric: Profile
    empirical: Profile
    parts: dict[str, PartFit]
    measured: Measured
    per_frame_s: float
    per_unit_s: float
    notes: list[str] = field(default_factory=list)


def lognormal_mle(values: list[float] | tuple[float, ...]) -> tuple[float, float]:
    """The lognormal's maximum-likelihood median exp(mean log x) and sigma (the standard
    deviation of log x, divided by n: the MLE, not the unbiased estimate)."""
    logs = [math.log(max(v, FLOOR_S)) for v in values]
    mu = math.fsum(logs) / len(logs)
    sigma = math.sqrt(math.fsum((x - mu) ** 2 for x in logs) / len(logs))
    return math.exp(mu), sigma


def outlier_mode(values: list[float] | tuple[float, ...]) -> list[int]:
    """The indices of a clear outlier mode (stalls): values at least ``SPIKE_FACTOR`` times
    the median and ``SPIKE_SIGMAS`` robust sigmas of the log above it, when there are at
    least 2 of them and at most ``MAX_SPIKE_SHARE`` of all; else none."""
    n = len(values)
    if n < 8:
        return []
    logs = [math.log(max(v, FLOOR_S)) for v in values]
    centre = statistics.median(logs)
    mad = 1.4826 * statistics.median(abs(x - centre) for x in logs)
    cut = centre + max(SPIKE_SIGMAS * mad, math.log(SPIKE_FACTOR))
    out = [i for i, x in enumerate(logs) if x > cut]
    return out if 2 <= len(out) <= MAX_SPIKE_SHARE * n else []


def fit_part(name: str, values: list[float], *, spikes: bool, smooth: float) -> PartFit:
    """Fit one part; ``spikes``: pull a clear outlier mode out (it becomes [spikes])."""
    out = set(outlier_mode(values)) if spikes else set()
    bulk = [v for i, v in enumerate(values) if i not in out]
    if max(values) < FLOOR_S / 10:  # nothing measurable (a CSV's sense of zeros)
        zero = Distribution("constant", 0.0)
        return PartFit(name, tuple(values), zero, zero)
    median, sigma = lognormal_mle(bulk)
    rounded = tuple(round(max(0.0, v), 4) for v in values)
    if len(rounded) > MAX_EMPIRICAL_VALUES:  # its quantiles, evenly spaced: the same CDF
        ordered = sorted(rounded)
        rounded = tuple(ordered[int((i + 0.5) * len(ordered) / MAX_EMPIRICAL_VALUES)]
                        for i in range(MAX_EMPIRICAL_VALUES))
    empirical = Distribution("empirical", statistics.median(rounded), smooth, rounded)
    return PartFit(name, tuple(values), Distribution("lognormal", median, sigma), empirical,
                   tuple(sorted(values[i] for i in out)))


def _least_squares(rows: list[list[float]], y: list[float]) -> list[float]:
    import numpy as np

    solution, *_ = np.linalg.lstsq(np.array(rows), np.array(y), rcond=None)
    return [float(c) for c in solution]


def regress(requests: list[Request], base: Profile, notes: list[str]
            ) -> tuple[float, float, list[float]]:
    """``l_infer = model time + per_frame_s * frames + per_unit_s * units``: the two terms
    by least squares on the requests outside the outlier mode (a term whose count hardly
    varies in the logs is kept from the base, and a negative one is 0), and the residual
    model time of every request."""
    frames = [min(max(1, r.frames), base.max_frames) for r in requests]
    units = [r.units for r in requests]
    y = [r.l_infer for r in requests]
    fit_f = len(y) >= MIN_REGRESSION and len(set(frames)) >= 3
    fit_u = len(y) >= MIN_REGRESSION and len(set(units)) >= 3
    per_frame, per_unit = base.per_frame_s, base.per_unit_s
    keep = list(range(len(y)))
    for _ in range(3):  # fit, pull the stalls out, refit on the rest
        terms = [name for name, on in (("frame", fit_f), ("unit", fit_u)) if on]
        while terms:
            rows = [[1.0] + [float(frames[i] if t == "frame" else units[i]) for t in terms]
                    for i in keep]
            fixed = [y[i] - (0.0 if "frame" in terms else per_frame * frames[i])
                     - (0.0 if "unit" in terms else per_unit * units[i]) for i in keep]
            coef = dict(zip(terms, _least_squares(rows, fixed)[1:], strict=True))
            negative = [t for t in terms if coef[t] < 0]
            if not negative:
                per_frame = coef.get("frame", per_frame)
                per_unit = coef.get("unit", per_unit)
                break
            for t in negative:  # a negative cost per frame is noise: it is 0
                terms.remove(t)
                if t == "frame":
                    per_frame = 0.0
                else:
                    per_unit = 0.0
        residual = [y[i] - per_frame * frames[i] - per_unit * units[i] for i in range(len(y))]
        out = set(outlier_mode(residual))
        keep = [i for i in range(len(y)) if i not in out]
    residual = [y[i] - per_frame * frames[i] - per_unit * units[i] for i in range(len(y))]
    notes.append(f"per_frame_s: {'fitted' if fit_f else 'from the base (too few frame counts)'}"
                 f"; per_unit_s: {'fitted' if fit_u else 'from the base (too few unit counts)'}"
                 " (least squares of l_infer on the frames and units of each request)")
    floored = sum(1 for r in residual if r < FLOOR_S)
    if floored:
        notes.append(f"{floored} request(s) took less than the fitted per-frame and per-unit "
                     f"terms: their model time is taken as {FLOOR_S * 1000:.0f} ms")
    return per_frame, per_unit, [max(r, FLOOR_S) for r in residual]


def _durations(units: list[UnitRun], kind: str) -> list[tuple[int, float, int]]:
    """(steps, median duration, count) per step count of one kind: the median, so that
    actuation noise (which only slows a run) stays the base's relative_noise."""
    groups: dict[int, list[float]] = {}
    for u in units:
        if u.kind == kind and u.steps > 0:
            groups.setdefault(u.steps, []).append(u.duration_s)
    return [(s, statistics.median(d), len(d)) for s, d in sorted(groups.items())]


def _line(points: list[tuple[int, float, int]]) -> tuple[float, float]:
    """Weighted least squares ``duration = intercept + slope * steps``."""
    w = sum(n for _, _, n in points)
    mx = sum(s * n for s, _, n in points) / w
    my = sum(d * n for _, d, n in points) / w
    sxx = sum(n * (s - mx) ** 2 for s, _, n in points)
    slope = sum(n * (s - mx) * (d - my) for s, d, n in points) / sxx
    return my - slope * mx, slope


def _velocity_for(motion: MotionModel, kind: Kind, steps: int, duration: float) -> float:
    """The velocity limit at which a unit of ``steps`` from rest takes ``duration`` (the
    base's acceleration, dispatch and settling kept), by bisection: the time falls as the
    limit rises."""
    low, high = 1e-3, 20.0
    for _ in range(60):
        mid = math.sqrt(low * high)
        axis = AxisLimits(mid, motion.limits(kind).max_acceleration)
        trial = replace(motion, forward=axis) if kind is Kind.FORWARD \
            else replace(motion, turn=axis)
        if trial.discrete_s(ActionUnit(kind, steps)) > duration:
            low = mid
        else:
            high = mid
    return math.sqrt(low * high)


def fit_units(measured: Measured, base: Profile, notes: list[str]
              ) -> tuple[MotionModel | None, dict[str, UnitTiming]]:
    """Unit durations from the log's units run from rest (discrete motion), per kind, from
    the median duration of each step count.

    Two step counts or more: a line through them. With a base [motion], the velocity limit
    is the step over its slope and the acceleration what its intercept leaves after the
    base's dispatch and settling (scaled down if they take it all); without one, the lines
    are [units] tables. One step count (StreamVLN's single actions): the velocity limit (or
    the base's line, scaled) at which that unit takes its median. A kind the log has no
    unit of stays the base's."""
    timings = {"forward": base.forward, "turn": base.turn}
    lines: dict[str, tuple[float, float]] = {}
    points: dict[str, list[tuple[int, float, int]]] = {}
    if measured.units and measured.motion != "discrete":
        notes.append("unit durations: from the base (the logs ran continuous motion, where a "
                     "unit's time depends on its neighbours)")
    elif measured.units:
        said = []
        for kind in ("forward", "turn"):
            points[kind] = _durations(measured.units, kind)
            if len(points[kind]) >= 2:
                intercept, slope = _line(points[kind])
                if slope > 0 and intercept >= 0:
                    lines[kind] = (intercept, slope)
                    said.append(f"{kind} fitted ({intercept:.3f} s + {slope:.3f} s a step)")
                    continue
            if len(points[kind]) == 1:
                steps, duration, n = points[kind][0]
                said.append(f"{kind} fitted to {n} units of {steps} step(s) ({duration:.3f} s)")
            else:
                points.pop(kind)
                said.append(f"{kind} from the base (no unit of it in the logs fits a line)")
        notes.append("unit durations (the median of each step count): " + "; ".join(said))
    single = {k: v[0] for k, v in points.items() if k not in lines}
    handoff = statistics.fmean(measured.handoffs) if measured.handoffs else None
    motion = base.motion
    for kind, (intercept, slope) in lines.items():  # the [units] tables, if there is no model
        timings[kind] = UnitTiming(per_step_s=slope, overhead_s=intercept)
    for kind, (steps, duration, _) in single.items():
        t = timings[kind]
        factor = duration / (t.overhead_s + steps * t.per_step_s)
        timings[kind] = UnitTiming(t.per_step_s * factor, t.overhead_s * factor)
    if motion is None:
        return None, timings
    try:
        motion = _fit_motion(motion, lines, single, points, notes)
    except _Misfit as exc:
        notes.append(f"[motion]: {exc}, so the unit durations are [units] tables (lines "
                     "through them) and no [motion]: --motion continuous needs one")
        return None, timings
    if handoff is not None:
        motion = replace(motion, handoff_s=handoff)
        notes.append(f"handoff_s: the mean of {len(measured.handoffs)} handoffs' dead time (a "
                     "round's first unit starting after both its reply and the empty queue; "
                     "the mean, so that their sum, which is waiting, is kept)")
    return motion, timings


class _Misfit(Exception):
    """The base's motion model cannot take the measured unit durations."""


def _fit_motion(motion: MotionModel, lines: dict[str, tuple[float, float]],
                single: dict[str, tuple[int, float, int]],
                points: dict[str, list[tuple[int, float, int]]], notes: list[str]
                ) -> MotionModel:
    """The base's motion model with the velocity limits (and, from lines, accelerations)
    that give the measured durations; ``_Misfit`` when none does within 10%."""
    if lines:
        fixed = motion.dispatch_s + motion.stop_settle_s
        room = min(c for c, _ in lines.values())
        scale = 1.0 if fixed <= 0.8 * room else 0.5 * room / fixed
        if scale < 1.0:
            notes.append(f"dispatch_s and settle_s: the base's, scaled by {scale:.2f} to leave "
                         "room for braking inside the fitted intercept")
            motion = replace(motion, dispatch_s=motion.dispatch_s * scale,
                             settle_s=motion.settle_s * scale)
            fixed *= scale
        axes = {"forward": motion.forward, "turn": motion.turn}
        step = {"forward": motion.steps.forward_m, "turn": math.radians(motion.steps.turn_deg)}
        for kind, (intercept, slope) in lines.items():
            velocity = step[kind] / slope
            axes[kind] = AxisLimits(velocity, velocity / max(intercept - fixed, 1e-3))
        motion = replace(motion, forward=axes["forward"], turn=axes["turn"])
    for kind, (steps, duration, _) in single.items():
        k = Kind.FORWARD if kind == "forward" else Kind.TURN_LEFT
        if duration <= motion.dispatch_s + motion.stop_settle_s:
            raise _Misfit(f"{kind} units took {duration:.3f} s, no more than the base's "
                          "dispatch and settling")
        axis = AxisLimits(_velocity_for(motion, k, steps, duration),
                          motion.limits(k).max_acceleration)
        motion = replace(motion, forward=axis) if k is Kind.FORWARD \
            else replace(motion, turn=axis)
    for kind, found in points.items():  # a unit too short to reach its velocity breaks a line
        k = Kind.FORWARD if kind == "forward" else Kind.TURN_LEFT
        for steps, duration, _ in found:
            model = motion.discrete_s(ActionUnit(k, steps))
            if abs(model - duration) > 0.1 * duration:
                raise _Misfit(f"{kind} units of {steps} step(s) took {duration:.3f} s, the "
                              f"base's motion model fitted to them {model:.3f} s")
    return motion


# ---- the TOML ---------------------------------------------------------------------------


def _num(x: float) -> str:
    text = f"{x:.6g}"
    return text if any(c in text for c in ".en") else text + ".0"


def _dist(d: Distribution) -> list[str]:
    if d.kind == "constant":
        return ['distribution = "constant"', f"median_s = {_num(d.median_s)}"]
    if d.kind != "empirical":
        return [f'distribution = "{d.kind}"', f"median_s = {_num(d.median_s)}",
                f"spread = {_num(d.spread)}"]
    out = ['distribution = "empirical"',
           f"spread = {_num(d.spread)}          # smoothing: each draw is a measured value "
           "times exp(N(0, spread))", "values = ["]
    for i in range(0, len(d.values), 10):
        out.append("    " + ", ".join(f"{v:.4f}" for v in d.values[i:i + 10]) + ",")
    return [*out, "]"]


def render(name: str, base: Profile, parts: dict[str, PartFit], *, empirical: bool,
           per_frame_s: float, per_unit_s: float, motion: MotionModel | None,
           timings: dict[str, UnitTiming], header: list[str]) -> str:
    """The profile TOML: the header's comment lines, then the tables."""
    def pick(part: str) -> Distribution:
        if part not in parts:
            return Distribution("constant", 0.0)
        return parts[part].empirical if empirical else parts[part].lognormal

    inference = parts["inference"]
    spike_p = 0.0 if empirical else inference.spike_probability
    label = "empirical" if empirical else "lognormal"
    lines = [f"# {line}".rstrip() for h in header for line in textwrap.wrap(h, 92) or [""]]
    lines += [
             f"name = {json.dumps(name)}", "version = 1", f'navigator = "{base.navigator}"',
             f'description = "fitted by livevln profile fit ({label})"',
             "", "[sense]                 # capture, encode and post on the robot",
             *_dist(pick("sense")),
             "", "[network]               # round trip robot <-> server", *_dist(pick("network")),
             "", "[inference]             # model time (see the header for what it holds)",
             *_dist(pick("inference")),
             f"per_frame_s = {_num(per_frame_s)}", f"per_unit_s = {_num(per_unit_s)}",
             f"max_frames = {base.max_frames}"]
    if spike_p > 0:
        lines += ["", f"[spikes]                # the outlier mode: {len(inference.spikes)} of "
                      f"{len(inference.values)} requests",
                  f"probability = {_num(spike_p)}", f"extra_s = {_num(inference.spike_extra_s)}"]
    lines += ["", "[units]", f"relative_noise = {_num(base.relative_noise)}"]
    if motion is None:
        for kind in ("forward", "turn"):
            t = timings[kind]
            lines += ["", f"[units.{kind}]", f"per_step_s = {_num(t.per_step_s)}",
                      f"overhead_s = {_num(t.overhead_s)}"]
    else:
        lines += ["", "[motion]", f'controller = "{motion.controller.value}"',
                  f"control_hz = {_num(motion.control_hz)}",
                  f"dispatch_s = {_num(motion.dispatch_s)}",
                  f"settle_s = {_num(motion.settle_s)}",
                  f"handoff_s = {_num(motion.handoff_s)}",
                  f"blend_turns = {'true' if motion.blend_turns else 'false'}"]
        for kind, axis in (("forward", motion.forward), ("turn", motion.turn)):
            lines += ["", f"[motion.{kind}]", f"max_velocity = {_num(axis.max_velocity)}",
                      f"max_acceleration = {_num(axis.max_acceleration)}"]
    return "\n".join(lines) + "\n"


def fit_profile(measured: Measured, base: Profile, name: str, *, empirical: bool = False,
                smooth: float = 0.0) -> ProfileFit:
    """Fit a profile to ``measured``; the profile TOML holds the lognormal parts (with
    [spikes]) or, with ``empirical``, the measured values themselves."""
    if not 0.0 <= smooth <= 2.0:
        raise ProfileError(f"the smoothing must be between 0 and 2 (sigma of the log), got "
                           f"{smooth}")
    notes: list[str] = []
    parts: dict[str, PartFit] = {}
    if measured.requests:  # a log: sense measured, network and model time in one number
        per_frame, per_unit, model = regress(measured.requests, base, notes)
        split = ["[sense] is t_send - t_sense of each round (the robot's capture, encode and",
                 "post). A log cannot tell the network from the model time: both are in",
                 "l_infer = t_recv - t_send, so [network] is 0 and [inference] holds all of it,",
                 "minus per_frame_s * frames + per_unit_s * units of each request."]
    else:
        per_frame, per_unit, model = 0.0, 0.0, list(measured.latency)
        if measured.whole:
            split = ["The CSV's one column is the whole latency of a request (capture to reply):",
                     "it cannot be split, so [sense] and [network] are 0 and [inference] holds",
                     "all of it. Nothing says how many frames a request carried:",
                     "per_frame_s = per_unit_s = 0 (every request costs what was measured)."]
        else:
            split = ["The CSV's named columns are the parts they name; a part it has no column",
                     "for is 0. per_frame_s = per_unit_s = 0: nothing says how many frames a",
                     "request carried (every request costs what was measured)."]
    if measured.sense:
        parts["sense"] = fit_part("sense", measured.sense, spikes=False, smooth=smooth)
    if measured.network:
        parts["network"] = fit_part("network", measured.network, spikes=False, smooth=smooth)
    parts["inference"] = fit_part("inference", model, spikes=True, smooth=smooth)
    motion, timings = fit_units(measured, base, notes)
    inference = parts["inference"]
    header = [f"Fitted by `livevln profile fit` from {measured.source}; base profile "
              f"{base.name} (navigator, max_frames, relative_noise and whatever the "
              "measurements do not give).", "", *split, "",
              "Parametric: each part lognormal by maximum likelihood (median = exp(mean log x),",
              "spread = the standard deviation of log x), on the values outside the outlier mode.",
              ("Stalls: " + (f"{len(inference.spikes)} of {len(inference.values)} model times are "
                             f"a clear outlier mode, [spikes] (+{inference.spike_extra_s:.3f} s)."
                             if inference.spikes else "no clear outlier mode, no [spikes].")),
              "Empirical (--empirical): each part resamples its measured values, [spikes] then",
              "being among them; spread smooths them (a lognormal kernel).",
              *notes]
    texts = {kind: render(name, base, parts, empirical=kind, per_frame_s=per_frame,
                          per_unit_s=per_unit, motion=motion, timings=timings, header=header)
             for kind in (False, True)}
    import tomllib

    profiles = {kind: parse_profile(tomllib.loads(text), f"{name}.toml")
                for kind, text in texts.items()}
    return ProfileFit(texts[empirical], profiles[empirical], profiles[False], profiles[True],
                      parts, measured, per_frame, per_unit, notes)
