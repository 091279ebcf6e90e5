"""Runs timing-only episodes of each runtime variant under a profile, in virtual time."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.timemodel.profile import Profile
from livevln.core.metrics import continuity_metrics
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import Runtime
from livevln.core.units import ActionUnit
from livevln.core.variants import PRESETS
from livevln.deploy.motion import (
    Carried,
    carried_budget,
    executor,
    runtime_config,
    trace_metrics,
)
from livevln.drivers.virtual import ReplyRoute, VirtualDriver
from livevln.eval.floor import resolve
from livevln.eval.routes import RouteEpisode, generate_route
from livevln.motion.chain import ChainMotion, MotionMode


@dataclass(slots=True)
class EpisodeResult:
    """One episode of one runtime: its metrics, its record and what the robot executed."""

    runtime: str
    episode: int
    metrics: dict[str, float]
    record: EpisodeRecord
    executed: list[ActionUnit] = field(default_factory=list)
    intended: tuple[ActionUnit, ...] = ()

    def to_dict(self, with_rounds: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "episode": self.episode,
            "outcome": self.record.outcome.value if self.record.outcome else None,
            "metrics": self.metrics,
        }
        if with_rounds:
            out["rounds"] = [r.to_dict() for r in self.record.rounds]
        return out


def episodes_for(profile: Profile, n: int, seed: int, lengths: str = "short") -> list[RouteEpisode]:
    preset = PRESETS[profile.navigator]
    return [generate_route(seed, i, preset, lengths) for i in range(n)]


def episode_driver(
    runtime_name: str,
    profile: Profile,
    episode: RouteEpisode,
    seed: int,
    motion: MotionMode = MotionMode.DISCRETE,
    carried: Carried | None = None,
    route: ReplyRoute | None = None,
    **overrides: Any,
) -> tuple[VirtualDriver, RouteRobot, ChainMotion | None]:
    """The driver of one timing-only episode (not started), its robot and its motion chain;
    ``route``: replies come from a shared server (a fleet) instead of the profile's timing;
    ``floor`` runs the floor (``floor.py``)."""
    name, profile = resolve(runtime_name, profile)
    preset = PRESETS[profile.navigator]
    config = runtime_config(name, profile, motion, **overrides)
    runtime = Runtime(config, budget=carried_budget(carried, runtime_name, config))
    robot = RouteRobot()
    timing = profile.for_episode(seed, episode.index)
    chain = executor(profile, timing, motion)
    driver = VirtualDriver(runtime, RouteNavigator(episode.units, preset.horizon), robot,
                           timing, motion=chain, route=route)
    return driver, robot, chain


def run_episode(
    runtime_name: str,
    profile: Profile,
    episode: RouteEpisode,
    seed: int,
    motion: MotionMode = MotionMode.DISCRETE,
    carried: Carried | None = None,
    **overrides: Any,
) -> EpisodeResult:
    """``carried``: the session's budgets by runtime, for the runtimes that keep theirs from
    episode to episode (run a runtime's episodes in order to reproduce a run)."""
    driver, robot, chain = episode_driver(runtime_name, profile, episode, seed, motion, carried,
                                          **overrides)
    record = driver.run()
    return EpisodeResult(
        runtime=runtime_name,
        episode=episode.index,
        metrics={**continuity_metrics(record), **trace_metrics(profile, chain, record)},
        record=record,
        executed=list(robot.executed),
        intended=episode.primitives,
    )
