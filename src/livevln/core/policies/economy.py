"""The load-aware economy: what replies report of the server's load, and, once it is loaded,
whole replies and no refreshes, so a shared server gets fewer requests."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from livevln.core.budget import LatencyBudget
from livevln.core.events import ReplyReceived

ECONOMY_REPLIES = 5
"""Replies whose reported queueing, or time between tokens, the load-aware economy goes by
(``economy_queue_s``, ``economy_itl_ratio``)."""
ECONOMY_MIN_REPLIES = 3
"""Replies with a time between tokens before the economy goes by it; the fastest decode seen is
the least median of this many in a row (one fast reply is noise, not the server alone)."""


def _median(values: Sequence[float]) -> float:
    """The upper median (of an even count, the larger middle value)."""
    return sorted(values)[len(values) // 2]


class LoadReports:
    """The server's load as its last replies report it: queueing and time between tokens."""

    def __init__(self) -> None:
        self.queueing: deque[float] = deque(maxlen=ECONOMY_REPLIES)  # servers' queue_s
        self.itls: deque[float] = deque(maxlen=ECONOMY_REPLIES)  # ... and itl_s

    def observe(self, event: ReplyReceived, budget: LatencyBudget) -> None:
        """What a reply says of the server's load (the fastest decode goes to ``budget``)."""
        if event.queue_s is not None:
            self.queueing.append(event.queue_s)
        if event.itl_s is not None and event.itl_s > 0:
            self.itls.append(event.itl_s)
            if len(self.itls) >= ECONOMY_MIN_REPLIES:  # one fast reply is not the floor
                budget.observe_itl(_median(list(self.itls)[-ECONOMY_MIN_REPLIES:]))

    def loaded(self, queue_s: float | None, itl_ratio: float | None,
               itl_floor: float | None) -> bool:
        """The median queueing of the last replies reaches ``queue_s``, or their time between
        tokens ``itl_ratio`` times the fastest seen (``itl_floor``)."""
        if queue_s is not None and self.queueing and _median(self.queueing) >= queue_s:
            return True
        return (itl_ratio is not None and itl_floor is not None
                and len(self.itls) >= ECONOMY_MIN_REPLIES
                and _median(self.itls) >= itl_ratio * itl_floor)


class EconomyPolicy:
    """Never economise."""

    def active(self, load: LoadReports, budget: LatencyBudget) -> bool:
        """Whether to spare the server requests now."""
        return False


class NoEconomy(EconomyPolicy):
    """Ask as the other policies say, whatever the load."""


class Economy(EconomyPolicy):
    """Economise once the server reports ``queue_s`` of queueing or a decode ``itl_ratio``
    times slower than the fastest seen (None: not by that report)."""

    def __init__(self, queue_s: float | None, itl_ratio: float | None) -> None:
        self.queue_s = queue_s
        self.itl_ratio = itl_ratio

    def active(self, load: LoadReports, budget: LatencyBudget) -> bool:
        return load.loaded(self.queue_s, self.itl_ratio, budget.itl_floor)
