"""The named runtime variants of the paper and its peers, each one RuntimeConfig of the core."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from livevln.core.config import (
    ApplyMode,
    BackupRule,
    BudgetConfig,
    DurationPrior,
    Estimator,
    GuardRule,
    PrefixMode,
    RuntimeConfig,
    SenseTrigger,
)
from livevln.core.errors import ConfigError


@dataclass(frozen=True, slots=True)
class NavigatorPreset:
    """What a runtime must know about a navigator family to configure itself for it."""

    name: str
    horizon: int  # units per call
    native_execute: int | None  # units the native blocking loop executes per call (None: all)
    max_merge: int  # primitive steps one unit may merge
    fixed_guard: int  # k for livevln-fixed


PRESETS: dict[str, NavigatorPreset] = {
    # StreamVLN decodes 4 primitive actions per call and its native loop runs all of them;
    # the paper fixes its real-robot guard at 2 actions.
    "streamvln": NavigatorPreset("streamvln", horizon=4, native_execute=None, max_merge=1,
                                 fixed_guard=2),
    # NaVIDA answers up to 3 sub-actions of up to 3 merged steps; its native loop runs 2.
    "navida": NavigatorPreset("navida", horizon=3, native_execute=2, max_merge=3, fixed_guard=1),
}


Options = dict[str, Any]
"""RuntimeConfig fields: one policy choice of a slot."""
Choice = Options | Callable[[NavigatorPreset], Options]
"""A slot's choice, fixed or for a navigator preset."""

# ---- the choices, slot by slot (livevln.core.policies: compose) ------------------------------

# When to sense.
AT_EMPTY: Options = {"sense": SenseTrigger.EMPTY}
AT_HANDOFF: Options = {"sense": SenseTrigger.HANDOFF}
JUST_IN_TIME: Options = {"sense": SenseTrigger.JIT}
AT_HALF_QUEUE: Options = {"sense": SenseTrigger.QUEUE, "queue_threshold": 0.5}
# LeRobot 0.4.4 as it runs (core/policies/lerobot.py): its client's chunk_size_threshold 0.5,
# its server's observations_similar atol 1; its RTC example's action_queue_size_to_get_new_actions.
LEROBOT_CLIENT: Options = {"sense": SenseTrigger.SERVER_QUEUE, "queue_threshold": 0.5,
                           "state_atol": 1.0}
LEROBOT_RTC_LOOP: Options = {"sense": SenseTrigger.QUEUE_COUNT, "queue_count": 30}


def every_half_chunk(p: NavigatorPreset) -> Options:
    """d <= s <= H - d with d usually one unit: sense every half chunk."""
    return {"sense": SenseTrigger.EVERY, "resend_every": max(1, p.horizon // 2)}


# How long the guard is.
EMA_BUDGET: Options = {"guard": GuardRule.BUDGET}
SRTT_BUDGET: Options = {"guard": GuardRule.BUDGET,
                       "budget": BudgetConfig(estimator=Estimator.SRTT, delta_s=0.05)}
# A latency model kept across episodes, its quantile held to 2% late rounds.
ADAPTIVE_BUDGET: Options = {"guard": GuardRule.BUDGET,
                           "budget": BudgetConfig(estimator=Estimator.ADAPTIVE, carry=True)}
WHOLE: Options = {"guard": GuardRule.ALL}
ONE_UNIT: Options = {"guard": GuardRule.COUNT, "guard_units": 1}


def native(p: NavigatorPreset) -> Options:
    """The units the native loop runs per call (all, or its first N)."""
    n = p.native_execute
    return {"guard": GuardRule.ALL if n is None else GuardRule.COUNT, "guard_units": n or 1}


def fixed_k(p: NavigatorPreset) -> Options:
    return {"guard": GuardRule.COUNT, "guard_units": p.fixed_guard}


# How a reply is applied.
HOLD_TAIL: Options = {"apply": ApplyMode.HOLD, "keep_tail": True}
HOLD_NO_TAIL: Options = {"apply": ApplyMode.HOLD, "keep_tail": False, "prefix": PrefixMode.FORCE}
REPLACE_LATEST: Options = {"apply": ApplyMode.REPLACE, "keep_tail": False,
                          "prefix": PrefixMode.NONE}
REPLACE_FROZEN: Options = {"apply": ApplyMode.REPLACE, "keep_tail": False,
                          "prefix": PrefixMode.FROZEN}  # the max of the last 10 latencies
REPLACE_FROZEN_SINCE_RESET: Options = {**REPLACE_FROZEN, "freeze_window": None}
LABELLED_LATEST: Options = {"apply": ApplyMode.LABELLED, "keep_tail": False,
                           "prefix": PrefixMode.NONE}
DROP_DELAY_SINCE_RESET: Options = {"apply": ApplyMode.DROP_DELAY, "keep_tail": False,
                                  "prefix": PrefixMode.DELAY, "freeze_window": None}

# What a miss does. The paper: "a previously validated one-step backup action [that] still
# covers the overrun", where for NaVIDA "each action unit is a native controller chunk": one
# unit of the navigator's grammar, each one (the first too) only while the reply is due.
HALT: Options = {"max_backups": 0}
ONE_UNIT_WHILE_DUE: Options = {"backup": BackupRule.UNIT}  # up to 3 units, while due
# The rule before issue 25: one primitive step of a unit (a NaVIDA chunk split), while due.
ONE_STEP_WHILE_DUE: Options = {"backup": BackupRule.STEP}


def through_tail(p: NavigatorPreset) -> Options:
    """Backups may spend the whole tail, unit by unit, whatever the reply's lateness: the
    units a native loop would run from that plan."""
    return {"backup": BackupRule.UNIT, "backup_while_due": False, "max_backups": p.horizon}


# Extensions.
NONE: Options = {}
REFRESH_HEDGE: Options = {"refresh": True, "hedge": True}
# 0.2 s: the threshold of 0.05-0.5 s that let the most simulated robots share fleet-7b.
# No hedges: a fleet's robots spare their server the requests a hedge would add.
REFRESH_ECONOMY_STREAMED: Options = {"refresh": True, "hedge": False, "economy_queue_s": 0.2,
                                    "economy_itl_ratio": 2.0, "use_streamed": True}


@dataclass(frozen=True, slots=True)
class Variant:
    """A named runtime: one choice per policy slot."""

    name: str
    what: str
    sense: Choice
    guard: Choice
    reply: Choice
    miss: Choice
    extensions: Choice = field(default_factory=dict)

    def options(self, p: NavigatorPreset) -> Options:
        out: Options = {}
        for choice in (self.sense, self.guard, self.reply, self.miss, self.extensions):
            out.update(choice(p) if callable(choice) else choice)
        return out


TABLE: tuple[Variant, ...] = (
    Variant("blocking",
            "native stop-and-go loop (StreamVLN: all 4 units per call; NaVIDA: first 2)",
            AT_EMPTY, native, HOLD_NO_TAIL, HALT),
    Variant("blocking-more-rounds", "blocking, one unit per round (paper ablation)",
            AT_EMPTY, ONE_UNIT, HOLD_NO_TAIL, HALT),
    Variant("livevln", "the paper: guard covers EMA latency + delta, revisable tail, backups of "
                       "one action unit while the reply is due, then HALT",
            AT_HANDOFF, EMA_BUDGET, HOLD_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-no-tail", "LiveVLN committing the whole continuation (paper ablation)",
            AT_HANDOFF, WHOLE, HOLD_NO_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-fixed", "LiveVLN with a fixed guard of k units (StreamVLN k=2, NaVIDA k=1)",
            AT_HANDOFF, fixed_k, HOLD_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-step-backup", "LiveVLN whose backup is one primitive step of the first "
                                   "tail unit (a NaVIDA chunk split; the rule before issue 25)",
            AT_HANDOFF, EMA_BUDGET, HOLD_TAIL, ONE_STEP_WHILE_DUE),
    Variant("livevln-no-backup", "LiveVLN that halts at every miss (no backup)",
            AT_HANDOFF, EMA_BUDGET, HOLD_TAIL, HALT),
    Variant("lerobot-async-adapted",
            "LeRobot async, adapted: send when queue/H <= 0.5 and nothing is in flight, "
            "latest reply replaces the queue",
            AT_HALF_QUEUE, WHOLE, REPLACE_LATEST, HALT),
    Variant("lerobot-async-literal",
            "LeRobot 0.4.4 async as it runs: send at every unit with queue/H <= 0.5, in "
            "flight or not; the server keeps the newest, skips one within 1 (L2) of the last "
            "unless the queue ran dry; a chunk's first unit is for the last unit run",
            LEROBOT_CLIENT, WHOLE, LABELLED_LATEST, HALT),
    Variant("rtc-freeze", "Real-Time Chunking: freeze units covering the max of the last 10 "
                          "latencies, refresh every s units",
            every_half_chunk, WHOLE, REPLACE_FROZEN, HALT),
    Variant("lerobot-rtc-adapted", "LeRobot's shipped RTC, adapted: rtc-freeze with the max "
                                   "of every latency since the episode's start",
            every_half_chunk, WHOLE, REPLACE_FROZEN_SINCE_RESET, HALT),
    Variant("lerobot-rtc-literal",
            "LeRobot 0.4.4's RTC loop as it runs: ask again at once while the queue holds <= "
            "30 units; drop ceil(latency/dt) units of the new chunk whatever ran",
            LEROBOT_RTC_LOOP, WHOLE, DROP_DELAY_SINCE_RESET, HALT),
    Variant("livevln-srtt", "ours: budget = SRTT + k RTTVAR (RFC 6298) instead of EMA + delta",
            AT_HANDOFF, SRTT_BUDGET, HOLD_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-jit", "ours: just-in-time sensing at the last boundary that still leaves "
                           "psi",
            JUST_IN_TIME, EMA_BUDGET, HOLD_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-ours", "ours: SRTT budget and just-in-time sensing together",
            JUST_IN_TIME, SRTT_BUDGET, HOLD_TAIL, ONE_UNIT_WHILE_DUE),
    Variant("livevln-adaptive",
            "ours: a latency model of frames and episode time, kept across episodes, its "
            "quantile held to 2% late rounds; just-in-time sensing, refreshes while a reply "
            "is held, a hedge for a round unanswered at the 85% quantile once the robot is "
            "about to run out, backups through the tail",
            JUST_IN_TIME, ADAPTIVE_BUDGET, HOLD_TAIL, through_tail, REFRESH_HEDGE),
    Variant("livevln-fleet",
            "ours, load-aware: livevln-adaptive until the server reports 0.2 s of queueing "
            "or a decode at half the fastest speed seen, then whole replies and no refreshes "
            "(fewer requests); no hedges; a waiting robot starts on a streamed reply's first "
            "units",
            JUST_IN_TIME, ADAPTIVE_BUDGET, HOLD_TAIL, through_tail, REFRESH_ECONOMY_STREAMED),
)

VARIANTS: dict[str, Callable[[NavigatorPreset], Options]] = {v.name: v.options for v in TABLE}
VARIANT_HELP: dict[str, str] = {v.name: v.what for v in TABLE}
ALIASES: dict[str, str] = {
    # The names the adapted peers had before the literal ones came (issue 27).
    "lerobot-async": "lerobot-async-adapted",
    "lerobot-rtc": "lerobot-rtc-adapted",
}


def canonical(name: str) -> str:
    """The runtime a name means: an old name is accepted for the one it became."""
    return ALIASES.get(name, name)


def make_config(
    name: str,
    preset: NavigatorPreset | str,
    durations: DurationPrior | None = None,
    **overrides: Any,
) -> RuntimeConfig:
    """Build the RuntimeConfig of variant ``name`` for a navigator preset."""
    name = canonical(name)
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ConfigError(f"unknown navigator preset {preset!r}; known: {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    if name not in VARIANTS:
        raise ConfigError(f"unknown runtime {name!r}; known: {', '.join(VARIANTS)}")
    fields = {"name": name, "horizon": preset.horizon, **VARIANTS[name](preset)}
    if durations is not None:
        fields["durations"] = durations
    known = {f.name for f in dataclasses.fields(RuntimeConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise ConfigError(f"unknown runtime option(s): {', '.join(sorted(unknown))}")
    fields.update(overrides)
    return RuntimeConfig(**fields)
