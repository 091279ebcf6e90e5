"""Online estimates: the sense-and-inference budget psi and the per-unit durations tau(a)."""

from __future__ import annotations

import math
from collections import deque

from livevln.core.config import BudgetConfig, DurationPrior, Estimator
from livevln.core.latency_model import LatencyModel, Sample
from livevln.core.units import ActionUnit, Kind


class LatencyBudget:
    """Turns measured sense-and-inference latencies l_SI into the next guard budget psi.

    ADAPTIVE delegates to :class:`~livevln.core.latency_model.LatencyModel`, which also uses
    the request's frames and episode time (``update``'s and ``psi``'s other arguments; the
    other estimators ignore them) and is told whether each covered round came late.
    """

    def __init__(self, config: BudgetConfig) -> None:
        self.config = config
        self._ema: float | None = None
        self._srtt: float | None = None
        self._rttvar = 0.0
        self._recent: deque[float] = deque(maxlen=config.window)
        self.model = LatencyModel(config) if config.estimator is Estimator.ADAPTIVE else None
        self.itl_floor: float | None = None  # the fastest decode (time per token) seen

    @property
    def n_samples(self) -> int:
        return len(self._recent)

    @property
    def confident(self) -> bool:
        """Whether the budget may be cut fine (ADAPTIVE: enough samples); always for the
        other estimators."""
        return self.model is None or self.model.confident

    def new_episode(self) -> None:
        """A budget carried into a new episode (``BudgetConfig.carry``)."""
        if self.model is not None:
            self.model.new_episode()

    def observe_itl(self, itl_s: float) -> None:
        """A server's report of replies' mean time between decoded tokens (the runtime gives
        a median of a few in a row); the floor is the least seen."""
        if math.isfinite(itl_s) and itl_s > 0:
            self.itl_floor = itl_s if self.itl_floor is None else min(self.itl_floor, itl_s)

    def update(self, latency_s: float, frames: int = 1, t: float = 0.0) -> Sample | None:
        """One measured latency, of a request of ``frames`` frames sensed at episode time
        ``t``; ADAPTIVE: the model's sample of it (to :meth:`amend`)."""
        if not math.isfinite(latency_s) or latency_s < 0:
            return None
        cfg = self.config
        self._recent.append(latency_s)
        sample = None if self.model is None else self.model.add(latency_s, frames, t)
        self._ema = latency_s if self._ema is None else (
            (1.0 - cfg.alpha) * self._ema + cfg.alpha * latency_s
        )
        if self._srtt is None:
            self._srtt, self._rttvar = latency_s, latency_s / 2.0
        else:
            self._rttvar = (1 - cfg.rttvar_gain) * self._rttvar + cfg.rttvar_gain * abs(
                self._srtt - latency_s
            )
            self._srtt = (1 - cfg.srtt_gain) * self._srtt + cfg.srtt_gain * latency_s
        return sample

    def amend(self, sample: Sample, shift_s: float) -> None:
        """ADAPTIVE: score ``sample`` ``shift_s`` seconds longer (its guard ended that much
        before its predicted end)."""
        if self.model is not None:
            self.model.amend(sample, shift_s)

    def _at_level(self, frames: int, t: float, level: float) -> float | None:
        """The confident model's latency quantile at ``level`` (ADAPTIVE), else None."""
        if self.model is not None and self.model.confident:
            return self.model.budget(frames, t, level)
        return None

    def deep_budget(self, frames: int, t: float) -> float:
        """The latency a deep refresh must expect to land before the running unit ends: the
        model's quantile at ``deep_level`` (ADAPTIVE), else the estimate."""
        at = self._at_level(frames, t, self.config.deep_level)
        return self.estimate(frames, t) if at is None else at

    def refresh_budget(self, frames: int, t: float) -> float:
        """The latency a refresh must expect to land before the handoff: the model's quantile
        at ``refresh_level`` (ADAPTIVE), else the estimate."""
        at = self._at_level(frames, t, self.config.refresh_level)
        return self.estimate(frames, t) if at is None else at

    def hedge_budget(self, frames: int, t: float) -> float:
        """How long a round waits for its reply before it is hedged: the model's quantile at
        ``hedge_level`` (ADAPTIVE), else psi."""
        at = self._at_level(frames, t, self.config.hedge_level)
        return self.psi(frames, t) if at is None else at

    def feedback(self, late: bool) -> None:
        """ADAPTIVE: whether a covered round's reply came after its guard's end."""
        if self.model is not None:
            self.model.feedback(late)

    def estimate(self, frames: int = 1, t: float = 0.0) -> float:
        """The latency estimate without the margin (ADAPTIVE: the model's budget for a
        request of ``frames`` frames sensed at episode time ``t``)."""
        cfg = self.config
        if not self._recent:
            return cfg.initial_latency_s
        if self.model is not None:
            return self.model.budget(frames, t)
        if cfg.estimator is Estimator.EMA:
            assert self._ema is not None
            return self._ema
        if cfg.estimator is Estimator.SRTT:
            assert self._srtt is not None
            return self._srtt + cfg.spread_k * self._rttvar
        if cfg.estimator is Estimator.MAX:
            return max(self._recent)
        ordered = sorted(self._recent)
        index = min(len(ordered) - 1, math.ceil(cfg.quantile * len(ordered)) - 1)
        return ordered[max(0, index)]

    def psi(self, frames: int = 1, t: float = 0.0) -> float:
        """The budget the next guard must cover: estimate + delta (ADAPTIVE: the model's
        budget alone once it is confident)."""
        if self.model is not None and self.model.confident:
            return self.estimate(frames, t)
        return self.estimate(frames, t) + self.config.delta_s

    def latest_expected(self) -> float:
        """The longest latency still plausible: the larger of the estimate and the largest
        recent sample, plus delta. A reply later than this is no longer expected soon."""
        return max([self.estimate(), *self._recent]) + self.config.delta_s


class DurationEstimate:
    """tau(a): predicted execution time per unit, refined online per (kind, steps)."""

    def __init__(self, prior: DurationPrior) -> None:
        self.prior = prior
        self._learned: dict[tuple[Kind, int], float] = {}

    def prior_tau(self, unit: ActionUnit) -> float:
        if unit.is_stop:
            return 0.0
        p = self.prior
        if unit.kind is Kind.FORWARD:
            return p.forward_overhead_s + p.forward_per_step_s * unit.steps
        return p.turn_overhead_s + p.turn_per_step_s * unit.steps

    def tau(self, unit: ActionUnit) -> float:
        return self._learned.get((unit.kind, unit.steps), self.prior_tau(unit))

    def total(self, units: list[ActionUnit] | tuple[ActionUnit, ...]) -> float:
        return sum(self.tau(u) for u in units)

    def observe(self, unit: ActionUnit, measured_s: float) -> None:
        if unit.is_stop or not math.isfinite(measured_s) or measured_s < 0:
            return
        key = (unit.kind, unit.steps)
        old = self.tau(unit)
        self._learned[key] = (1 - self.prior.alpha) * old + self.prior.alpha * measured_s


def shortest_covering_prefix(
    units: list[ActionUnit] | tuple[ActionUnit, ...], durations: DurationEstimate, psi: float
) -> int:
    """k* = min {k >= 1 : T(k) >= psi}, or all units when no prefix covers psi (paper eq. 6).

    A STOP inside the prefix ends it: nothing after STOP runs.
    """
    total = 0.0
    for k, unit in enumerate(units, start=1):
        total += durations.tau(unit)
        if total >= psi or unit.is_stop:
            return k
    return len(units)
