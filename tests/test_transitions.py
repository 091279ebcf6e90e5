"""The phase table: every (phase, event) pair either lands in an allowed phase or is refused."""

from __future__ import annotations

from collections.abc import Callable

import helpers
import pytest
from helpers import runtime

from livevln.core import (
    Abort,
    ReplyFailed,
    ReplyReceived,
    ReplyStreamed,
    RequestSent,
    Runtime,
    Start,
    UnitDone,
)
from livevln.core.errors import LocalProtocolError
from livevln.core.runtime import TRANSITIONS, Phase
from livevln.core.units import FORWARD, LEFT


def _idle() -> Runtime:
    return runtime("livevln")


def _bootstrap() -> Runtime:
    rt = _idle()
    rt.handle(Start(), 0.0)
    return rt


def _running() -> Runtime:
    rt = _bootstrap()
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD, LEFT, FORWARD)), 0.5)
    return rt  # round 1 requested, not yet sent


def _backup() -> Runtime:
    rt = _running()
    # The guard ends early, before round 1 answered but while its reply is still due (0.6 s
    # old, due until 0.7 s): a backup covers the overrun.
    rt.handle(UnitDone(0), 1.1)
    return rt


def _waiting() -> Runtime:
    rt = runtime("blocking")
    rt.handle(Start(), 0.0)
    rt.handle(RequestSent(0), 0.0)
    rt.handle(ReplyReceived(0, (FORWARD,)), 0.5)
    rt.handle(UnitDone(0), 1.6)
    return rt  # round 1 requested, not yet sent


def _done() -> Runtime:
    rt = _bootstrap()
    rt.handle(Abort("operator"), 0.1)
    return rt


BUILDERS: dict[Phase, Callable[[], Runtime]] = {
    Phase.IDLE: _idle,
    Phase.BOOTSTRAP: _bootstrap,
    Phase.RUNNING: _running,
    Phase.BACKUP: _backup,
    Phase.WAITING: _waiting,
    Phase.DONE: _done,
}


def _event(kind: type, rt: Runtime) -> object:
    rnd = rt.in_flight if rt.in_flight is not None else 0
    if kind is Start:
        return Start()
    if kind is RequestSent:
        return RequestSent(rnd)
    if kind is ReplyReceived:
        return ReplyReceived(rnd, (FORWARD, LEFT))
    if kind is ReplyStreamed:
        return ReplyStreamed(rnd, (FORWARD,))
    if kind is ReplyFailed:
        return ReplyFailed(rnd, "garbage")
    if kind is UnitDone:
        return UnitDone(rt.executing if rt.executing is not None else 0)
    return Abort("test")


EVENT_TYPES = (Start, RequestSent, ReplyReceived, ReplyStreamed, ReplyFailed, UnitDone, Abort)


def test_every_phase_is_reachable() -> None:
    for phase, build in BUILDERS.items():
        assert build().phase is phase


@pytest.mark.parametrize("phase", list(Phase))
@pytest.mark.parametrize("kind", EVENT_TYPES, ids=lambda k: k.__name__)
def test_every_phase_event_pair(phase: Phase, kind: type) -> None:
    rt = BUILDERS[phase]()
    allowed = TRANSITIONS[phase].get(kind)
    event = _event(kind, rt)
    if (kind in (ReplyReceived, ReplyStreamed) and phase is not Phase.DONE
            and rt.in_flight is not None):
        rt.handle(RequestSent(rt.in_flight), 0.7)  # a reply is only legal once sent
    if allowed is None:
        with pytest.raises(LocalProtocolError) as err:
            rt.handle(event, 0.7)  # type: ignore[arg-type]
        assert str(err.value) == f"{kind.__name__} is not allowed in phase {phase.value}"
        assert rt.phase is phase  # a refused event changes nothing
    else:
        rt.handle(event, 0.7)  # type: ignore[arg-type]
        assert rt.phase in allowed


@pytest.mark.parametrize("phase", list(Phase))
def test_a_streamed_reply_to_a_runtime_that_uses_it_moves_as_the_table_says(
        phase: Phase, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(globals(), "runtime",
                        lambda name: helpers.runtime(name, use_streamed=True))
    rt = BUILDERS[phase]()
    allowed = TRANSITIONS[phase].get(ReplyStreamed)
    if phase is Phase.IDLE:
        assert allowed is None
        return
    assert allowed is not None
    if phase is not Phase.DONE and rt.in_flight is not None:
        rt.handle(RequestSent(rt.in_flight), 0.7)
    rt.handle(_event(ReplyStreamed, rt), 0.7)  # type: ignore[arg-type]
    assert rt.phase in allowed
    if phase in (Phase.BOOTSTRAP, Phase.WAITING):
        assert rt.phase is Phase.RUNNING  # standing still, it starts on the streamed unit


def test_event_contents_are_checked() -> None:
    rt = _running()
    with pytest.raises(LocalProtocolError, match="UnitDone for seq 7"):
        rt.handle(UnitDone(7), 1.0)
    with pytest.raises(LocalProtocolError, match="RequestSent for round 5"):
        rt.handle(RequestSent(5), 1.0)
    with pytest.raises(LocalProtocolError, match="before its RequestSent"):
        rt.handle(ReplyReceived(1, (FORWARD,)), 1.0)


def test_late_and_stale_replies_are_ignored_not_applied() -> None:
    rt = _running()
    rt.handle(ReplyReceived(0, (LEFT,)), 1.0)  # round 0 is no longer in flight
    assert rt.record.n_stale == 1
    assert rt.tail == (FORWARD, LEFT, FORWARD)
    done = _done()
    done.handle(ReplyReceived(0, (LEFT,)), 2.0)
    assert done.record.n_stale == 1 and done.phase is Phase.DONE
