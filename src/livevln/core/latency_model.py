"""The ADAPTIVE budget (ours): latency from the request's known drivers, at a controlled miss rate.

A latency is modelled as ``a + b * frames + c * t`` plus a residual: ``frames`` the frames the
request carries (a streaming navigator prefills the frames since its last call), ``t`` the
episode time it was sensed at (a server that slows as its context grows). The line is fitted
by weighted least squares, a sample weighing ``forget`` times less per newer one; a driver
that has not varied among the samples is left out. The budget for a request is the line at
its frames and time plus the residuals' upper quantile at level ``1 - alpha``, where
``alpha`` follows the rounds' outcomes by adaptive conformal inference (Gibbs and Candes,
2021): ``alpha += aci_gain * (target_miss - late)``, which drives the long-run share of late
replies to ``target_miss``.

The model may outlive an episode (``BudgetConfig.carry``): a robot keeps its server, and one
episode has too few rounds to learn a 2% quantile. Each episode's first request (the
bootstrap, which no guard hides, often slowed by a cold server) is left out of the model as
soon as any other sample is there.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

from livevln.core.config import BudgetConfig

_Z = NormalDist()


@dataclass(slots=True)
class Sample:
    latency: float
    frames: int
    t: float  # episode time the request was sensed at
    first: bool  # the episode's first request


@dataclass(frozen=True, slots=True)
class _Fit:
    coef: tuple[float, float, float]  # a, b (per frame), c (per second of episode time)
    residuals: tuple[float, ...]  # sorted
    frames_seen: tuple[int, int]  # the fewest and the most frames among the samples


class LatencyModel:
    """Samples, the fitted line and the quantile level of one session's requests."""

    def __init__(self, config: BudgetConfig) -> None:
        self.config = config
        self._samples: deque[Sample] = deque(maxlen=config.window)
        self._alpha = config.target_miss
        self._next_first = True
        self._fit: _Fit | None = None

    @property
    def miss_level(self) -> float:
        """alpha: the share of late replies the budget is sized for now."""
        return self._alpha

    @property
    def n_model(self) -> int:
        """Samples the fit uses."""
        return len(self._usable())

    @property
    def confident(self) -> bool:
        """Enough samples to cut the budget fine (``min_samples``)."""
        return self.n_model >= self.config.min_samples

    def new_episode(self) -> None:
        self._next_first = True

    def add(self, latency_s: float, frames: int, t: float) -> Sample:
        sample = Sample(latency_s, max(1, frames), max(0.0, t), self._next_first)
        self._samples.append(sample)
        self._next_first = False
        self._fit = None
        return sample

    def amend(self, sample: Sample, shift_s: float) -> None:
        """Score ``sample`` ``shift_s`` seconds longer: its guard ended that much before its
        predicted end, which the latency must also have covered."""
        sample.latency = max(0.0, sample.latency + shift_s)
        self._fit = None

    def feedback(self, late: bool) -> None:
        """Whether the reply of a round a guard was sized for came after the guard's end."""
        cfg = self.config
        self._alpha += cfg.aci_gain * (cfg.target_miss - (1.0 if late else 0.0))
        self._alpha = min(0.5, max(-0.5, self._alpha))

    def budget(self, frames: int, t: float, level: float | None = None) -> float:
        """The latency to budget for a request of ``frames`` frames sensed at episode time
        ``t``: the line plus the residuals' quantile (at ``level``, by default 1 - alpha) once
        confident, else the line plus its largest residual (scaled up with the frames while no
        slope is known)."""
        fit = self._fitted()
        a, b, c = fit.coef
        if self.confident:
            margin = upper_quantile(fit.residuals, 1.0 - self._alpha if level is None else level)
        else:
            margin = fit.residuals[-1]
        estimate = a + b * frames + c * t + margin
        fewest, most = fit.frames_seen
        if fewest == most and frames > most:
            # No slope to go by yet: as if all of the latency grew with the frames.
            estimate *= frames / most
        return max(0.0, estimate)

    def largest(self) -> float:
        return max(s.latency for s in self._usable())

    def _usable(self) -> list[Sample]:
        rest = [s for s in self._samples if not s.first]
        return rest or list(self._samples)

    def _fitted(self) -> _Fit:
        if self._fit is None:
            self._fit = _fit_line(self._usable(), self.config.forget)
        return self._fit


def _fit_line(samples: list[Sample], forget: float) -> _Fit:
    """Weighted least squares of latency on [1, frames, t]; frames (slope kept >= 0) and t
    only where they vary among the samples."""
    n = len(samples)
    weights = [forget ** (n - 1 - i) for i in range(n)]
    frames = [float(s.frames) for s in samples]
    times = [s.t for s in samples]
    y = [s.latency for s in samples]
    columns: list[list[float]] = [[1.0] * n]
    names = ["a"]
    if _spread(frames, weights) > 0.25:
        columns.append(frames)
        names.append("b")
    if _spread(times, weights) > 1.0:
        columns.append(times)
        names.append("c")
    coef = _solve(columns, y, weights)
    if "b" in names and coef[names.index("b")] < 0:
        i = names.index("b")
        del columns[i], names[i]
        coef = _solve(columns, y, weights)
    full = dict(zip(names, coef, strict=True))
    a, b, c = full.get("a", 0.0), full.get("b", 0.0), full.get("c", 0.0)
    residuals = sorted(s.latency - (a + b * s.frames + c * s.t) for s in samples)
    return _Fit((a, b, c), tuple(residuals), (int(min(frames)), int(max(frames))))


def _spread(values: list[float], weights: list[float]) -> float:
    total = sum(weights)
    mean = sum(w * v for w, v in zip(weights, values, strict=True)) / total
    return sum(w * (v - mean) ** 2 for w, v in zip(weights, values, strict=True)) / total


def _solve(columns: list[list[float]], y: list[float], weights: list[float]) -> list[float]:
    """The weighted normal equations X'WX beta = X'Wy, by Gaussian elimination with partial
    pivoting (at most 3 unknowns); a singular system keeps the intercept alone."""
    k = len(columns)
    m = [[sum(w * ci * cj for w, ci, cj in zip(weights, columns[i], columns[j], strict=True))
          for j in range(k)] + [sum(w * ci * yi for w, ci, yi in
                                    zip(weights, columns[i], y, strict=True))]
         for i in range(k)]
    for col in range(k):
        pivot = max(range(col, k), key=lambda r: abs(m[r][col]))
        if abs(m[pivot][col]) < 1e-12:
            total = sum(weights)
            mean = sum(w * v for w, v in zip(weights, y, strict=True)) / total
            return [mean] + [0.0] * (k - 1)
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(k):
            if r != col:
                factor = m[r][col] / m[col][col]
                m[r] = [x - factor * p for x, p in zip(m[r], m[col], strict=True)]
    return [m[i][k] / m[i][i] for i in range(k)]


def upper_quantile(ordered: tuple[float, ...] | list[float], level: float) -> float:
    """An upper quantile at ``level`` of the sorted residuals that holds with few of them: the
    larger of the split-conformal one (the ceil((n+1) level)-th smallest, or the largest when
    that rank is past n) and a normal prediction bound (mean + t s sqrt(1 + 1/n), Student's t
    with n - 2 degrees of freedom). A level of 1 or more reads as 1 - 1e-4."""
    n = len(ordered)
    level = min(level, 1.0 - 1e-4)
    rank = math.ceil((n + 1) * level)
    empirical = ordered[min(n, max(1, rank)) - 1]
    if n < 4:
        return empirical
    mean = sum(ordered) / n
    s = math.sqrt(sum((x - mean) ** 2 for x in ordered) / (n - 2))
    return max(empirical, mean + student_t(level, n - 2) * s * math.sqrt(1.0 + 1.0 / n))


def student_t(level: float, dof: int) -> float:
    """Student's t quantile by the Cornish-Fisher expansion around the normal one (within 4%
    for dof >= 2, 1% for dof >= 3)."""
    z = _Z.inv_cdf(level)
    return (z + (z**3 + z) / (4 * dof) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * dof**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * dof**3))
