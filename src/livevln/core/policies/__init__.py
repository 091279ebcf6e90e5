"""The policies the runtime mechanism consults: one slot per question, one module per slot.

Each slot is a base class whose methods are its hooks (the base is the plain choice: no hedge,
no backup, ...); each choice is a subclass in that slot's module, testable on its own. Hooks get
the runtime itself, as Linux's congestion-control ops get the socket: they read its state and
call its operations (``_request``, ``_issue``, ``_split``, ``_boundary``), and the mechanism
calls them at fixed points. ``compose`` turns a RuntimeConfig into a ``Policies``; a runtime
built with other ``Policies`` needs no change in the mechanism.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from livevln.core.config import ApplyMode, BackupRule, GuardRule, PrefixMode, RuntimeConfig
from livevln.core.config import SenseTrigger as _Sense
from livevln.core.policies.backup import MissPolicy, NoBackup, StepBackup, UnitBackup
from livevln.core.policies.economy import Economy, EconomyPolicy, NoEconomy
from livevln.core.policies.guard import (
    BudgetGuard,
    CountGuard,
    FrozenWindow,
    GuardPolicy,
    WholeGuard,
)
from livevln.core.policies.hedge import Hedge, HedgePolicy, NoHedge
from livevln.core.policies.lerobot import (
    AsyncServer,
    CountSend,
    DelayPrefix,
    DropDelay,
    LabelledMerge,
    ServerQueueSend,
)
from livevln.core.policies.refresh import NoRefresh, Refresh, RefreshPolicy
from livevln.core.policies.reply import (
    ApplyPolicy,
    CommittedPrefix,
    FrozenPrefix,
    Hold,
    NoPrefix,
    PrefixPolicy,
    Replace,
)
from livevln.core.policies.sensing import (
    AtEmpty,
    AtHandoff,
    AtQueueThreshold,
    EveryUnits,
    JustInTime,
    SensePolicy,
)
from livevln.core.policies.streaming import IgnoreStreamed, StreamingPolicy, UseStreamed


@dataclass(slots=True)
class Policies:
    """One runtime's choices, slot by slot."""

    sense: SensePolicy
    guard: GuardPolicy
    prefix: PrefixPolicy
    apply: ApplyPolicy
    miss: MissPolicy
    hedge: HedgePolicy = field(default_factory=NoHedge)
    refresh: RefreshPolicy = field(default_factory=NoRefresh)
    economy: EconomyPolicy = field(default_factory=NoEconomy)
    streaming: StreamingPolicy = field(default_factory=IgnoreStreamed)
    window: FrozenWindow | None = None  # RTC's frozen window, fed every measured latency

    def observe_latency(self, latency_s: float) -> None:
        if self.window is not None:
            self.window.observe(latency_s)


def compose(config: RuntimeConfig) -> Policies:
    """The policies a RuntimeConfig names."""
    window = None
    if (config.apply in (ApplyMode.REPLACE, ApplyMode.DROP_DELAY)
            or config.prefix in (PrefixMode.FROZEN, PrefixMode.DELAY)):
        # lerobot-rtc: the running maximum since the episode's start (freeze_window None).
        window = FrozenWindow(config.freeze_window or max(1, config.step_limit))
    # LeRobot async as it runs: its client's sends and its merge share the server's state.
    server = AsyncServer(config.horizon, config.queue_threshold, config.state_atol)
    sense: SensePolicy
    match config.sense:
        case _Sense.HANDOFF:
            sense = AtHandoff()
        case _Sense.JIT:
            sense = JustInTime()
        case _Sense.QUEUE:
            sense = AtQueueThreshold(config.horizon, config.queue_threshold)
        case _Sense.EVERY:
            sense = EveryUnits(config.resend_every)
        case _Sense.SERVER_QUEUE:
            sense = ServerQueueSend(server)
        case _Sense.QUEUE_COUNT:
            sense = CountSend(config.queue_count)
        case _:
            sense = AtEmpty()
    guard: GuardPolicy = {
        GuardRule.BUDGET: BudgetGuard(config.stop_margin_s),
        GuardRule.COUNT: CountGuard(config.guard_units),
        GuardRule.ALL: WholeGuard(),
    }[config.guard]
    prefix: PrefixPolicy
    if config.prefix is PrefixMode.FROZEN:
        assert window is not None
        prefix = FrozenPrefix(window)
    elif config.prefix is PrefixMode.DELAY:
        assert window is not None
        prefix = DelayPrefix(window)
    else:
        prefix = NoPrefix() if config.prefix is PrefixMode.NONE else CommittedPrefix()
    apply: ApplyPolicy
    if config.apply is ApplyMode.REPLACE:
        assert window is not None
        apply = Replace(window)
    elif config.apply is ApplyMode.LABELLED:
        apply = LabelledMerge(server)
    elif config.apply is ApplyMode.DROP_DELAY:
        assert window is not None
        apply = DropDelay(window, config.queue_count,
                          prefix if isinstance(prefix, DelayPrefix) else None)
    else:
        apply = Hold(config.keep_tail)
    miss: MissPolicy
    if config.max_backups == 0:
        miss = NoBackup()
    elif config.backup is BackupRule.UNIT:
        miss = UnitBackup(config.max_backups, config.backup_while_due)
    else:
        miss = StepBackup(config.max_backups, config.backup_while_due)
    economy: EconomyPolicy = NoEconomy()
    if config.economy_queue_s is not None or config.economy_itl_ratio is not None:
        economy = Economy(config.economy_queue_s, config.economy_itl_ratio)
    return Policies(
        sense=sense, guard=guard, prefix=prefix, apply=apply, miss=miss,
        hedge=Hedge(config.hedge_queue_s, config.hedge_itl_ratio) if config.hedge else NoHedge(),
        refresh=Refresh() if config.refresh else NoRefresh(),
        economy=economy,
        streaming=UseStreamed() if config.use_streamed else IgnoreStreamed(),
        window=window,
    )


__all__ = ["Policies", "compose"]
