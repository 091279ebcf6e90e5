"""Each runtime policy on its own (core/policies/), how RuntimeConfigs compose them, and a new
policy plugged into the mechanism without changing it."""

from __future__ import annotations

from collections import deque

import pytest
from helpers import STREAM_PRIOR, runtime

from livevln.core import Runtime, make_config
from livevln.core.budget import DurationEstimate
from livevln.core.events import ReplyReceived, ReplyStreamed, RequestSent, Sense, Start, UnitDone
from livevln.core.policies import Policies, compose
from livevln.core.policies.backup import NoBackup, StepBackup, UnitBackup, reply_due
from livevln.core.policies.economy import ECONOMY_MIN_REPLIES, Economy, LoadReports, NoEconomy
from livevln.core.policies.guard import BudgetGuard, CountGuard, FrozenWindow, WholeGuard
from livevln.core.policies.hedge import Hedge, NoHedge
from livevln.core.policies.lerobot import (
    CountSend,
    DelayPrefix,
    DropDelay,
    LabelledMerge,
    ServerQueueSend,
)
from livevln.core.policies.refresh import NoRefresh, Refresh
from livevln.core.policies.reply import CommittedPrefix, FrozenPrefix, Hold, NoPrefix, Replace
from livevln.core.policies.sensing import (
    AtEmpty,
    AtHandoff,
    AtQueueThreshold,
    EveryUnits,
    JustInTime,
    SensePolicy,
)
from livevln.core.policies.streaming import IgnoreStreamed, UseStreamed
from livevln.core.state import InFlight, Queued
from livevln.core.units import FORWARD, LEFT, STOP, ActionUnit, Kind
from livevln.core.variants import VARIANTS

DURATIONS = DurationEstimate(STREAM_PRIOR)  # every unit 1.14 s


def _running(name: str = "livevln", **overrides: object) -> Runtime:
    """A runtime whose first reply (four forwards) was released at t = 1."""
    rt = runtime(name, **overrides)  # type: ignore[arg-type]
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD,) * 4), 1.0)
    rt.poll(1.0)
    return rt


# ---- compose: the named runtimes as compositions ---------------------------------------------

COMPOSITIONS = {
    "blocking": (AtEmpty, WholeGuard, CommittedPrefix, Hold, NoBackup),
    "blocking-more-rounds": (AtEmpty, CountGuard, CommittedPrefix, Hold, NoBackup),
    "livevln": (AtHandoff, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-no-tail": (AtHandoff, WholeGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-fixed": (AtHandoff, CountGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-step-backup": (AtHandoff, BudgetGuard, CommittedPrefix, Hold, StepBackup),
    "livevln-no-backup": (AtHandoff, BudgetGuard, CommittedPrefix, Hold, NoBackup),
    "lerobot-async-adapted": (AtQueueThreshold, WholeGuard, NoPrefix, Replace, NoBackup),
    "lerobot-async-literal": (ServerQueueSend, WholeGuard, NoPrefix, LabelledMerge, NoBackup),
    "rtc-freeze": (EveryUnits, WholeGuard, FrozenPrefix, Replace, NoBackup),
    "lerobot-rtc-adapted": (EveryUnits, WholeGuard, FrozenPrefix, Replace, NoBackup),
    "lerobot-rtc-literal": (CountSend, WholeGuard, DelayPrefix, DropDelay, NoBackup),
    "livevln-srtt": (AtHandoff, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-jit": (JustInTime, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-ours": (JustInTime, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-adaptive": (JustInTime, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
    "livevln-fleet": (JustInTime, BudgetGuard, CommittedPrefix, Hold, UnitBackup),
}
EXTENSIONS = {  # hedge, refresh, economy, streaming
    "livevln-adaptive": (Hedge, Refresh, NoEconomy, IgnoreStreamed),
    "livevln-fleet": (NoHedge, Refresh, Economy, UseStreamed),
}


@pytest.mark.parametrize("name", list(VARIANTS))
@pytest.mark.parametrize("preset", ["streamvln", "navida"])
def test_every_named_runtime_is_a_composition_of_policies(name: str, preset: str) -> None:
    p = compose(make_config(name, preset))
    slots = (p.sense, p.guard, p.prefix, p.apply, p.miss)
    expected = list(COMPOSITIONS[name])
    if name == "blocking" and preset == "navida":
        expected[1] = CountGuard  # its native loop runs the first 2 of 3
    assert [type(s) for s in slots] == expected
    extensions = EXTENSIONS.get(name, (NoHedge, NoRefresh, NoEconomy, IgnoreStreamed))
    assert [type(s) for s in (p.hedge, p.refresh, p.economy, p.streaming)] == list(extensions)
    windowed = ("lerobot-async-adapted", "rtc-freeze", "lerobot-rtc-adapted", "lerobot-rtc-literal")
    assert (p.window is not None) == (name in windowed)


def test_turning_a_policy_off_before_the_start_recomposes() -> None:
    import dataclasses

    rt = runtime("livevln-adaptive")
    assert isinstance(rt.policies.hedge, Hedge)
    rt.config = dataclasses.replace(rt.config, hedge=False)  # as the real-time driver does
    assert isinstance(rt.policies.hedge, NoHedge)
    rt.handle(Start(), 0.0)
    with pytest.raises(Exception, match="cannot change"):
        rt.config = dataclasses.replace(rt.config, refresh=False)


def test_a_new_policy_plugs_in_without_changing_the_mechanism() -> None:
    class EveryHandoffTwice(AtHandoff):
        """Senses at handoff, and counts the handoffs it saw."""

        def __init__(self) -> None:
            self.handoffs = 0

        def after_handoff(self, rt: Runtime, held: object, t_guard: float,
                          now: float) -> None:
            self.handoffs += 1
            super().after_handoff(rt, held, t_guard, now)  # type: ignore[arg-type]

    config = make_config("livevln", "streamvln", STREAM_PRIOR)
    sense = EveryHandoffTwice()
    policies = compose(config)
    policies.sense = sense
    rt = Runtime(config, policies=policies)
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD,) * 4), 0.5)
    assert sense.handoffs == 1
    assert isinstance(rt.poll(0.5)[-1], Sense)


# ---- sensing ---------------------------------------------------------------------------------

def test_blocking_senses_only_when_the_queue_is_used_up() -> None:
    rt = _running("blocking")
    assert rt.in_flight is None and len(rt.queue) == 3
    for seq in range(3):
        rt.handle(UnitDone(seq), 2.0 + seq)
        assert rt.in_flight is None
    rt.handle(UnitDone(3), 6.0)
    assert rt.in_flight == 1


def test_queue_threshold_senses_at_half_the_horizon() -> None:
    rt = _running("lerobot-async")  # H = 4: remaining 3 / 4 > 0.5 after the first unit
    assert rt.in_flight is None
    rt.handle(UnitDone(0), 2.0)  # remaining 2 / 4 <= 0.5
    assert rt.in_flight == 1


def test_every_s_units_and_a_failure_makes_the_next_boundary_due() -> None:
    sense = EveryUnits(every=2)
    rt = _running("rtc-freeze")  # s = H // 2 = 2
    assert isinstance(rt.policies.sense, EveryUnits) and rt.policies.sense.every == 2
    assert rt.in_flight is None  # one unit issued since the bootstrap sense
    rt.handle(UnitDone(0), 2.0)
    assert rt.in_flight == 1
    rt._issued_since_send = 0
    sense.after_failure(rt, rt.record.rounds[-1], 2.0)
    assert rt._issued_since_send == 2


def test_handoff_senses_at_once_and_just_in_time_later() -> None:
    assert _running("livevln").in_flight == 1
    rt = _running("livevln-jit")  # psi 1.2 s: a guard of two 1.14 s units from t = 1
    # The latest moment that leaves psi: 2.28 - 1.2 = 1.08 s in, but a tenth of a unit
    # before the first unit's end (1.14 - 0.114).
    assert rt.in_flight is None
    assert rt.next_deadline() == pytest.approx(1.0 + 1.026)
    cmds = rt.poll(2.03)
    assert isinstance(cmds[-1], Sense) and rt.in_flight == 1


def test_a_base_sense_policy_does_nothing_at_issue_or_handoff() -> None:
    rt = _running("livevln")
    base = SensePolicy()
    before = len(rt.record.rounds)
    base.at_issue(rt, 1.5)
    assert len(rt.record.rounds) == before


# ---- guard -----------------------------------------------------------------------------------

UNITS = (FORWARD, LEFT, FORWARD, FORWARD)


def test_budget_guard_is_the_shortest_prefix_covering_psi() -> None:
    guard = BudgetGuard()
    assert guard.length(UNITS, DURATIONS, 0.72, economy=False) == 1
    assert guard.length(UNITS, DURATIONS, 1.5, economy=False) == 2
    assert guard.length(UNITS, DURATIONS, 99.0, economy=False) == 4  # none covers: all
    assert guard.length(UNITS, DURATIONS, 0.72, economy=True) == 4  # the economy: whole
    assert BudgetGuard(stop_margin_s=0.5).length(UNITS, DURATIONS, 0.72, economy=False) == 2


def test_count_and_whole_guards() -> None:
    assert CountGuard(2).length(UNITS, DURATIONS, 0.0, economy=False) == 2
    assert CountGuard(9).length(UNITS, DURATIONS, 0.0, economy=True) == 4
    assert WholeGuard().length(UNITS, DURATIONS, 0.0, economy=False) == 4


def test_frozen_window_covers_the_max_of_its_window() -> None:
    window = FrozenWindow(window=2)
    for latency in (3.0, 1.0, 0.5):
        window.observe(latency)
    assert window.psi() == pytest.approx(1.0)  # 3.0 left the window
    assert window.frozen(list(UNITS), DURATIONS, running_left=0.0) == 1
    assert window.frozen(list(UNITS), DURATIONS, running_left=1.0) == 0


# ---- reply: prefix and apply -----------------------------------------------------------------

def test_prefixes() -> None:
    rt = _running("livevln-no-tail")  # one forward running, three queued
    queued = list(rt.queue)
    assert CommittedPrefix().pending(rt, queued, 0.5) == ((FORWARD,) * 4, 4, 4)
    assert NoPrefix().pending(rt, queued, 0.5) == ((), 0, 1)  # the running step not yet half
    window = FrozenWindow(window=10)
    window.observe(1.2)  # the rest of the running unit (0.57 s) and one queued unit cover it
    assert FrozenPrefix(window).pending(rt, queued, 0.5) == ((FORWARD,) * 2, 2, 2)


def test_replace_promises_never_shrink_and_stay_committed() -> None:
    rt = _running("lerobot-async")
    apply = rt.policies.apply
    assert isinstance(apply, Replace) and not apply.keep_tail
    assert apply.promise(rt, 3) == 3
    assert apply.promise(rt, 2) == 3  # an earlier promise holds
    assert rt.committed == rt.queue[:2]  # seqs 1 and 2 of the queue starting at seq 1


def test_hold_commits_the_held_guard_unless_a_refresh_may_replace_it() -> None:
    rt = _running("livevln")
    rt.handle(RequestSent(1), 1.0)
    rt.handle(ReplyReceived(1, (LEFT,) * 4), 1.5)
    assert isinstance(rt.policies.apply, Hold)
    assert rt.committed == (*rt.queue, *(rt.held or ()))
    rt.policies.refresh = Refresh()
    assert rt.committed == rt.queue


# ---- backup ----------------------------------------------------------------------------------

def _missing(name: str, tail: tuple[ActionUnit, ...]) -> Runtime:
    rt = _running(name)
    rt._tail = [Queued(u, 0, 0.0) for u in tail]
    return rt


def test_step_backup_takes_one_step_of_the_tail_head() -> None:
    rt = _missing("livevln", (ActionUnit(Kind.FORWARD, 2), LEFT))
    backup = StepBackup(max_backups=3).backup(rt, 2.0)
    assert backup is not None and backup.unit == FORWARD
    assert rt.tail == (FORWARD, LEFT)  # one step of the two is left


@pytest.mark.parametrize("rule", [StepBackup, UnitBackup])
@pytest.mark.parametrize("in_row", [0, 1])
def test_every_backup_the_first_too_only_while_the_reply_is_due(
        rule: type[StepBackup | UnitBackup], in_row: int) -> None:
    """The paper's "still covers the overrun" (``reply_due``), checked at the first backup
    of a miss as at the later ones; ``while_due`` off spends the tail whatever the lateness."""
    rt = _missing("livevln", (FORWARD, LEFT))
    rt._backups_in_row = in_row
    flight = rt._inflight
    assert flight is not None
    due = flight.t_sense + rt.budget.latest_expected() - 0.01
    late = flight.t_sense + rt.budget.latest_expected() + 1.0
    assert reply_due(rt, due) and not reply_due(rt, late)
    assert rule(max_backups=3).backup(rt, late) is None
    assert rt.tail == (FORWARD, LEFT)  # a refused backup takes nothing
    assert rule(max_backups=3, while_due=False).backup(rt, late) is not None
    assert rule(max_backups=3).backup(rt, due) is not None
    rt._backups_in_row = 3
    assert rule(max_backups=3, while_due=False).backup(rt, late) is None  # the cap


def test_unit_backup_takes_the_whole_unit_and_none_is_a_stop() -> None:
    rt = _missing("livevln", (ActionUnit(Kind.FORWARD, 2), LEFT))
    backup = UnitBackup(max_backups=1).backup(rt, 2.0)
    assert backup is not None and backup.unit == ActionUnit(Kind.FORWARD, 2)
    assert rt.tail == (LEFT,)
    assert UnitBackup(max_backups=1).backup(_missing("livevln", (STOP,)), 2.0) is None
    assert NoBackup().backup(rt, 2.0) is None


def test_no_backup_when_nothing_will_replace_the_tail() -> None:
    rt = _missing("livevln", (FORWARD,))
    rt._inflight, rt._sense_at = None, None
    assert StepBackup(max_backups=3).backup(rt, 2.0) is None


# ---- economy, hedge, refresh, streaming ------------------------------------------------------

def test_load_reports_and_the_economy() -> None:
    rt = runtime("livevln")
    load = LoadReports()
    economy = Economy(queue_s=0.2, itl_ratio=2.0)
    assert not economy.active(load, rt.budget)
    for _ in range(ECONOMY_MIN_REPLIES):
        load.observe(ReplyReceived(0, (FORWARD,), itl_s=0.01), rt.budget)
    assert rt.budget.itl_floor == pytest.approx(0.01) and not economy.active(load, rt.budget)
    for _ in range(ECONOMY_MIN_REPLIES):
        load.observe(ReplyReceived(0, (FORWARD,), itl_s=0.03), rt.budget)
    assert economy.active(load, rt.budget)  # a decode three times slower than the fastest
    queued = LoadReports()
    queued.observe(ReplyReceived(0, (FORWARD,), queue_s=0.3), rt.budget)
    assert Economy(queue_s=0.2, itl_ratio=None).active(queued, rt.budget)
    assert not NoEconomy().active(queued, rt.budget)


def test_a_hedge_is_armed_only_for_a_confident_budget_and_not_the_bootstrap() -> None:
    rt = runtime("livevln-adaptive")
    hedge = Hedge(queue_s=0.1, itl_ratio=2.0)
    flight = InFlight(round=1, obs_steps=0, kept_until_seq=0, t_sense=0.0)
    hedge.arm(rt, flight)
    assert rt._hedge_at is None  # the latency model is not confident yet
    NoHedge().arm(rt, flight)
    assert rt._hedge_at is None


def test_refresh_waits_under_the_economy() -> None:
    rt = _running("livevln-fleet")
    rt.handle(RequestSent(1), 1.0)
    rt.handle(ReplyReceived(1, (LEFT,) * 4), 1.2)
    rt.policies.economy = Economy(queue_s=0.0, itl_ratio=None)
    rt.load.observe(ReplyReceived(1, (LEFT,), queue_s=0.5), rt.budget)
    rounds = len(rt.record.rounds)
    Refresh().maybe(rt, 1.3)
    assert len(rt.record.rounds) == rounds
    assert Refresh.replaces_held and not NoRefresh.replaces_held


def test_streamed_units_run_only_with_use_streamed() -> None:
    for name, policy, runs in (("livevln", IgnoreStreamed, False),
                               ("livevln-fleet", UseStreamed, True)):
        rt = runtime(name)
        rt.handle(Start(), 0.0)
        rt.poll(0.0)
        rt.handle(RequestSent(0), 0.0)
        assert isinstance(rt.policies.streaming, policy)
        rt.handle(ReplyStreamed(0, (FORWARD, LEFT)), 0.3)
        assert (rt.executing == 0) is runs


def test_streamed_units_skip_the_steps_already_run() -> None:
    rt = runtime("livevln-fleet")
    rt._inflight = InFlight(round=0, obs_steps=0, kept_until_seq=0, t_sense=0.0,
                            streamed=(FORWARD, LEFT))
    rt._prims, rt._started_steps = [FORWARD], 1
    item = UseStreamed().next_unit(rt)
    assert item is not None and item.unit == LEFT
    rt._prims = [LEFT]  # the step run disagrees with the stream: nothing to run from it
    assert UseStreamed().next_unit(rt) is None
    rt._queue = deque()
    assert IgnoreStreamed().next_unit(rt) is None


def test_policies_default_to_no_extension() -> None:
    p = Policies(AtHandoff(), BudgetGuard(), CommittedPrefix(), Hold(), StepBackup(3))
    assert isinstance(p.hedge, NoHedge) and isinstance(p.refresh, NoRefresh)
    assert isinstance(p.economy, NoEconomy) and isinstance(p.streaming, IgnoreStreamed)
    p.observe_latency(1.0)  # no window: nothing to feed
