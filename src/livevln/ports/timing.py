"""The timing ports: how long sensing, inference and each unit take in simulated time, and a
server shared by a fleet."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from livevln.core.config import DurationPrior
from livevln.core.units import ActionUnit


@runtime_checkable
class TimingModel(Protocol):
    """One episode's source of durations; seeded, so an episode replays exactly."""

    def sense_s(self) -> float:
        """Capture and encode one observation on the robot."""
        ...

    def inference_s(self, *, frames: int, units: int, t: float, steps: int = 0) -> float:
        """Network round trip plus model time for a request of ``frames`` frames (new since
        the previous request) that generates ``units`` units, sent ``t`` seconds into the
        episode, after ``steps`` primitive steps of it."""
        ...

    def unit_s(self, unit: ActionUnit) -> float:
        """Execution time of one unit."""
        ...

    def duration_prior(self) -> DurationPrior:
        """The nominal durations a runtime would be configured with."""
        ...


@runtime_checkable
class NetworkTiming(TimingModel, Protocol):
    """A TimingModel that also draws the network round trip alone (a fleet's server adds its
    queue and pass to it)."""

    def network_s(self) -> float: ...


@dataclass(slots=True)
class ServerJob:
    """One request at a shared server: who sent it (``key``, opaque to the server), what it
    carries, and, once served, when its pass ran and with how many requests."""

    key: Any
    frames: int  # new since the sender's previous request
    images: int  # in the request's prompt
    units: int
    t_arrive: float
    deadline: float = math.inf  # when the sender needs the reply (a server may go by it)
    t_start: float | None = None  # its pass or first step
    t_end: float | None = None
    batch: int = 0  # requests in its pass (the most running beside it, stepped)
    queue_s: float = 0.0  # what the server reports: the time the others cost it
    itl_s: float | None = None  # ... and its decode's mean inter-token time (stepped)
    streamed: int = 0  # units whose tokens it has decoded so far (a server that streams)


@runtime_checkable
class SharedServer(Protocol):
    """A server the requests of several robots queue at, stepped by the owner of the clock:
    ``arrive`` a job at its arrival time, call ``advance`` at ``next_time()``."""

    def images(self, frames: int, steps: int) -> int:
        """The images in the prompt of a request of ``frames`` new frames after ``steps``."""
        ...

    def arrive(self, job: ServerJob) -> None: ...

    def next_time(self) -> float | None: ...

    def advance(self, t: float) -> list[ServerJob]:
        """Handle what happens at ``t``; the jobs whose pass ended at ``t``."""
        ...

    def take_streamed(self) -> list[ServerJob]:
        """The unfinished jobs that have decoded more units (``streamed``) since the last
        call: a server that streams tokens sends those units ahead of the reply."""
        ...

    def busy_s(self, t: float) -> float:
        """Seconds the server computed within [0, t]."""
        ...
