"""How long the guard is: the shortest prefix covering the budget psi (the paper; psi from any
estimator, the adaptive quantile included), a fixed count, the whole reply, or RTC's frozen
window."""

from __future__ import annotations

from livevln.core.budget import DurationEstimate, LatencyBudget, shortest_covering_prefix
from livevln.core.config import BudgetConfig, Estimator
from livevln.core.units import ActionUnit

Units = list[ActionUnit] | tuple[ActionUnit, ...]


class GuardPolicy:
    """The whole reply is the guard (``livevln-no-tail``, blocking that runs every unit)."""

    def length(self, units: Units, durations: DurationEstimate, psi: float,
               economy: bool) -> int:
        """Units of ``units`` (at least one) released at handoff, for budget ``psi``;
        ``economy``: a loaded server asks for fewer requests."""
        return len(units)


class WholeGuard(GuardPolicy):
    """Release the whole reply."""


class BudgetGuard(GuardPolicy):
    """The paper: the shortest prefix whose predicted execution covers psi (plus the braking
    time of a base that carries speed across units); the whole reply under the economy."""

    def __init__(self, stop_margin_s: float = 0.0) -> None:
        self.stop_margin_s = stop_margin_s

    def length(self, units: Units, durations: DurationEstimate, psi: float,
               economy: bool) -> int:
        if economy:
            return len(units)
        return shortest_covering_prefix(units, durations, psi + self.stop_margin_s)


class CountGuard(GuardPolicy):
    """A fixed number of units (blocking's N, ``livevln-fixed``'s k)."""

    def __init__(self, units: int) -> None:
        self.units = units

    def length(self, units: Units, durations: DurationEstimate, psi: float,
               economy: bool) -> int:
        return min(self.units, len(units))


class FrozenWindow:
    """RTC's frozen d: the queued units that cover the max latency of the last ``window``
    rounds stay frozen, whatever the guard budget says."""

    def __init__(self, window: int) -> None:
        self.budget = LatencyBudget(
            BudgetConfig(estimator=Estimator.MAX, delta_s=0.0, window=window))

    def observe(self, latency_s: float) -> None:
        self.budget.update(latency_s)

    def psi(self) -> float:
        return self.budget.psi()

    def frozen(self, queued: Units, durations: DurationEstimate,
               running_left: float) -> int:
        """Queued units that run during the next inference, after ``running_left`` seconds
        of the running unit."""
        need = self.psi() - running_left
        return shortest_covering_prefix(queued, durations, need) if need > 0 else 0
