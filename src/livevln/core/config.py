"""Runtime configuration: every runtime variant is one RuntimeConfig of the same core."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from livevln.core.errors import ConfigError
from livevln.core.validation import require_finite


class SenseTrigger(enum.Enum):
    """When the inference side captures the next observation."""

    EMPTY = "empty"  # blocking: only once the released queue is used up
    HANDOFF = "handoff"  # LiveVLN: at every handoff, while the new guard runs
    JIT = "jit"  # ours: at handoff + max(0, T_guard - psi), the freshest frame that still fits
    QUEUE = "queue"  # LeRobot async: when remaining / H <= threshold and nothing is in flight
    EVERY = "every"  # RTC: every s executed units
    # LeRobot 0.4.4's async client as it runs: at every unit while remaining / H <= threshold,
    # in flight or not; its server keeps the newest observation (core/policies/lerobot.py)
    SERVER_QUEUE = "server-queue"
    QUEUE_COUNT = "queue-count"  # LeRobot's RTC loop: back to back while queue <= queue_count


class ApplyMode(enum.Enum):
    """When a reply takes effect."""

    HOLD = "hold"  # held until the released guard is exhausted, then handed off at the boundary
    REPLACE = "replace"  # replaces the queue behind the frozen/running units as soon as it arrives
    # LeRobot async as it runs: unit i is for the observation's last executed unit + i; those
    # at or before the last unit issued are dropped, the rest replaces the whole queue
    LABELLED = "labelled"
    # LeRobot's RTC loop: drop the first ceil(latency / dt) units of the chunk, whatever ran;
    # the rest replaces the whole queue
    DROP_DELAY = "drop-delay"


class GuardRule(enum.Enum):
    """How much of a reply is released to the controller at handoff."""

    BUDGET = "budget"  # shortest prefix whose predicted execution covers psi (the paper)
    COUNT = "count"  # a fixed number of units (blocking's N, livevln-fixed's k)
    ALL = "all"  # the whole continuation


class BackupRule(enum.Enum):
    """What the controller executes after a miss, before it halts."""

    UNIT = "unit"  # the paper: the tail's first action unit, whole (a NaVIDA chunk, a StreamVLN
    #                action), more only while a reply is due
    STEP = "step"  # one primitive step of the tail's first unit (the rule before issue 25)


class PrefixMode(enum.Enum):
    """What the request tells the navigator about units that will still run."""

    FORCE = "force"  # pending = committed units not finished at sensing (LiveVLN)
    NONE = "none"  # pending = []: the reply starts at the observed pose and is aligned by skipping
    FROZEN = "frozen"  # pending = the units that cover the max recent latency (RTC's frozen d)
    DELAY = "delay"  # pending = ceil(max latency / dt) queued units (LeRobot's inference_delay)


class Estimator(enum.Enum):
    """How the sense-and-inference budget psi is estimated from measured latencies."""

    EMA = "ema"  # the paper: l <- (1 - alpha) l + alpha l_SI; psi = l + delta
    SRTT = "srtt"  # RFC 6298: psi = SRTT + k RTTVAR + delta
    QUANTILE = "quantile"  # a recent quantile of l_SI + delta
    MAX = "max"  # max over a window (RTC's rule) + delta
    ADAPTIVE = "adaptive"  # ours: a latency model's quantile at a controlled miss rate
    # (latency_model.py)


@dataclass(frozen=True, slots=True)
class BudgetConfig:
    """The guard budget psi: an estimate of the next hidden sense-and-inference pass."""

    estimator: Estimator = Estimator.EMA
    alpha: float = 0.3  # EMA gain, in (0, 1]
    delta_s: float = 0.2  # safety margin added to every estimate
    srtt_gain: float = 0.125  # RFC 6298 alpha
    rttvar_gain: float = 0.25  # RFC 6298 beta
    spread_k: float = 2.0  # psi = SRTT + spread_k * RTTVAR + delta
    quantile: float = 0.9
    # Rounds kept for QUANTILE, MAX and ADAPTIVE. ADAPTIVE needs hundreds: with 100, every
    # level past 99% reads the largest residual and the miss-rate control saturates.
    window: int = 300
    initial_latency_s: float = 1.0  # used only before the first measurement
    target_miss: float = 0.02  # ADAPTIVE: the share of covered rounds whose reply may be late
    aci_gain: float = 0.01  # ADAPTIVE: how fast the quantile level follows the observed misses
    forget: float = 0.98  # ADAPTIVE: weight of a sample per newer one in the latency model
    min_samples: int = 4  # ADAPTIVE: below this many, psi = the largest residual + delta
    carry: bool = False  # keep the estimate across the episodes of a session
    refresh_level: float = 0.3  # refresh only if a reply at this quantile lands before handoff
    # A deep refresh (its reply replaces released units) only if a reply at this quantile
    # lands before the running unit ends: a late one shortens the plan it replaces.
    deep_level: float = 0.75
    # A hedge (a second request for a round still unanswered) once the round is older than
    # the model's quantile at this level (runtime.hedge).
    hedge_level: float = 0.85

    def __post_init__(self) -> None:
        require_finite(self, "budget")
        if not 0.0 < self.alpha <= 1.0:
            raise ConfigError(f"budget.alpha must be in (0, 1], got {self.alpha}")
        if self.delta_s < 0:
            raise ConfigError(f"budget.delta_s must be >= 0, got {self.delta_s}")
        for name in ("srtt_gain", "rttvar_gain"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ConfigError(f"budget.{name} must be in (0, 1], got {value}")
        if self.spread_k < 0:
            raise ConfigError(f"budget.spread_k must be >= 0, got {self.spread_k}")
        if not 0.0 < self.quantile <= 1.0:
            raise ConfigError(f"budget.quantile must be in (0, 1], got {self.quantile}")
        if self.window < 1:
            raise ConfigError(f"budget.window must be >= 1, got {self.window}")
        if not 0.0 < self.target_miss < 0.5:
            raise ConfigError(f"budget.target_miss must be in (0, 0.5), got {self.target_miss}")
        if not 0.0 < self.refresh_level < 1.0:
            raise ConfigError(f"budget.refresh_level must be in (0, 1), got {self.refresh_level}")
        if not 0.0 < self.deep_level < 1.0:
            raise ConfigError(f"budget.deep_level must be in (0, 1), got {self.deep_level}")
        if not 0.0 < self.hedge_level < 1.0:
            raise ConfigError(f"budget.hedge_level must be in (0, 1), got {self.hedge_level}")
        if not 0.0 <= self.aci_gain <= 1.0:
            raise ConfigError(f"budget.aci_gain must be in [0, 1], got {self.aci_gain}")
        if not 0.0 < self.forget <= 1.0:
            raise ConfigError(f"budget.forget must be in (0, 1], got {self.forget}")
        if self.min_samples < 1:
            raise ConfigError(f"budget.min_samples must be >= 1, got {self.min_samples}")
        if self.initial_latency_s < 0:
            raise ConfigError(
                f"budget.initial_latency_s must be >= 0, got {self.initial_latency_s}"
            )


@dataclass(frozen=True, slots=True)
class DurationPrior:
    """Configured unit durations tau(a) = overhead + steps * per_step, refined online."""

    forward_per_step_s: float = 1.0
    turn_per_step_s: float = 1.0
    forward_overhead_s: float = 0.0
    turn_overhead_s: float = 0.0
    alpha: float = 0.2  # gain of the online refinement from measured durations

    def __post_init__(self) -> None:
        require_finite(self, "durations")
        for name in (
            "forward_per_step_s", "turn_per_step_s", "forward_overhead_s", "turn_overhead_s"
        ):
            if getattr(self, name) < 0:
                raise ConfigError(f"durations.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ConfigError(f"durations.alpha must be in [0, 1], got {self.alpha}")


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    """One runtime variant. Build the named ones with ``livevln.core.variants.make_config``."""

    name: str
    horizon: int  # H: units the navigator returns per call
    sense: SenseTrigger = SenseTrigger.HANDOFF
    apply: ApplyMode = ApplyMode.HOLD
    guard: GuardRule = GuardRule.BUDGET
    guard_units: int = 1  # for GuardRule.COUNT
    keep_tail: bool = True  # hold the unreleased rest of a reply as the revisable tail
    prefix: PrefixMode = PrefixMode.FORCE
    backup: BackupRule = BackupRule.UNIT
    max_backups: int = 3  # consecutive backups (units, or steps for STEP) after a miss
    # Every backup, the first too, only while the reply is still due (the paper's "covers the
    # overrun": backup.reply_due); else HALT. Off: backups through the tail whatever the lateness.
    backup_while_due: bool = True
    refresh: bool = False  # HOLD: sense again while a reply is held early; a newer one replaces it
    # HOLD with refresh: a round unanswered at the budget's hedge_level quantile is asked again
    # from a fresh observation; whichever reply comes first is the round's (The Tail at Scale).
    hedge: bool = False
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    durations: DurationPrior = field(default_factory=DurationPrior)
    queue_threshold: float = 0.5  # QUEUE trigger: send when remaining / H <= this
    resend_every: int = 2  # EVERY trigger: s executed units between sends
    queue_count: int = 30  # COUNT trigger: request while the queue holds at most this many
    # SERVER_QUEUE: the server skips an observation whose state (the pose dead-reckoned from
    # the units run: metres and radians) is closer than this (L2) to the last one it ran,
    # unless the client's queue ran dry (None: no such filter)
    state_atol: float | None = 1.0
    freeze_window: int | None = 10  # FROZEN: latencies the max is over (None: since the start)
    step_limit: int = 500  # primitive steps per episode
    time_limit_s: float | None = 600.0  # wall (or virtual) seconds per episode
    max_failed_rounds: int = 3  # consecutive failed rounds before the episode ends in error
    stop_margin_s: float = 0.0  # braking time a guard must cover beyond psi (continuous motion)
    # Load-aware: once the server's reported queueing (the median queue_s of the last
    # ECONOMY_REPLIES replies) reaches this, release whole replies and stop refreshing, so a
    # loaded server gets fewer requests (None: never).
    economy_queue_s: float | None = None
    # ... or once the decode's reported mean time between tokens (the median itl_s of the last
    # ECONOMY_REPLIES replies) reaches this many times the fastest the robot has seen: other
    # requests' prefill shares the server's steps (vLLM reports it; a short prompt's queue
    # time does not show that load). None: never.
    economy_itl_ratio: float | None = None
    # No hedge once the server reports this much queueing (the median queue_s of the last
    # ECONOMY_REPLIES replies), or a decode this many times slower than the fastest seen (as
    # economy_itl_ratio): a loaded server answers a hedge late too, and the hedge loads the
    # requests of the robots that share it.
    hedge_queue_s: float = 0.1
    hedge_itl_ratio: float = 2.0
    # A robot with nothing to run starts on the first units of the reply it waits for as the
    # server streams them (ReplyStreamed), instead of backing up or standing still.
    use_streamed: bool = False

    def __post_init__(self) -> None:
        require_finite(self, "runtime")
        if not self.name:
            raise ConfigError("runtime.name must not be empty")
        if self.horizon < 1:
            raise ConfigError(f"runtime.horizon must be >= 1, got {self.horizon}")
        if self.guard_units < 1:
            raise ConfigError(f"runtime.guard_units must be >= 1, got {self.guard_units}")
        if self.max_backups < 0:
            raise ConfigError(f"runtime.max_backups must be >= 0, got {self.max_backups}")
        if not 0.0 <= self.queue_threshold <= 1.0:
            raise ConfigError(
                f"runtime.queue_threshold must be in [0, 1], got {self.queue_threshold}"
            )
        if self.freeze_window is not None and self.freeze_window < 1:
            raise ConfigError(f"runtime.freeze_window must be >= 1, got {self.freeze_window}")
        if self.queue_count < 0:
            raise ConfigError(f"runtime.queue_count must be >= 0, got {self.queue_count}")
        if self.state_atol is not None and self.state_atol < 0:
            raise ConfigError(f"runtime.state_atol must be >= 0, got {self.state_atol}")
        if self.resend_every < 1:
            raise ConfigError(f"runtime.resend_every must be >= 1, got {self.resend_every}")
        if self.step_limit < 1:
            raise ConfigError(f"runtime.step_limit must be >= 1, got {self.step_limit}")
        if self.time_limit_s is not None and self.time_limit_s <= 0:
            raise ConfigError(f"runtime.time_limit_s must be > 0, got {self.time_limit_s}")
        if self.stop_margin_s < 0:
            raise ConfigError(f"runtime.stop_margin_s must be >= 0, got {self.stop_margin_s}")
        if self.economy_queue_s is not None and self.economy_queue_s < 0:
            raise ConfigError(
                f"runtime.economy_queue_s must be >= 0, got {self.economy_queue_s}")
        if self.hedge_queue_s < 0:
            raise ConfigError(f"runtime.hedge_queue_s must be >= 0, got {self.hedge_queue_s}")
        if not self.hedge_itl_ratio > 1:
            raise ConfigError(
                f"runtime.hedge_itl_ratio must be > 1, got {self.hedge_itl_ratio}")
        if self.economy_itl_ratio is not None and not self.economy_itl_ratio > 1:
            raise ConfigError(
                f"runtime.economy_itl_ratio must be > 1, got {self.economy_itl_ratio}")
        if self.max_failed_rounds < 1:
            raise ConfigError(
                f"runtime.max_failed_rounds must be >= 1, got {self.max_failed_rounds}"
            )
        if self.refresh and self.apply is not ApplyMode.HOLD:
            raise ConfigError("runtime.refresh needs apply=hold: it replaces a held reply")
        if self.hedge and not self.refresh:
            raise ConfigError("runtime.hedge needs refresh: a hedge is a deep refresh")
        if self.hedge and self.use_streamed:
            raise ConfigError("runtime.hedge cannot be used with use_streamed: a hedge's deep "
                              "refresh would hide its round's streamed units")
        if self.refresh and self.stop_margin_s > 0:
            raise ConfigError("runtime.refresh cannot be used with continuous motion: the held "
                              "guard is promised to the base (stop_margin_s > 0)")
        if self.use_streamed and self.apply is not ApplyMode.HOLD:
            raise ConfigError("runtime.use_streamed needs apply=hold: a replacing queue takes "
                              "whole replies")
        if self.apply is not ApplyMode.HOLD and self.keep_tail:
            raise ConfigError("runtime.keep_tail needs apply=hold: a replacing queue has no tail")
