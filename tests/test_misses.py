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


def _missing_round_1(variant: str, slowest_seen_s: float, reply0: tuple[ActionUnit, ...] = (
        FORWARD, LEFT3), **overrides: object) -> Runtime:
    """Round 0 answers ``reply0`` ([F, L3] by default) in 0.5 s: guard [F] (1 s covers psi
    0.7 s), tail the rest. Round 1, sensed at 0.5 s, is then late: at the guard's end (1.5 s)
    its request is 1.0 s old."""
    rt = Runtime(make_config(variant, "navida", ONE_S, budget=MEDIAN, **overrides))
    rt.budget.update(slowest_seen_s)  # a slow pass seen earlier (e.g. a warm-up)
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, reply0), 0.5)
    assert rt.poll(0.5) == [Execute(0, FORWARD, 0, Role.GUARD), Sense(1, (FORWARD,), 0.0)]
    assert rt.tail == reply0[1:]
    rt.handle(RequestSent(1), 0.5)
    return rt


def _backups_until_halt(rt: Runtime, t: float) -> list[object]:
    """End each unit when it is due (1 s a step) until the robot halts; the commands."""
    out: list[object] = []
    seq = 0
    while rt.phase is not Phase.WAITING:
        rt.handle(UnitDone(seq), t)
        commands = rt.poll(t)
        out += commands
        seq += 1
        t += next((float(c.unit.steps) for c in commands if isinstance(c, Execute)), 1.0)
    return out


# ---- the paper's rule: one action unit, each one (the first too) only while the reply is due --

F_L3_F = (FORWARD, LEFT3, FORWARD)  # guard [F], tail [L3, F]


@pytest.mark.parametrize("variant", ["livevln", "livevln-step-backup"])
def test_a_first_backup_that_would_not_cover_the_overrun_halts(variant: str) -> None:
    """Nothing slower than 0.5 s seen (due until 0.7 s): at the guard's end the request is
    1.0 s old, later than any plausible latency, so even the first backup is refused: HALT at
    once, the tail left for the reply to revise. Both rules check the first backup."""
    rt = _missing_round_1(variant, 0.5, F_L3_F)
    assert _backups_until_halt(rt, 1.5) == [Halt("no unit available: waiting for a reply")]
    assert rt.tail == (LEFT3, FORWARD)
    assert (rt.record.n_miss, rt.record.n_halt) == (1, 1)
    assert not any(u.role is Role.BACKUP for u in rt.record.units)


@pytest.mark.parametrize(("slowest_seen_s", "backups"), [
    (0.5, ()),  # overdue at the first boundary (1.0 s old, due until 0.7 s): HALT
    (3.0, (LEFT3,)),  # due until 3.2 s: L3 runs 1.5-4.5 s; then 4.0 s old: HALT
    (5.0, (LEFT3, FORWARD)),  # due until 5.2 s: L3, then F (4.0 s old), then the tail is spent
])
def test_a_backup_is_one_whole_unit_while_the_reply_is_due(
        slowest_seen_s: float, backups: tuple[ActionUnit, ...]) -> None:
    """The paper (NaVIDA: "each action unit is a native controller chunk"): a backup is the
    tail's first unit as the reply gave it, one dispatch for the 3-step turn, not three."""
    rt = _missing_round_1("livevln", slowest_seen_s, F_L3_F)
    commands = _backups_until_halt(rt, 1.5)
    assert commands == [*(Execute(1 + i, u, 0, Role.BACKUP) for i, u in enumerate(backups)),
                        Halt("no unit available: waiting for a reply")]
    assert rt.tail == F_L3_F[1 + len(backups):]
    assert rt.record.n_miss == len(backups) + 1  # every boundary without the reply


def test_a_late_reply_drops_the_whole_unit_a_backup_filled() -> None:
    rt = _missing_round_1("livevln", 3.0)
    assert _backups_until_halt(rt, 1.5) == [Execute(1, LEFT3, 0, Role.BACKUP),
                                            Halt("no unit available: waiting for a reply")]
    # The reply, conditioned on [F], starts with the 3-step turn the backup ran: dropped, agreed.
    rt.handle(ReplyReceived(1, (LEFT3, FORWARD, STOP)), 4.75)
    assert rt.poll(4.75)[0] == Execute(2, FORWARD, 1, Role.GUARD)
    r1 = rt.record.rounds[1]
    assert r1.dropped_steps == 3 and r1.agreed is True and r1.l_gap == pytest.approx(0.25)


def test_the_cap_bounds_backup_units_even_while_the_reply_is_due() -> None:
    rt = _missing_round_1("livevln", 30.0, F_L3_F, max_backups=1)
    assert _backups_until_halt(rt, 1.5) == [Execute(1, LEFT3, 0, Role.BACKUP),
                                            Halt("no unit available: waiting for a reply")]


def test_backups_through_the_tail_are_whole_units_whatever_the_lateness() -> None:
    """livevln-adaptive's choice (``backup_while_due`` off): the tail is spent unit by unit
    even for a reply later than anything seen."""
    rt = _missing_round_1("livevln", 0.5, F_L3_F, backup_while_due=False)
    assert kinds(_backups_until_halt(rt, 1.5)) == ["Execute", "Execute", "Halt"]
    assert [u.unit for u in rt.record.units if u.role is Role.BACKUP] == [LEFT3, FORWARD]


# ---- the step option: one primitive step of the first unit (the rule before issue 25) -------

@pytest.mark.parametrize(("slowest_seen_s", "steps"), [(2.0, 2), (3.0, 3)])
def test_step_backups_only_while_the_reply_is_still_due(slowest_seen_s: float,
                                                        steps: int) -> None:
    """Each step is checked, the first too: at 1.5 s the reply is 1.0 s old, at 2.5 s 2.0 s,
    at 3.5 s 3.0 s; it is due while younger than the slowest pass seen + delta. Never past
    the tail (3 steps)."""
    rt = _missing_round_1("livevln-step-backup", slowest_seen_s, max_backups=5)
    commands = _backups_until_halt(rt, 1.5)
    assert kinds(commands) == ["Execute"] * steps + ["Halt"]
    assert all(c.unit == LEFT and c.role is Role.BACKUP for c in commands[:-1])
    assert rt.record.n_miss == steps + 1  # every boundary without the reply, the halt's too
    if steps < 3:
        assert rt.tail == (ActionUnit(Kind.TURN_LEFT, 3 - steps),)  # the rest stays revisable
    # The late reply: the steps the backups filled are dropped, and agree.
    t = 1.5 + steps + 0.25
    rt.handle(ReplyReceived(1, (LEFT3, FORWARD)), t)
    first = ActionUnit(Kind.TURN_LEFT, 3 - steps) if steps < 3 else FORWARD
    assert rt.poll(t)[0] == Execute(1 + steps, first, 1, Role.GUARD)
    assert rt.record.rounds[1].dropped_steps == steps and rt.record.rounds[1].agreed is True


def test_the_cap_bounds_backup_steps_even_while_the_reply_is_due() -> None:
    rt = _missing_round_1("livevln-step-backup", 30.0, max_backups=2)
    assert kinds(_backups_until_halt(rt, 1.5)) == ["Execute", "Execute", "Halt"]


def test_no_backup_halts_at_every_miss() -> None:
    rt = _missing_round_1("livevln-no-backup", 30.0, F_L3_F)
    assert _backups_until_halt(rt, 1.5) == [Halt("no unit available: waiting for a reply")]


# ---- a late reply that disagrees (our extension; docs/metrics.md) -----------------------------

def test_a_late_reply_that_disagrees_with_the_backup_is_not_run() -> None:
    rt = _missing_round_1("livevln", 3.0)
    _backups_until_halt(rt, 1.5)  # backup L3 at 1.5, halt at 4.5
    # The reply planned RIGHT and two forwards for the 3 steps the backup filled with LEFTs:
    # the rest of it is for a pose the robot is not in. The round fails, and the next is
    # requested at once.
    rt.handle(ReplyReceived(1, (RIGHT, FORWARD, FORWARD, FORWARD)), 5.0)
    assert rt.poll(5.0) == [Sense(2, (), 0.0)]
    r1 = rt.record.rounds[1]
    assert r1.agreed is False and not r1.applied
    assert r1.failed == "disagreed with the 3 step(s) already run in its place"
    assert rt.phase is Phase.WAITING and rt.record.n_disagree == 1
    rt.handle(RequestSent(2), 5.0)
    rt.handle(ReplyReceived(2, (STOP,)), 5.5)
    rt.poll(5.5)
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
    rt = _missing_round_1("livevln", 30.0, F_L3_F)  # the reply stays due: backups could go on
    rt.handle(UnitDone(0), 1.5)
    assert rt.poll(1.5) == [Execute(1, LEFT3, 0, Role.BACKUP)]
    rt.handle(ReplyReceived(1, (RIGHT, FORWARD)), 2.0)
    # Asked again at once, from after L3 (a sixth of it run).
    assert rt.poll(2.0) == [Sense(2, (LEFT3,), pytest.approx(0.5 / 3))]
    assert rt.tail == () and rt.record.n_disagree == 1
    rt.handle(RequestSent(2), 2.0)
    rt.handle(UnitDone(1), 4.5)
    assert rt.poll(4.5) == [Halt("no unit available: waiting for a reply")]
    rt.handle(ReplyReceived(2, (FORWARD, STOP)), 5.0)
    assert rt.poll(5.0)[0] == Execute(2, FORWARD, 2, Role.GUARD)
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
