"""A worked round (a latency spike, a backup, a dropped unit), fed to the core by hand."""

import pytest
from helpers import STREAM_PRIOR, kinds, runtime

from livevln.core import (
    BudgetConfig,
    Execute,
    Halt,
    Phase,
    ReplyReceived,
    RequestSent,
    Runtime,
    Sense,
    Start,
    UnitDone,
    make_config,
)
from livevln.core.events import Role
from livevln.core.units import FORWARD, LEFT, RIGHT, Kind


def _worked_round_until_the_spike(**overrides: object) -> Runtime:
    """The worked round of DESIGN.md (section 3) up to round 2's request (sent at 1.66 s),
    which a 1.5 s latency spike makes late."""
    rt = runtime("livevln", budget=BudgetConfig(delta_s=0.2), **overrides)
    rt.handle(Start(), 0.0)
    (sense,) = rt.poll(0.0)
    assert sense == Sense(0, (), 0.0)  # the bootstrap round: nothing pending
    rt.handle(RequestSent(0), 0.0)

    rt.handle(ReplyReceived(0, (FORWARD, FORWARD, LEFT, FORWARD)), 0.52)
    cmds = rt.poll(0.52)
    assert kinds(cmds) == ["Execute", "Sense"]
    assert cmds[0] == Execute(0, FORWARD, 0, Role.GUARD)
    assert cmds[1] == Sense(1, (FORWARD,), 0.0)  # pending = the whole new guard
    assert rt.budget.psi() == pytest.approx(0.72)
    assert rt.queue == () and rt.tail == (FORWARD, LEFT, FORWARD)  # guard is one unit
    rt.handle(RequestSent(1), 0.52)

    assert rt.committed == ()  # nothing sure to follow the running guard yet
    rt.handle(ReplyReceived(1, (FORWARD, LEFT, FORWARD, FORWARD)), 1.04)
    assert rt.poll(1.04) == []  # held until the guard ends
    assert rt.committed == (FORWARD,)  # but its guard is decided: a controller may plan on it
    rt.handle(UnitDone(0), 1.66)
    cmds = rt.poll(1.66)
    assert cmds == [Execute(1, FORWARD, 1, Role.GUARD), Sense(2, (FORWARD,), 0.0)]
    assert rt.tail == (LEFT, FORWARD, FORWARD)
    rt.handle(RequestSent(2), 1.66)
    return rt


def test_worked_round_with_a_latency_spike_the_backup_would_not_cover() -> None:
    """The paper's rule: at the guard's end (2.80 s) round 2's request is 1.14 s old, later
    than the longest plausible latency (0.52 s seen + delta 0.2 s), so no backup covers the
    overrun: HALT until the reply, which has nothing to drop."""
    rt = _worked_round_until_the_spike()
    rt.handle(UnitDone(1), 2.80)
    assert rt.poll(2.80) == [Halt("no unit available: waiting for a reply")]
    assert rt.tail == (LEFT, FORWARD, FORWARD)
    rt.handle(ReplyReceived(2, (LEFT, FORWARD, FORWARD, RIGHT)), 3.16)
    assert rt.poll(3.16)[0] == Execute(2, LEFT, 2, Role.GUARD)
    r2 = rt.record.rounds[2]
    assert r2.dropped_steps == 0 and r2.l_gap == pytest.approx(0.36)
    assert rt.record.t_wait == pytest.approx(0.52 + 0.36)


def test_worked_round_with_a_latency_spike_and_a_backup() -> None:
    """The same spike for a runtime that backs up whatever the reply's lateness (the worked
    round of DESIGN.md; ``backup_while_due`` off, as livevln-adaptive)."""
    rt = _worked_round_until_the_spike(backup_while_due=False)
    # A 1.5 s spike: the guard ends first, so the first unit of the tail runs as a backup.
    rt.handle(UnitDone(1), 2.80)
    assert rt.poll(2.80) == [Execute(2, LEFT, 1, Role.BACKUP)]
    assert rt.phase is Phase.BACKUP
    rt.handle(ReplyReceived(2, (LEFT, FORWARD, FORWARD, RIGHT)), 3.16)
    assert rt.poll(3.16) == []
    rt.handle(UnitDone(2), 3.94)
    cmds = rt.poll(3.94)
    # The reply's first unit was for the slot the backup filled: dropped, agreement recorded.
    assert cmds[0] == Execute(3, FORWARD, 2, Role.GUARD)
    assert rt.tail == (FORWARD, RIGHT)
    r0, r1, r2 = rt.record.rounds[:3]
    assert r0.l_gap == pytest.approx(0.52) and r0.t_empty == 0.0
    assert r1.l_gap == 0.0 and r1.t_empty == r1.t_issue == 1.66
    assert r1.t_done == 3.94  # its tail unit ran as the backup, so the round ends there
    assert r2.dropped_steps == 1 and r2.agreed is True and r2.l_gap == 0.0
    assert rt.record.t_wait == pytest.approx(0.52)  # only the bootstrap gap
    assert rt.executed == (FORWARD, FORWARD, LEFT, FORWARD)


def test_a_backup_that_fails_validation_becomes_a_halt() -> None:
    rt = Runtime(make_config("livevln", "streamvln", STREAM_PRIOR),
                 backup_check=lambda unit: unit.kind is not Kind.TURN_LEFT)
    rt.handle(Start(), 0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, LEFT, FORWARD)), 0.5)
    rt.poll(0.5)
    rt.handle(RequestSent(1), 0.5)
    rt.handle(UnitDone(0), 1.64)  # miss: the backup would be LEFT, which the check refuses
    assert rt.poll(1.64) == [Halt("no unit available: waiting for a reply")]
    assert rt.phase is Phase.WAITING and rt.record.n_miss == 1
    rt.handle(ReplyReceived(1, (RIGHT, FORWARD)), 2.0)
    assert rt.poll(2.0)[0] == Execute(1, RIGHT, 1, Role.GUARD)
    assert rt.record.rounds[1].l_gap == pytest.approx(2.0 - 1.64)
