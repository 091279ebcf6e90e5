"""The Navigator port: one request with an observation and a pending prefix, one reply."""

from __future__ import annotations

from collections.abc import Callable, Sequence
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
    # Seconds from now (wall) until the robot needs the reply: 0 for a robot standing still,
    # None for never (a refresh a held reply stands in for) or not known. A server that
    # serves the most urgent first may go by it.
    need_by_s: float | None = None


@dataclass(frozen=True, slots=True)
class NavReply:
    """The units after the pending prefix; ``readable`` is False when the answer was garbage.
    ``fatal``: asking again is pointless this episode (the server kept sending for the whole
    call's deadline and never finished an answer: a trickle, an endless body, keep-alives only);
    the episode ends in error at once."""

    round: int
    units: tuple[ActionUnit, ...]
    readable: bool = True
    text: str = ""
    timing: dict[str, float] = field(default_factory=dict)
    fatal: bool = False


def supports_prefix(navigator: object) -> bool:
    """Whether a navigator continues after a forced ``pending`` prefix (the default) or must
    run in skip mode (``supports_prefix = False``: it answers from the frame alone)."""
    return bool(getattr(navigator, "supports_prefix", True))


OnUnits = Callable[[tuple[ActionUnit, ...]], None]
"""Called with a reply's first units as a streaming navigator settles them (each call with
more of them than the last)."""


def supports_streaming(navigator: object) -> bool:
    """Whether a navigator streams its reply's first units ahead of it:
    ``infer_streaming(request, on_units) -> NavReply``, ``infer`` that also calls
    ``on_units`` (from the calling thread) with the units settled so far."""
    return callable(getattr(navigator, "infer_streaming", None))


def answers_concurrently(navigator: object) -> bool:
    """Whether a navigator answers two requests at once, from two threads, neither waiting
    for the other (``concurrent = True``: stateless, one connection per request). A runtime
    hedges a late round only on such a navigator: a hedge that waits behind the request it
    hedges only adds load."""
    return bool(getattr(navigator, "concurrent", False))


@runtime_checkable
class Navigator(Protocol):
    """A continuation generator D(o, pending; tail)."""

    def reset(self) -> None:
        """Forget the previous episode."""
        ...

    def infer(self, request: NavRequest) -> NavReply:
        """Answer one request; must not raise on bad model output (set readable=False)."""
        ...


@runtime_checkable
class BatchInfer(Protocol):
    """One forward pass over the requests of several navigators that share it (the sessions
    of one model on a server): ``items`` pairs each request with its navigator (whose state,
    a frame history, the pass reads and updates); the answer holds one reply per item, in
    order, or in an item's place the exception that item alone raised."""

    def infer_batch(self, items: Sequence[tuple[Navigator, NavRequest]]
                    ) -> list[NavReply | Exception]:
        ...


def batch_entry(navigator: object) -> BatchInfer | None:
    """The batch entry point a navigator shares with others (its ``batcher`` attribute), or
    None: a navigator without one is answered one request at a time."""
    entry = getattr(navigator, "batcher", None)
    return entry if isinstance(entry, BatchInfer) else None
