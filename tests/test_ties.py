"""A reply that arrives exactly as the guard ends is not a miss (l_SI <= T_guard), in both
drivers."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.timemodel.profile import Profile, parse_profile
from livevln.core import RequestSent, Runtime, make_config
from livevln.core.config import BudgetConfig, DurationPrior
from livevln.core.events import Role
from livevln.core.units import FORWARD, STOP, ActionUnit
from livevln.drivers.eventlog import EventLog
from livevln.drivers.realtime import RealtimeDriver, _Done, _Replied, _Sent, arrival_order
from livevln.eval.runner import episodes_for, run_episode
from livevln.ports.navigator import NavReply, NavRequest


def _constant(latency_s: float, unit_s: float = 1.0) -> Profile:
    """Every primitive takes ``unit_s``; sense-and-inference takes exactly ``latency_s``."""
    return parse_profile({
        "name": "constant", "navigator": "streamvln",
        "sense": {"distribution": "constant", "median_s": 0.0},
        "inference": {"distribution": "constant", "median_s": latency_s},
        "units": {"forward": {"per_step_s": unit_s}, "turn": {"per_step_s": unit_s}},
    })


@pytest.mark.parametrize(("variant", "latency_s", "overrides"), [
    # delta 0: psi = 1.0 s, so the guard is one 1.0 s unit and the reply lands on its end.
    ("livevln", 1.0, {"budget": BudgetConfig(delta_s=0.0)}),
    # StreamVLN's fixed two-unit guard: 2.0 s of cover for a 2.0 s pass.
    ("livevln-fixed", 2.0, {}),
])
def test_a_tie_is_a_seamless_handoff(variant: str, latency_s: float,
                                     overrides: dict[str, object]) -> None:
    profile = _constant(latency_s)
    for episode in episodes_for(profile, 10, 0):
        metrics = run_episode(variant, profile, episode, 0, **overrides).metrics
        assert metrics["n_miss"] == 0 and metrics["n_backup"] == 0
        assert metrics["t_wait_after_boot"] == 0.0


def test_a_reply_later_than_the_guard_is_still_a_miss() -> None:
    """The tie rule is not a tolerance that hides real misses: 1 ms late is late."""
    profile = _constant(2.001)
    metrics = run_episode("livevln-fixed", profile, episodes_for(profile, 1, 0)[0], 0).metrics
    assert metrics["n_miss"] > 0


def test_the_realtime_driver_applies_queued_events_in_stamp_order() -> None:
    """Threads may queue a unit's end before a reply stamped at the same moment: the reply is
    applied first; a send stays before its reply."""
    reply = _Replied(NavReply(3, (FORWARD,), True, ""), 2.0)
    done, sent = _Done(7, 2.0), _Sent(3, 2.0)
    assert arrival_order([done, reply, sent]) == [sent, reply, done]
    earlier_done = _Done(7, 1.5)
    assert arrival_order([reply, earlier_done]) == [earlier_done, reply]


class _Clock:
    """A clock that stands still until the test moves it."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_the_realtime_driver_applies_a_reply_stamped_with_the_units_end_first(
        tmp_path: Path) -> None:
    """Round 1's reply and unit 0's end are stamped at the same moment, but the threads queue
    the end first, while the core's thread is busy: the reply must still win (no miss)."""
    clock = _Clock()
    core_busy, unit_returned, reply_queued, release = (threading.Event() for _ in range(4))

    class Robot(RouteRobot):
        def execute(self, unit: ActionUnit) -> None:
            super().execute(unit)
            if len(self.executed) == 1:
                core_busy.wait(5)  # the core's thread is held (below) before the unit ends
                clock.t = 1.0  # the first unit ends at t = 1.0 ...
                unit_returned.set()

    class Navigator(RouteNavigator):
        def infer(self, request: NavRequest) -> NavReply:
            reply = super().infer(request)
            if request.round == 1:
                unit_returned.wait(5)  # ... and round 1's reply is stamped at 1.0 too,
                time.sleep(0.05)  # but queued after the unit's end
                reply_queued.set()
            return reply

    class BusyLog(EventLog):
        def event(self, t: float, event: object) -> None:
            if isinstance(event, RequestSent) and event.round == 1:
                core_busy.set()
                release.wait(5)  # the core's thread is busy while both arrive
            super().event(t, event)

    route = (FORWARD, FORWARD, FORWARD, STOP)
    runtime = Runtime(make_config("livevln-fixed", "streamvln",
                                  DurationPrior(forward_per_step_s=1.0, turn_per_step_s=1.0),
                                  guard_units=1))
    driver = RealtimeDriver(runtime, Navigator(route, 4), Robot(), clock=clock,
                            log=BusyLog(tmp_path / "ep.jsonl"))

    def unblock() -> None:
        # Free the core's thread only once the reply is queued (the unit's end came first).
        reply_queued.wait(5)
        deadline = time.monotonic() + 5
        while (not any(isinstance(i, _Replied) for i in list(driver._events.queue))
               and time.monotonic() < deadline):
            time.sleep(0.005)
        release.set()

    threading.Thread(target=unblock, daemon=True).start()
    record = driver.run()
    assert reply_queued.is_set() and release.is_set() and unit_returned.is_set()
    assert record.rounds[1].t_recv == record.units[0].t_done == 1.0
    # At that boundary the reply won: round 1's guard ran next, not a backup. (Later boundaries
    # race on the frozen clock and are not what this test is about.)
    second = record.units[1]
    assert second.role is Role.GUARD and second.source_round == 1
    assert record.rounds[1].l_gap == 0.0
