"""The TimingModel port: how long sensing, inference and each unit take in simulated time."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from livevln.core.config import DurationPrior
from livevln.core.units import ActionUnit


@runtime_checkable
class TimingModel(Protocol):
    """One episode's source of durations; seeded, so an episode replays exactly."""

    def sense_s(self) -> float:
        """Capture and encode one observation on the robot."""
        ...

    def inference_s(self, *, frames: int, units: int, t: float) -> float:
        """Network round trip plus model time for a request of ``frames`` frames that
        generates ``units`` units, sent ``t`` seconds into the episode."""
        ...

    def unit_s(self, unit: ActionUnit) -> float:
        """Execution time of one unit."""
        ...

    def duration_prior(self) -> DurationPrior:
        """The nominal durations a runtime would be configured with."""
        ...
