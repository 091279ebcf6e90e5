"""The Navigator port: one request with an observation and a pending prefix, one reply."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from livevln.core.units import ActionUnit


@dataclass(frozen=True, slots=True)
class Observation:
    """What the robot sensed for ``round``: its frame (image, pose, ...) and when."""

    round: int
    t: float
    frame: Any
    steps_since_last: int = 0  # primitive steps run since the previous observation


@dataclass(frozen=True, slots=True)
class NavRequest:
    """Ask for the continuation after ``pending`` (its first unit ``progress`` done)."""

    round: int
    observation: Observation
    pending: tuple[ActionUnit, ...] = ()
    progress: float = 0.0
    instruction: str = ""


@dataclass(frozen=True, slots=True)
class NavReply:
    """The units after the pending prefix; ``readable`` is False when the answer was garbage."""

    round: int
    units: tuple[ActionUnit, ...]
    readable: bool = True
    text: str = ""
    timing: dict[str, float] = field(default_factory=dict)


def supports_prefix(navigator: object) -> bool:
    """Whether a navigator continues after a forced ``pending`` prefix (the default) or must
    run in skip mode (``supports_prefix = False``: it answers from the frame alone)."""
    return bool(getattr(navigator, "supports_prefix", True))


@runtime_checkable
class Navigator(Protocol):
    """A continuation generator D(o, pending; tail)."""

    def reset(self) -> None:
        """Forget the previous episode."""
        ...

    def infer(self, request: NavRequest) -> NavReply:
        """Answer one request; must not raise on bad model output (set readable=False)."""
        ...
