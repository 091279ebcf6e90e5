"""What a miss does (the paper's backup rule), a late reply that disagrees with what ran, and
which rounds count: fed to the core by hand (no driver, no clock)."""

from __future__ import annotations

import math

import pytest
from helpers import kinds

from livevln.core import (
    BudgetConfig,
    Execute,
    Halt,
    Phase,
    ReplyFailed,
    ReplyReceived,
    RequestSent,
    Runtime,
    Sense,
    Start,
    UnitDone,
    make_config,
)
from livevln.core.config import DurationPrior, Estimator, GuardRule
from livevln.core.events import Outcome, Role
from livevln.core.metrics import continuity_metrics
from livevln.core.units import FORWARD, LEFT, RIGHT, STOP, ActionUnit, Kind

ONE_S = DurationPrior(forward_per_step_s=1.0, turn_per_step_s=1.0, alpha=0.0)
LEFT3 = ActionUnit(Kind.TURN_LEFT, 3)
# The median latency sizes the guard; the largest one says how late a reply may still come.
MEDIAN = BudgetConfig(estimator=Estimator.QUANTILE, quantile=0.5, delta_s=0.2)


def _missing_round_1(variant: str, slowest_seen_s: float, **overrides: object) -> Runtime:
    """Round 0 answers [F, L3] in 0.5 s: guard [F], tail [L3]. Round 1 is then late."""
    rt = Runtime(make_config(variant, "navida", ONE_S, budget=MEDIAN, **overrides))
    rt.budget.update(slowest_seen_s)  # a slow pass seen earlier (e.g. a warm-up)
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, LEFT3)), 0.5)
    assert rt.poll(0.5) == [Execute(0, FORWARD, 0, Role.GUARD), Sense(1, (FORWARD,), 0.0)]
    assert rt.tail == (LEFT3,)
    rt.handle(RequestSent(1), 0.5)
    return rt


def _backups_until_halt(rt: Runtime, t: float) -> list[object]:
    out: list[object] = []
    seq = 0
    while rt.phase is not Phase.WAITING:
        rt.handle(UnitDone(seq), t)
        out += rt.poll(t)
        seq, t = seq + 1, t + 1.0
    return out


def test_a_miss_backs_up_one_step_and_halts_when_the_reply_is_overdue() -> None:
    # Nothing slower than 0.5 s seen: the reply is overdue from the first boundary on.
    rt = _missing_round_1("livevln", 0.5)
    commands = _backups_until_halt(rt, 1.5)
    assert commands == [Execute(1, LEFT, 0, Role.BACKUP),
                        Halt("no unit available: waiting for a reply")]
    assert rt.tail == (ActionUnit(Kind.TURN_LEFT, 2),)  # the rest of the unit stays revisable


@pytest.mark.parametrize(("slowest_seen_s", "steps"), [(2.0, 2), (3.0, 3)])
def test_more_steps_only_while_the_reply_is_still_due(slowest_seen_s: float,
                                                      steps: int) -> None:
    """Each step is re-checked: at 2.5 s the reply is 2.0 s old, at 3.5 s 3.0 s old; it is
    due while younger than the slowest pass seen + delta. Never past the tail (3 steps)."""
    rt = _missing_round_1("livevln", slowest_seen_s, max_backups=5)
    commands = _backups_until_halt(rt, 1.5)
    assert kinds(commands) == ["Execute"] * steps + ["Halt"]
    assert all(c.unit == LEFT and c.role is Role.BACKUP for c in commands[:-1])
    assert rt.record.n_miss == steps + 1  # every boundary without the reply, the halt's too
    # The late reply: the steps the backups filled are dropped, and agree.
    t = 1.5 + steps + 0.25
    rt.handle(ReplyReceived(1, (LEFT3, FORWARD)), t)
    first = ActionUnit(Kind.TURN_LEFT, 3 - steps) if steps < 3 else FORWARD
    assert rt.poll(t)[0] == Execute(1 + steps, first, 1, Role.GUARD)
    assert rt.record.rounds[1].dropped_steps == steps and rt.record.rounds[1].agreed is True


def test_the_cap_bounds_backup_steps_even_while_the_reply_is_due() -> None:
    rt = _missing_round_1("livevln", 30.0, max_backups=2)
    assert kinds(_backups_until_halt(rt, 1.5)) == ["Execute", "Execute", "Halt"]


def test_the_unit_rule_takes_the_whole_first_tail_unit() -> None:
    """The rule before the paper's (kept as livevln-unit-backup): 3 steps of a plan one round
    old, whatever the reply's lateness."""
    rt = _missing_round_1("livevln-unit-backup", 0.5)
    commands = _backups_until_halt(rt, 1.5)
    assert commands == [Execute(1, LEFT3, 0, Role.BACKUP),
                        Halt("no unit available: waiting for a reply")]


def test_a_late_reply_that_disagrees_with_the_backup_is_not_run() -> None:
    rt = _missing_round_1("livevln", 0.5)
    _backups_until_halt(rt, 1.5)  # backup LEFT at 1.5, halt at 2.5
    # The reply planned RIGHT for the slot the backup filled with LEFT: the rest of it is for
    # a pose the robot is not in. The round fails, and the next is requested at once.
    rt.handle(ReplyReceived(1, (RIGHT, FORWARD, FORWARD)), 3.0)
    assert rt.poll(3.0) == [Sense(2, (), 0.0)]
    r1 = rt.record.rounds[1]
    assert r1.agreed is False and not r1.applied
    assert r1.failed == "disagreed with the 1 step(s) already run in its place"
    assert rt.phase is Phase.WAITING and rt.record.n_disagree == 1
    rt.handle(RequestSent(2), 3.0)
    rt.handle(ReplyReceived(2, (STOP,)), 3.5)
    rt.poll(3.5)
    assert rt.phase is Phase.DONE and rt.record.rounds[2].dropped_steps == 0  # nothing dropped
    m = continuity_metrics(rt.record)
    assert (m["n_disagree"], m["n_failed"], m["n_round"], m["n_request"]) == (1, 1, 2, 3)


def test_no_round_is_asked_once_a_stop_runs_whatever_the_reply_says() -> None:
    """A STOP in the released guard ends the episode before any unit of a later reply: the
    runtime asks the server nothing more (a request then only loads a shared server)."""
    rt = Runtime(make_config("livevln", "streamvln", ONE_S, budget=BudgetConfig(delta_s=0.6)))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, STOP)), 0.5)  # psi 1.1 s: the guard is [F, STOP]
    assert rt.queue == (STOP,) and kinds(rt.poll(0.5)) == ["Execute"]
    assert rt.in_flight is None
    rt.handle(UnitDone(0), 1.5)
    rt.poll(1.5)
    assert rt.phase is Phase.DONE and rt.record.stop_issued
    m = continuity_metrics(rt.record)
    assert (m["n_round"], m["n_request"], m["n_discarded"]) == (1, 1, 0)


def test_a_released_stop_a_deep_refresh_may_still_replace_is_refreshed_not_asked_past() -> None:
    """With refreshes, a deep refresh (the running unit frozen) replaces the released queue,
    STOP included: the useless ordinary round is not asked, the deep refresh still is, and
    its reply turns the robot instead of stopping it."""
    rt = Runtime(make_config("livevln", "navida", ONE_S, refresh=True,
                             budget=BudgetConfig(delta_s=0.6)))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, STOP)), 0.5)  # the guard is [F, STOP]
    commands = rt.poll(0.5)
    sense = commands[-1]
    assert isinstance(sense, Sense) and sense.pending == (FORWARD,)  # deep: after F only
    rt.handle(RequestSent(sense.round), 0.5)
    rt.handle(ReplyReceived(sense.round, (LEFT, FORWARD)), 0.6)
    rt.poll(0.6)
    assert rt.queue[0] == LEFT and STOP not in rt.queue
    rt.handle(UnitDone(0), 1.0)
    assert rt.poll(1.0)[0] == Execute(1, LEFT, sense.round, Role.GUARD)
    assert rt.record.outcome is None


def test_a_failed_deep_refresh_past_a_released_stop_is_not_a_failed_round() -> None:
    """The released STOP stands in for such a refresh as a held reply does: a server that
    refuses every one of them leaves the episode to stop, not to end in error."""
    rt = Runtime(make_config("livevln", "navida", ONE_S, refresh=True,
                             budget=BudgetConfig(delta_s=3.0)))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD, FORWARD, STOP)), 0.5)  # all in the guard
    t, refused = 0.5, 0
    for seq in range(3):
        for command in rt.poll(t):
            if isinstance(command, Sense):
                assert rt.need_by(command.round) == math.inf  # needed never: STOP stands in
                rt.handle(RequestSent(command.round), t)
                rt.handle(ReplyFailed(command.round, "connection refused"), t + 0.01)
                refused += 1
        assert rt.phase is not Phase.DONE
        t += 1.0
        rt.handle(UnitDone(seq), t)
    rt.poll(t)
    assert refused >= 3 and rt.record.outcome is Outcome.STOPPED
    assert all(r.failed is None or r.failed.endswith("(a refresh)") for r in rt.record.rounds)


def test_a_deep_refresh_that_lands_on_a_robot_standing_still_starts_it_at_once() -> None:
    """The queue ran out while a deep refresh was out; its reply releases units behind what
    ran. A robot standing still must start on them then, not wait for a later round (with a
    released STOP there is none: an 800-episode run on spiky waited to its 600 s limit)."""
    rt = Runtime(make_config("livevln-jit", "navida", ONE_S, refresh=True,
                             guard=GuardRule.ALL, budget=BudgetConfig(delta_s=0.1)))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD)), 0.5)
    deep = rt.poll(0.5)[-1]
    assert isinstance(deep, Sense) and deep.pending == (FORWARD,)  # after the running unit
    rt.handle(RequestSent(deep.round), 0.5)
    rt.handle(UnitDone(0), 1.5)
    rt.poll(1.5)
    rt.handle(UnitDone(1), 2.5)
    assert kinds(rt.poll(2.5)) == ["Halt"]  # the queue ran out; the refresh is still out
    rt.handle(ReplyReceived(deep.round, (FORWARD, LEFT, STOP)), 3.0)  # F agrees with what ran
    assert rt.poll(3.0)[0] == Execute(2, LEFT, deep.round, Role.GUARD)
    rt.handle(UnitDone(2), 4.0)
    rt.poll(4.0)
    assert rt.record.outcome is Outcome.STOPPED and rt.record.t_end == 4.0


def test_a_replacing_runtime_that_asks_nothing_past_a_kept_stop_keeps_it_committed() -> None:
    """rtc-freeze keeps its frozen prefix: with a STOP in it no round is asked, and what will
    run is committed, so a base may carry speed into it."""
    rt = Runtime(make_config("rtc-freeze", "navida", ONE_S))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD, STOP)), 2.5)  # a slow reply: all frozen
    assert kinds(rt.poll(2.5)) == ["Execute"] and rt.in_flight is None
    assert rt.committed == (FORWARD, STOP)


@pytest.mark.parametrize(("variant", "where"), [("livevln", "tail"), ("rtc-freeze", "queue")])
def test_a_stop_a_reply_may_still_revise_is_asked_past(variant: str, where: str) -> None:
    """A STOP in the revisable tail, or in the part of a replacing runtime's queue that its
    next reply replaces, is not final: the next round is asked as usual."""
    rt = Runtime(make_config(variant, "navida", ONE_S))
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD, LEFT, STOP)), 0.5)
    assert STOP in getattr(rt, where)
    assert kinds(rt.poll(0.5)) == ["Execute", "Sense"] and rt.in_flight == 1


def test_a_disagreement_drops_the_tail_the_backups_followed() -> None:
    """The reply arrives during a backup and contradicts it: the rest of the old tail is not
    spent on more backups, and the request made at once has nothing to drop."""
    rt = _missing_round_1("livevln", 30.0)  # the reply stays due: backups could go on
    rt.handle(UnitDone(0), 1.5)
    assert rt.poll(1.5) == [Execute(1, LEFT, 0, Role.BACKUP)]
    rt.handle(ReplyReceived(1, (RIGHT, FORWARD)), 2.0)
    assert rt.poll(2.0) == [Sense(2, (LEFT,), 0.5)]  # asked again at once, from after LEFT
    assert rt.tail == () and rt.record.n_disagree == 1
    rt.handle(RequestSent(2), 2.0)
    rt.handle(UnitDone(1), 2.5)
    assert rt.poll(2.5) == [Halt("no unit available: waiting for a reply")]
    rt.handle(ReplyReceived(2, (FORWARD, STOP)), 3.0)
    assert rt.poll(3.0)[0] == Execute(2, FORWARD, 2, Role.GUARD)
    assert rt.record.rounds[2].dropped_steps == 0 and rt.record.rounds[2].applied


def test_a_disagreement_neither_counts_nor_ends_a_failure_streak() -> None:
    rt = _missing_round_1("livevln", 30.0, max_failed_rounds=3)
    rt.handle(ReplyFailed(1, "unreadable answer"), 0.8)  # 1 in a row
    rt.poll(0.8)
    rt.handle(RequestSent(2), 0.8)
    rt.handle(ReplyFailed(2, "unreadable answer"), 1.0)  # 2 in a row
    rt.poll(1.0)
    rt.handle(RequestSent(3), 1.0)
    rt.handle(UnitDone(0), 1.5)
    rt.poll(1.5)  # a backup step
    rt.handle(ReplyReceived(3, (RIGHT, FORWARD)), 2.0)  # disagrees: still 2 in a row
    rt.poll(2.0)
    assert rt.phase is Phase.BACKUP and rt.record.n_disagree == 1
    rt.handle(RequestSent(4), 2.0)
    rt.handle(ReplyFailed(4, "unreadable answer"), 2.2)  # 3 in a row: the episode ends
    rt.poll(2.2)
    assert rt.phase is Phase.DONE and "3 rounds in a row failed" in rt.record.reason
