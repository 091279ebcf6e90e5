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

import functools
import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

from livevln.core.config import BudgetConfig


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
    slope: bool  # whether the line has a slope on frames
    most_frames: int  # the most frames among the samples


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
        """Samples the fit uses (one residual each; the fit is kept until a sample changes)."""
        return len(self._fitted().residuals) if self._samples else 0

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
        if not fit.slope and frames > fit.most_frames:
            # No slope to go by yet: as if all of the latency grew with the frames.
            estimate *= frames / fit.most_frames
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
    return _Fit((a, b, c), tuple(residuals), "b" in names, int(max(frames)))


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


@functools.lru_cache(maxsize=4096)
def student_t(level: float, dof: int) -> float:
    """Student's t quantile at ``level`` (in (0.5, 1)) for ``dof`` degrees of freedom: Newton's
    method on P(T > t) = I_x(dof/2, 1/2) / 2, x = dof / (dof + t^2) (the regularized
    incomplete beta function, below), from the Cornish-Fisher expansion around the normal
    quantile, kept inside a bracket that halves when a step leaves it."""
    tail = 1.0 - level
    z = NormalDist().inv_cdf(level)
    t = max(1e-6, z + (z**3 + z) / (4 * dof))
    lo, hi = 0.0, math.inf
    log_norm = (math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2)
                - 0.5 * math.log(dof * math.pi))
    for _ in range(60):
        excess = _t_tail(t, dof) - tail
        if excess > 0:
            lo = t
        else:
            hi = t
        pdf = math.exp(log_norm - (dof + 1) / 2 * math.log1p(t * t / dof))
        step = t + excess / pdf
        if not lo < step < hi:
            step = 0.5 * (lo + hi) if math.isfinite(hi) else 2.0 * t
        if abs(step - t) < 1e-10 * max(1.0, t):
            return step
        t = step
    return t


def _t_tail(t: float, dof: int) -> float:
    """P(T > t) for t >= 0."""
    return 0.5 * _betainc(dof / 2.0, 0.5, dof / (dof + t * t))


def _betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), by its continued fraction
    (modified Lentz), on the side of x where it converges fast."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                     + a * math.log(x) + b * math.log1p(-x))
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - front * _beta_fraction(b, a, 1.0 - x) / b
    return front * _beta_fraction(a, b, x) / a


def _beta_fraction(a: float, b: float, x: float) -> float:
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    out = d
    for m in range(1, 300):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            out *= c * d
        if abs(c * d - 1.0) < 1e-12:
            break
    return out
