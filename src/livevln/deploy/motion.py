"""How a run drives the base: the motion mode's executor, runtime settings and metrics.

Shared by the robot client (``deploy.client``) and evaluation's runners; here, below eval,
because deploy never imports eval."""

from __future__ import annotations

import dataclasses
from typing import Any

from livevln.adapters.timemodel.profile import Profile, ProfileTiming
from livevln.core.budget import LatencyBudget
from livevln.core.config import RuntimeConfig
from livevln.core.records import EpisodeRecord
from livevln.core.variants import PRESETS, make_config
from livevln.motion.chain import ChainMotion, MotionMode
from livevln.motion.trace import motion_metrics, sample

TRACE_HZ = 20.0
"""Speed traces are sampled at this rate for the motion metrics (a 20 Hz controller's view)."""


def parse_mode(text: str) -> MotionMode:
    from livevln.core.errors import ConfigError

    try:
        return MotionMode(text)
    except ValueError:
        known = ", ".join(m.value for m in MotionMode)
        raise ConfigError(f"unknown motion mode {text!r}; known: {known}") from None


def blended(profile: Profile, blend_turns: bool) -> Profile:
    """``profile`` with blended corners switched on (``--blend-turns``), or as it is."""
    if not blend_turns:
        return profile
    motion = profile.require_motion()
    return dataclasses.replace(profile, motion=dataclasses.replace(motion, blend_turns=True))


def runtime_settings(profile: Profile, mode: MotionMode) -> dict[str, Any]:
    """Overrides of a runtime's config for this mode: a continuous base crosses units at
    cruise speed and must be able to brake inside the guard; it is promised the held guard,
    which a refreshed reply therefore may not replace (refresh off, and with it the hedges,
    which are deep refreshes)."""
    if mode is MotionMode.DISCRETE:
        return {}
    motion = profile.require_motion()
    return {"durations": profile.duration_prior(mode), "stop_margin_s": motion.braking_s,
            "refresh": False, "hedge": False}


def runtime_config(name: str, profile: Profile, mode: MotionMode, **overrides: Any
                   ) -> RuntimeConfig:
    """The named runtime for this profile's navigator, with the mode's settings."""
    settings = {**runtime_settings(profile, mode), **overrides}
    durations = settings.pop("durations", profile.duration_prior())
    return make_config(name, PRESETS[profile.navigator], durations, **settings)


Carried = dict[str, LatencyBudget]
"""The latency budgets a session carries from episode to episode, by runtime name."""


def carried_budget(carried: Carried | None, name: str, config: RuntimeConfig
                   ) -> LatencyBudget | None:
    """The budget runtime ``name`` carries over (made on its first episode), or None for a
    fresh one: without ``carried``, or for a variant that does not carry its budget."""
    if carried is None or not config.budget.carry:
        return None
    return carried.setdefault(name, LatencyBudget(config.budget))


def executor(profile: Profile, timing: ProfileTiming, mode: MotionMode) -> ChainMotion | None:
    """The base's executor: None keeps the profile's constant unit durations (no [motion])."""
    if profile.motion is None:
        profile.duration_prior(mode)  # a continuous run without a motion model is refused
        return None
    return ChainMotion(profile.motion, mode, timing.speed_factor)


def trace_metrics(profile: Profile, chain: ChainMotion | None,
                  record: EpisodeRecord) -> dict[str, float]:
    """``n_stop``, ``mean_speed``, ``peak_accel`` and ``rms_jerk`` of the episode's motion."""
    if chain is None or profile.motion is None or record.t_end is None:
        return {}
    samples = sample(chain.trace, record.t_end, TRACE_HZ)
    return motion_metrics(samples, profile.motion.forward.max_velocity,
                          profile.motion.turn.max_velocity)


def speed_series(chain: ChainMotion | None, t_end: float | None) -> list[list[float]]:
    """[t, v, omega] rows for plots (rounded, at the trace rate)."""
    if chain is None or t_end is None:
        return []
    return [[round(t, 3), round(v, 4), round(w, 4)] for t, v, w in sample(chain.trace, t_end,
                                                                        TRACE_HZ)]
