"""Time-model profiles: TOML files that say how long sensing, inference and each unit take."""

from __future__ import annotations

import math
import random
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

from livevln.adapters.timemodel.server import ServerModel
from livevln.core.config import DurationPrior
from livevln.core.errors import ProfileError
from livevln.core.units import ActionUnit, Kind
from livevln.core.variants import PRESETS
from livevln.motion.chain import MotionMode
from livevln.motion.model import AxisLimits, Controller, MotionModel

DISTRIBUTIONS = ("constant", "normal", "lognormal", "pareto", "empirical")
PROFILE_VERSION = 1
MAX_EMPIRICAL_VALUES = 10_000
"""An empirical distribution holds at most this many measured values (a profile is at most
1 MiB: 10,000 values of a few digits each fit in a tenth of it)."""

# The paper's calibrated profiles (their `blocking` rows reproduce its native rows) and the
# simulated harsh conditions a scheduler comparison adds to them (docs/profiles.md, "Shipped
# profiles"). Nothing measured on the harsh ones is a paper number.
PAPER_PROFILES = ("navida-g1", "streamvln-g1")
HARSH_PROFILES = ("cloud", "shared-gpu", "slow-server", "cold-start", "outage", "drift")


@dataclass(frozen=True, slots=True)
class Distribution:
    """A positive random duration given by its median and a spread.

    spread means: normal, the standard deviation in seconds (truncated at 0); lognormal,
    sigma of log(x); pareto, the tail index (smaller is heavier; the median stays median_s);
    empirical, the smoothing: one of ``values`` drawn uniformly, times exp(N(0, spread))
    (0: the measured values themselves; median_s is their median); constant, nothing.
    """

    kind: str
    median_s: float
    spread: float = 0.0
    values: tuple[float, ...] = ()  # empirical: the measured values it resamples

    def __post_init__(self) -> None:
        if self.kind == "empirical" and not self.values:
            raise ProfileError("an empirical distribution needs at least one value")

    def sample(self, rng: random.Random) -> float:
        if self.kind == "empirical":
            value = self.values[int(rng.random() * len(self.values))]
            return value * math.exp(rng.gauss(0.0, self.spread)) if self.spread > 0 else value
        if self.median_s == 0.0 or self.kind == "constant":
            return self.median_s
        if self.kind == "normal":
            return max(0.0, rng.gauss(self.median_s, self.spread))
        if self.kind == "lognormal":
            return self.median_s * math.exp(rng.gauss(0.0, self.spread))
        # pareto: x_min * U^(-1/a) has median x_min * 2^(1/a)
        x_min = self.median_s / math.pow(2.0, 1.0 / self.spread)
        return x_min * rng.paretovariate(self.spread)

    def mean(self) -> float:
        if self.kind == "empirical":
            return math.fsum(self.values) / len(self.values) * math.exp(self.spread**2 / 2)
        if self.kind == "lognormal":
            return self.median_s * math.exp(self.spread**2 / 2)
        if self.kind == "pareto":
            if self.spread <= 1:
                return math.inf
            x_min = self.median_s / math.pow(2.0, 1.0 / self.spread)
            return self.spread * x_min / (self.spread - 1)
        return self.median_s


@dataclass(frozen=True, slots=True)
class UnitTiming:
    """Execution time of one unit of a kind: overhead + steps * per_step."""

    per_step_s: float
    overhead_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Profile:
    """A named, versioned time model (format: docs/profiles.md)."""

    name: str
    navigator: str
    description: str
    sense: Distribution
    network: Distribution
    inference: Distribution
    per_frame_s: float
    per_unit_s: float
    max_frames: int
    spike_probability: float
    spike_extra_s: float
    drift_per_minute_s: float
    forward: UnitTiming
    turn: UnitTiming
    relative_noise: float
    source: str = "<memory>"
    motion: MotionModel | None = None  # unit durations from physics instead of [units]
    warmup_extra_s: float = 0.0  # [warmup]: added to an episode's first pass, halving after
    warmup_requests: int = 1  # ... for this many first passes
    outage_at_s: float = 0.0  # [outage]: episode time the link goes down
    outage_duration_s: float = 0.0  # ... and for how long (0: no outage)
    server: ServerModel | None = None  # [server]: model time from a shared server's passes

    def warmup_s(self, index: int) -> float:
        """The warm-up extra of an episode's pass ``index`` (0 for the first):
        extra_s, extra_s / 2, ... for the first ``requests`` passes, then 0."""
        if index < 0 or index >= self.warmup_requests:
            return 0.0
        return self.warmup_extra_s / 2.0**index

    def outage_hold_s(self, t: float, latency: float) -> float:
        """What the outage adds to a request sent at ``t`` taking ``latency``: one in flight
        at any moment of [at_s, at_s + duration_s) starts over once the link is back, so
        it is answered (at_s + duration_s - t) + latency after it was sent."""
        if self.outage_duration_s <= 0.0:
            return 0.0
        back = self.outage_at_s + self.outage_duration_s
        if t < back and t + latency > self.outage_at_s:
            return back - t
        return 0.0

    def duration_prior(self, mode: MotionMode = MotionMode.DISCRETE) -> DurationPrior:
        """The nominal durations a runtime starts from (it refines them online). A robot that
        crosses boundaries at speed pays only the cruise time of a unit."""
        if mode is MotionMode.CONTINUOUS:
            motion = self.require_motion()
            step = ActionUnit(Kind.FORWARD, 1), ActionUnit(Kind.TURN_LEFT, 1)
            return DurationPrior(forward_per_step_s=motion.cruise_s(step[0]),
                                 turn_per_step_s=motion.cruise_s(step[1]))
        return DurationPrior(
            forward_per_step_s=self.forward.per_step_s,
            turn_per_step_s=self.turn.per_step_s,
            forward_overhead_s=self.forward.overhead_s,
            turn_overhead_s=self.turn.overhead_s,
        )

    def instant(self) -> Profile:
        """This profile with every latency zero (sensing, network, model time, spikes,
        warm-up, drift, outages, a shared server) and the same robot: its motion, actuation
        noise and handoff dead time, and its name, so that an episode draws the same unit
        durations. What a runtime does on it is the physical floor of this base and this
        navigator: the episode time no scheduler can beat."""
        zero = Distribution("constant", 0.0)
        return replace(self, sense=zero, network=zero, inference=zero, per_frame_s=0.0,
                       per_unit_s=0.0, spike_probability=0.0, spike_extra_s=0.0,
                       drift_per_minute_s=0.0, warmup_extra_s=0.0, outage_duration_s=0.0,
                       server=None)

    def require_motion(self) -> MotionModel:
        if self.motion is None:
            raise ProfileError(f"{self.source}: continuous motion needs a [motion] section "
                               "(see docs/profiles.md)")
        return self.motion

    def for_episode(self, seed: int, episode: int) -> ProfileTiming:
        return ProfileTiming(self, seed, episode)

    def to_dict(self) -> dict[str, Any]:
        def dist(d: Distribution) -> dict[str, Any]:
            values = {"values": list(d.values)} if d.kind == "empirical" else {}
            return {"distribution": d.kind, "median_s": d.median_s, "spread": d.spread,
                    **values}

        return {
            "name": self.name,
            "version": PROFILE_VERSION,
            "navigator": self.navigator,
            "description": self.description,
            "source": self.source,
            "sense": dist(self.sense),
            "network": dist(self.network),
            **({} if self.server is not None else {"inference": {
                **dist(self.inference),
                "per_frame_s": self.per_frame_s,
                "per_unit_s": self.per_unit_s,
                "max_frames": self.max_frames,
            }}),
            "spikes": {"probability": self.spike_probability, "extra_s": self.spike_extra_s},
            "drift": {"per_minute_s": self.drift_per_minute_s},
            "warmup": {"extra_s": self.warmup_extra_s, "requests": self.warmup_requests},
            "outage": {"at_s": self.outage_at_s, "duration_s": self.outage_duration_s},
            "units": {
                "relative_noise": self.relative_noise,
                "forward": {"per_step_s": self.forward.per_step_s,
                            "overhead_s": self.forward.overhead_s},
                "turn": {"per_step_s": self.turn.per_step_s, "overhead_s": self.turn.overhead_s},
            },
            **({} if self.motion is None else {"motion": _motion_dict(self.motion)}),
            **({} if self.server is None else {"server": self.server.to_dict()}),
        }


def _motion_dict(m: MotionModel) -> dict[str, Any]:
    def axis(a: AxisLimits) -> dict[str, float]:
        return {"max_velocity": a.max_velocity, "max_acceleration": a.max_acceleration}

    return {"controller": m.controller.value, "control_hz": m.control_hz,
            "dispatch_s": m.dispatch_s, "settle_s": m.settle_s, "blend_turns": m.blend_turns,
            # only where given: a profile without it reads (and hashes) as it did before
            **({"handoff_s": m.handoff_s} if m.handoff_s else {}),
            "forward": axis(m.forward),
            "turn": axis(m.turn)}


class ProfileTiming:
    """The TimingModel of one episode: independent seeded streams for each kind of draw, so
    that two runtimes on the same episode see the same latencies for their n-th request."""

    def __init__(self, profile: Profile, seed: int, episode: int) -> None:
        self.profile = profile
        base = f"{profile.name}:{seed}:{episode}"
        self._sense = random.Random(f"{base}:sense")
        self._latency = random.Random(f"{base}:latency")
        self._spike = random.Random(f"{base}:spike")
        self._units = random.Random(f"{base}:units")
        self._passes = 0  # inference passes so far: an episode is a fresh server session

    def sense_s(self) -> float:
        return self.profile.sense.sample(self._sense)

    def inference_s(self, *, frames: int, units: int, t: float, steps: int = 0) -> float:
        """The latency of a request sent ``t`` seconds into the episode (after sensing).
        Warm-up and outage draw nothing: without them the draws are what they always were."""
        p = self.profile
        index = self._passes
        self._passes += 1
        frames = max(1, min(frames, p.max_frames))
        latency = self.network_s()
        if p.server is not None:  # a server of one robot: a pass of one request, no queue
            images = p.server.images(frames, steps)
            latency += p.server.alone_s(frames, images, units) * p.server.jitter(self._latency)
        else:
            latency += p.inference.sample(self._latency)
            latency += p.per_frame_s * frames + p.per_unit_s * units
        latency += p.drift_per_minute_s * (t / 60.0)
        if p.spike_probability > 0 and self._spike.random() < p.spike_probability:
            latency += p.spike_extra_s
        if p.warmup_extra_s > 0:
            latency += p.warmup_s(index)
        latency = max(0.0, latency)
        if p.outage_duration_s > 0:
            latency += p.outage_hold_s(t, latency)
        return latency

    def network_s(self) -> float:
        """One round trip robot <-> server (a fleet's server adds its queue and pass)."""
        return self.profile.network.sample(self._latency)

    def unit_s(self, unit: ActionUnit) -> float:
        if unit.is_stop:
            return 0.0
        if self.profile.motion is not None:
            return self.profile.motion.discrete_s(unit, self.speed_factor())
        timing = self.profile.forward if unit.kind is Kind.FORWARD else self.profile.turn
        nominal = timing.overhead_s + timing.per_step_s * unit.steps
        noise = self._units.gauss(0.0, self.profile.relative_noise)
        return max(0.05 * nominal, nominal * (1.0 + noise))

    def speed_factor(self) -> float:
        """Actuation noise of one run of motion: the velocity it reaches is its limit times
        this, in (0, 1]. The noise may slow a run, never speed it past its cap: a draw
        ``N(0, relative_noise)`` of ``n`` > 0 gives 1 / (1 + n), one of ``n`` <= 0 the cap
        itself (one draw per run either way)."""
        noise = self._units.gauss(0.0, self.profile.relative_noise)
        return 1.0 / max(1.0, 1.0 + noise)

    def duration_prior(self) -> DurationPrior:
        return self.profile.duration_prior()


# ---- parsing ------------------------------------------------------------------------------


class _Section:
    """Reads one table of a profile, naming every field it complains about."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ProfileError(f"{source}: [{path}] must be a table, got {type(data).__name__}")
        self.data = dict(data)
        self.path = path
        self.source = source

    def field(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, message: str) -> ProfileError:
        return ProfileError(f"{self.source}: field '{self.field(key)}' {message}")

    def number(self, key: str, default: float | None = None, *, low: float = 0.0,
               high: float = math.inf) -> float:
        if key not in self.data:
            if default is None:
                raise self.error(key, "is missing")
            return default
        value = self.data.pop(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(key, f"must be a finite number, got {value}")
        if not low <= value <= high:
            raise self.error(key, f"must be between {low} and {high}, got {value}")
        return value

    def integer(self, key: str, default: int | None = None, *, low: int = 0,
                high: int = 2**31) -> int:
        value = self.number(key, None if default is None else float(default), low=low,
                            high=high)
        if not value.is_integer():
            raise self.error(key, f"must be a whole number, got {value}")
        return int(value)

    def flag(self, key: str, default: bool) -> bool:
        if key not in self.data:
            return default
        value = self.data.pop(key)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def text(self, key: str, default: str | None = None) -> str:
        if key not in self.data:
            if default is None:
                raise self.error(key, "is missing")
            return default
        value = self.data.pop(key)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        return value

    def section(self, key: str, required: bool = True) -> _Section:
        if key not in self.data:
            if required:
                raise self.error(key, "is missing (a table)")
            return _Section({}, self.field(key), self.source)
        return _Section(self.data.pop(key), self.field(key), self.source)

    def distribution(self, key: str, required: bool = True) -> tuple[Distribution, _Section]:
        sec = self.section(key, required)
        if not sec.data and not required:
            return Distribution("constant", 0.0), sec
        kind = sec.text("distribution", "lognormal")
        if kind not in DISTRIBUTIONS:
            raise sec.error(
                "distribution", f"must be one of {', '.join(DISTRIBUTIONS)}, got {kind!r}"
            )
        if kind == "empirical":
            return sec.empirical(), sec
        median = sec.number("median_s", high=3600.0)
        if kind == "constant":
            spread = sec.number("spread", 0.0)
        elif kind == "pareto":
            spread = sec.number("spread", low=0.5, high=100.0)
        else:
            spread = sec.number("spread", low=0.0, high=10.0)
        return Distribution(kind, median, spread), sec

    def empirical(self) -> Distribution:
        """An empirical distribution: ``values`` (the measured seconds, inline) and
        ``spread`` (0: resample them as they are; else the sigma of a lognormal kernel)."""
        if "median_s" in self.data:
            raise self.error("median_s", "must not be given with distribution = "
                                         "'empirical': it is the median of 'values'")
        if "values" not in self.data:
            raise self.error("values", "is missing (an array of measured seconds)")
        raw = self.data.pop("values")
        if not isinstance(raw, list) or not raw:
            raise self.error("values", f"must be a non-empty array of seconds, got {raw!r}"[:200])
        if len(raw) > MAX_EMPIRICAL_VALUES:
            raise self.error("values", f"holds {len(raw)} values: at most "
                                       f"{MAX_EMPIRICAL_VALUES}")
        values: list[float] = []
        for i, value in enumerate(raw):
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value) or not 0.0 <= value <= 3600.0:
                raise self.error("values", f"must hold seconds between 0 and 3600, got "
                                           f"{value!r} at index {i}")
            values.append(float(value))
        spread = self.number("spread", 0.0, high=2.0)
        ordered = sorted(values)
        n = len(ordered)
        median = ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) / 2
        return Distribution("empirical", median, spread, tuple(values))

    def done(self) -> None:
        if self.data:
            names = ", ".join(repr(self.field(k)) for k in sorted(self.data))
            raise ProfileError(f"{self.source}: unknown field(s) {names}")


def parse_profile(data: dict[str, Any], source: str = "<memory>") -> Profile:
    """Validate a profile mapping (as read from TOML) and build the Profile."""
    top = _Section(data, "", source)
    top.number("version", float(PROFILE_VERSION), low=1, high=PROFILE_VERSION)
    name = top.text("name")
    navigator = top.text("navigator")
    if navigator not in PRESETS:
        raise top.error("navigator", f"must be one of {', '.join(PRESETS)}, got {navigator!r}")
    description = top.text("description", "")
    sense, sense_sec = top.distribution("sense")
    sense_sec.done()
    network, net_sec = top.distribution("network", required=False)
    net_sec.done()
    server = _server(top.section("server", required=False))
    if server is not None and "inference" in top.data:
        raise top.error("inference", "must not be given with [server]: the model time comes "
                                     "from the server's passes")
    inference, inf_sec = top.distribution("inference", required=server is None)
    per_frame = inf_sec.number("per_frame_s", 0.0, high=60.0)
    per_unit = inf_sec.number("per_unit_s", 0.0, high=60.0)
    max_frames = int(inf_sec.number("max_frames", 9.0, low=1, high=1000))
    inf_sec.done()
    if server is not None:
        max_frames = server.max_frames
    spikes = top.section("spikes", required=False)
    spike_p = spikes.number("probability", 0.0, high=1.0)
    spike_extra = spikes.number("extra_s", 0.0, high=3600.0)
    spikes.done()
    drift = top.section("drift", required=False)
    drift_pm = drift.number("per_minute_s", 0.0, low=-60.0, high=60.0)
    drift.done()
    warmup = top.section("warmup", required=False)
    warmup_extra = warmup.number("extra_s", 0.0, high=3600.0)
    warmup_requests = warmup.integer("requests", 1, low=0, high=1000)
    warmup.done()
    outage = top.section("outage", required=False)
    outage_duration = outage.number("duration_s", 0.0, high=3600.0)
    # An outage needs its start; none at all (duration 0) needs nothing.
    outage_at = outage.number("at_s", 0.0 if outage_duration == 0 else None, high=86400.0)
    outage.done()
    motion = _motion(top.section("motion", required=False))
    units = top.section("units", required=motion is None)
    noise = units.number("relative_noise", 0.0, high=1.0)
    timings: dict[str, UnitTiming] = {}
    for kind in ("forward", "turn"):
        if motion is not None:
            if kind in units.data:
                raise units.error(kind, "must not be given with [motion]: unit durations "
                                        "come from the motion model")
            timings[kind] = _linear_fit(motion, Kind.FORWARD if kind == "forward"
                                        else Kind.TURN_LEFT)
            continue
        sec = units.section(kind)
        timings[kind] = UnitTiming(
            per_step_s=sec.number("per_step_s", low=0.001, high=600.0),
            overhead_s=sec.number("overhead_s", 0.0, high=600.0),
        )
        sec.done()
    units.done()
    top.done()
    return Profile(
        name=name,
        navigator=navigator,
        description=description,
        sense=sense,
        network=network,
        inference=inference,
        per_frame_s=per_frame,
        per_unit_s=per_unit,
        max_frames=max_frames,
        spike_probability=spike_p,
        spike_extra_s=spike_extra,
        drift_per_minute_s=drift_pm,
        forward=timings["forward"],
        turn=timings["turn"],
        relative_noise=noise,
        source=source,
        motion=motion,
        warmup_extra_s=warmup_extra,
        warmup_requests=warmup_requests,
        outage_at_s=outage_at,
        outage_duration_s=outage_duration,
        server=server,
    )


def _server(sec: _Section) -> ServerModel | None:
    """The [server] table, if there is one."""
    if not sec.data:
        return None
    model = ServerModel(
        max_batch=sec.integer("max_batch", 8, low=1, high=4096),
        batch_window_s=sec.number("batch_window_s", 0.0, high=10.0),
        pass_s=sec.number("pass_s", 0.01, high=60.0),
        encode_per_frame_s=sec.number("encode_per_frame_s", 0.0, high=60.0),
        prompt_tokens=sec.integer("prompt_tokens", 0, high=1_000_000),
        tokens_per_frame=sec.integer("tokens_per_frame", 0, high=1_000_000),
        prefill_per_token_s=sec.number("prefill_per_token_s", 0.0, high=1.0),
        tokens_per_unit=sec.integer("tokens_per_unit", 0, high=10_000),
        decode_per_token_s=sec.number("decode_per_token_s", 0.0, high=10.0),
        decode_batch_share=sec.number("decode_batch_share", 0.0, high=10.0),
        spread=sec.number("spread", 0.0, high=10.0),
        max_frames=sec.integer("max_frames", 9, low=1, high=1000),
        history=sec.text("history", "since_last"),
        policy=sec.text("policy", "fcfs"),
        batching=sec.text("batching", "static"),
        step_tokens=sec.integer("step_tokens", 2048, low=1, high=10_000_000),
        queue_report=sec.text("queue_report", "admission"),
        encode=sec.text("encode", "new_frames"),
    )
    sec.done()
    return model


def _motion(sec: _Section) -> MotionModel | None:
    """The [motion] table, if there is one."""
    if not sec.data:
        return None
    controller = sec.text("controller", Controller.GOAL_POSE.value)
    known = [c.value for c in Controller]
    if controller not in known:
        raise sec.error("controller", f"must be one of {', '.join(known)}, got {controller!r}")
    control_hz = sec.number("control_hz", 10.0, low=0.1, high=1000.0)
    dispatch = sec.number("dispatch_s", 0.0, high=10.0)
    settle = sec.number("settle_s", 0.0, high=10.0)
    handoff = sec.number("handoff_s", 0.0, high=10.0)
    blend = sec.flag("blend_turns", False)
    axes: dict[str, AxisLimits] = {}
    for kind in ("forward", "turn"):
        axis = sec.section(kind)
        axes[kind] = AxisLimits(axis.number("max_velocity", low=0.001, high=20.0),
                                axis.number("max_acceleration", low=0.001, high=100.0))
        axis.done()
    sec.done()
    return MotionModel(Controller(controller), control_hz, dispatch, settle, axes["forward"],
                       axes["turn"], blend_turns=blend, handoff_s=handoff)


def _linear_fit(motion: MotionModel, kind: Kind) -> UnitTiming:
    """overhead + steps * per_step through the model's 1- and 2-step units (exact once the
    base reaches its velocity limit within a step)."""
    one, two = (motion.discrete_s(ActionUnit(kind, n)) for n in (1, 2))
    return UnitTiming(per_step_s=two - one, overhead_s=max(0.0, 2 * one - two))


MAX_NESTING = 16
"""Arrays and inline tables nested deeper than this are refused before the TOML is parsed
(tomllib recurses once per level: a few hundred levels end in RecursionError); a profile's
values nest one level at most."""
MAX_PROFILE_BYTES = 1 << 20
"""A profile is a few kilobytes; a file over 1 MiB is refused before it is read."""


def too_deep(text: str) -> tuple[str, int] | None:
    """The first value of a TOML text nested deeper than ``MAX_NESTING`` (arrays and inline
    tables, strings and comments skipped): its key (with its table's name) and line, or
    None. A cheap scan, not a parser: the text's syntax is tomllib's to judge."""
    depth, line, value = 0, 1, False  # value: after a key's '=' (or inside brackets)
    table, key, line_start = "", "", 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c == "\n":
            line += 1
            if depth == 0:
                value, line_start = False, i + 1
        elif c == "#":
            end = text.find("\n", i)
            i = n if end < 0 else end
            continue
        elif c in "\"'":
            quote = c * 3 if text.startswith(c * 3, i) else c
            j = i + len(quote)
            while j < n and not text.startswith(quote, j):
                if text[j] == "\n":
                    if len(quote) == 1:
                        break  # an unterminated string: tomllib's to report
                    line += 1
                j += 2 if c == '"' and text[j] == "\\" else 1
            i = j if j >= n or text[j] == "\n" else j + len(quote)
            continue
        elif depth == 0 and not value:
            if c == "=":
                name = text[line_start:i].strip()
                key, value = f"{table}.{name}" if table else name, True
            elif c == "[" and not text[line_start:i].strip():  # a table header
                end = text.find("\n", i)
                table = text[i:n if end < 0 else end].split("#")[0].strip().strip("[]").strip()
        elif c in "[{":
            depth += 1
            if depth > MAX_NESTING:
                return key, line
        elif c in "]}":
            depth = max(0, depth - 1)
        i += 1
    return None


def builtin_profiles() -> list[str]:
    folder = resources.files("livevln.adapters.timemodel") / "profiles"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a shipped profile by name (``navida-g1``) or a user's file by path."""
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists() or "/" in text_name:
        if not path.is_file():
            raise ProfileError(f"profile file {text_name!r} does not exist")
        size = path.stat().st_size
        if size > MAX_PROFILE_BYTES:
            raise ProfileError(f"profile file {text_name!r} is {size} bytes: a profile is at "
                               f"most {MAX_PROFILE_BYTES} (1 MiB)")
        source, raw = str(path), path.read_bytes()[:MAX_PROFILE_BYTES + 1]
    else:
        if text_name not in builtin_profiles():
            raise ProfileError(
                f"unknown profile {text_name!r}; shipped: {', '.join(builtin_profiles())}, "
                "or pass a path to a .toml file"
            )
        res = resources.files("livevln.adapters.timemodel") / "profiles" / f"{text_name}.toml"
        source, raw = f"{text_name}.toml", res.read_bytes()
    if len(raw) > MAX_PROFILE_BYTES:  # it grew since it was measured
        raise ProfileError(f"{source}: over {MAX_PROFILE_BYTES} bytes (1 MiB): not a profile")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{source}: not UTF-8 text ({exc.reason})") from None
    deep = too_deep(text)
    if deep is not None:
        raise ProfileError(f"{source}: field '{deep[0]}' (line {deep[1]}) nests arrays or "
                           f"tables more than {MAX_NESTING} levels deep: not a profile")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:  # a nesting the scan does not see (it should see them all)
        raise ProfileError(f"{source}: nested too deeply to be read: not a profile") from None
    return parse_profile(data, source)
