"""The named runtime variants of the paper and its peers, each one RuntimeConfig of the core."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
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


def _blocking(p: NavigatorPreset) -> dict[str, Any]:
    n = p.native_execute
    return {
        "sense": SenseTrigger.EMPTY,
        "guard": GuardRule.ALL if n is None else GuardRule.COUNT,
        "guard_units": n or 1,
        "keep_tail": False,
        "prefix": PrefixMode.FORCE,
        "max_backups": 0,
    }


def _blocking_more_rounds(p: NavigatorPreset) -> dict[str, Any]:
    return {**_blocking(p), "guard": GuardRule.COUNT, "guard_units": 1}


def _livevln(p: NavigatorPreset) -> dict[str, Any]:
    return {"sense": SenseTrigger.HANDOFF, "guard": GuardRule.BUDGET, "keep_tail": True}


def _livevln_no_tail(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln(p), "guard": GuardRule.ALL, "keep_tail": False}


def _livevln_fixed(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln(p), "guard": GuardRule.COUNT, "guard_units": p.fixed_guard}


def _livevln_unit_backup(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln(p), "backup": BackupRule.UNIT, "max_backups": 1}


def _livevln_srtt(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln(p), "budget": BudgetConfig(estimator=Estimator.SRTT, delta_s=0.05)}


def _livevln_jit(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln(p), "sense": SenseTrigger.JIT}


def _livevln_ours(p: NavigatorPreset) -> dict[str, Any]:
    return {**_livevln_srtt(p), "sense": SenseTrigger.JIT}


def _livevln_adaptive(p: NavigatorPreset) -> dict[str, Any]:
    # Backups may spend the whole tail: the units a native loop would run from that plan.
    return {**_livevln(p), "sense": SenseTrigger.JIT,
            "budget": BudgetConfig(estimator=Estimator.ADAPTIVE, carry=True),
            "backup_while_due": False, "max_backups": p.horizon * p.max_merge, "refresh": True,
            "hedge": True}


def _livevln_fleet(p: NavigatorPreset) -> dict[str, Any]:
    # 0.2 s: the threshold of 0.05-0.5 s that let the most simulated robots share fleet-7b.
    # No hedges: a fleet's robots spare their server the requests a hedge would add.
    return {**_livevln_adaptive(p), "economy_queue_s": 0.2, "economy_itl_ratio": 2.0,
            "use_streamed": True, "hedge": False}


def _lerobot_async(p: NavigatorPreset) -> dict[str, Any]:
    return {
        "sense": SenseTrigger.QUEUE,
        "apply": ApplyMode.REPLACE,
        "guard": GuardRule.ALL,
        "keep_tail": False,
        "prefix": PrefixMode.NONE,
        "max_backups": 0,
        "queue_threshold": 0.5,
    }


def _rtc_freeze(p: NavigatorPreset) -> dict[str, Any]:
    return {
        "sense": SenseTrigger.EVERY,
        "apply": ApplyMode.REPLACE,
        "guard": GuardRule.ALL,
        "keep_tail": False,
        "prefix": PrefixMode.FROZEN,
        "max_backups": 0,
        # d <= s <= H - d with d usually one unit: refresh every half chunk.
        "resend_every": max(1, p.horizon // 2),
    }


def _lerobot_rtc(p: NavigatorPreset) -> dict[str, Any]:
    # LeRobot's shipped RTC: the delay is the running max of latency since the reset.
    return {**_rtc_freeze(p), "freeze_window": None}


VARIANTS: dict[str, Callable[[NavigatorPreset], dict[str, Any]]] = {
    "blocking": _blocking,
    "blocking-more-rounds": _blocking_more_rounds,
    "livevln": _livevln,
    "livevln-no-tail": _livevln_no_tail,
    "livevln-fixed": _livevln_fixed,
    "livevln-unit-backup": _livevln_unit_backup,
    "lerobot-async": _lerobot_async,
    "rtc-freeze": _rtc_freeze,
    "lerobot-rtc": _lerobot_rtc,
    "livevln-srtt": _livevln_srtt,
    "livevln-jit": _livevln_jit,
    "livevln-ours": _livevln_ours,
    "livevln-adaptive": _livevln_adaptive,
    "livevln-fleet": _livevln_fleet,
}

VARIANT_HELP: dict[str, str] = {
    "blocking": "native stop-and-go loop (StreamVLN: all 4 units per call; NaVIDA: first 2)",
    "blocking-more-rounds": "blocking, one unit per round (paper ablation)",
    "livevln": "the paper: guard covers EMA latency + delta, revisable tail, one-step "
               "backups while the reply is due, then HALT",
    "livevln-no-tail": "LiveVLN committing the whole continuation (paper ablation)",
    "livevln-fixed": "LiveVLN with a fixed guard of k units (StreamVLN k=2, NaVIDA k=1)",
    "livevln-unit-backup": "LiveVLN whose backup is the whole first tail unit, unchecked "
                           "(before the paper's one-step rule)",
    "lerobot-async": "LeRobot async: send when queue/H <= 0.5, latest reply replaces the queue",
    "rtc-freeze": "Real-Time Chunking: freeze units covering the max of the last 10 latencies, "
                  "refresh every s units",
    "lerobot-rtc": "LeRobot's shipped RTC: rtc-freeze with the max of every latency since the "
                   "episode's start",
    "livevln-srtt": "ours: budget = SRTT + k RTTVAR (RFC 6298) instead of EMA + delta",
    "livevln-jit": "ours: just-in-time sensing at the last boundary that still leaves psi",
    "livevln-ours": "ours: SRTT budget and just-in-time sensing together",
    "livevln-adaptive": "ours: a latency model of frames and episode time, kept across episodes, "
                        "its quantile held to 2% late rounds; just-in-time sensing, refreshes "
                        "while a reply is held, a hedge for a round unanswered at the 85% "
                        "quantile once the robot is about to run out, backups through the tail",
    "livevln-fleet": "ours, load-aware: livevln-adaptive until the server reports 0.2 s of "
                     "queueing or a decode at half the fastest speed seen, then whole replies "
                     "and no refreshes (fewer requests); no hedges; a waiting robot starts on "
                     "a streamed reply's first units",
}


def make_config(
    name: str,
    preset: NavigatorPreset | str,
    durations: DurationPrior | None = None,
    **overrides: Any,
) -> RuntimeConfig:
    """Build the RuntimeConfig of variant ``name`` for a navigator preset."""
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
