"""Bad replies in virtual time: a miss means backup then HALT, never a random action."""

from __future__ import annotations

from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.timemodel import load_profile
from livevln.core import Runtime, make_config
from livevln.core.events import End, Execute, Halt, Outcome, Role
from livevln.core.metrics import continuity_metrics
from livevln.core.variants import PRESETS
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.routes import generate_route
from livevln.ports.navigator import NavReply, NavRequest

EPISODE = generate_route(0, 1, PRESETS["navida"])


class Flaky:
    """The route navigator, but rounds in ``bad`` or from ``after`` on get unreadable answers."""

    def __init__(self, bad: set[int] | None = None, after: int | None = None) -> None:
        self.inner = RouteNavigator(EPISODE.units, PRESETS["navida"].horizon)
        self.bad, self.after = bad or set(), after

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, request: NavRequest) -> NavReply:
        if request.round in self.bad or (self.after is not None and request.round >= self.after):
            return NavReply(request.round, (), readable=False, text="<garbage>")
        return self.inner.infer(request)


def _drive(variant: str, navigator: Flaky) -> tuple[VirtualDriver, RouteRobot]:
    profile = load_profile("navida-g1")
    runtime = Runtime(make_config(variant, "navida", profile.duration_prior()))
    robot = RouteRobot()
    driver = VirtualDriver(runtime, navigator, robot, profile.for_episode(0, 1))
    driver.run()
    return driver, robot


def test_an_unreadable_reply_is_a_miss_then_the_episode_recovers() -> None:
    driver, robot = _drive("livevln", Flaky(bad={2}))
    record = driver.runtime.record
    assert record.outcome is Outcome.STOPPED
    assert record.rounds[2].failed == "unreadable answer: <garbage>"
    assert robot.executed == [p for p in EPISODE.primitives if not p.is_stop]  # nothing invented
    assert continuity_metrics(record)["t_episode"] > 0


def test_persistent_garbage_ends_in_error_with_the_robot_halted() -> None:
    driver, robot = _drive("livevln", Flaky(after=3))
    record = driver.runtime.record
    assert record.outcome is Outcome.ERROR
    assert "3 rounds in a row failed" in record.reason
    commands = [c for _, c in driver.trace.commands]
    assert isinstance(commands[-1], End) and isinstance(commands[-2], Halt)
    backups = [c for c in commands if isinstance(c, Execute) and c.role is Role.BACKUP]
    # Backup units of one old tail, whole as its reply gave them, bounded by the cap, then HALT.
    assert 1 <= len(backups) <= driver.runtime.config.max_backups
    tail_round = backups[0].source_round
    assert {c.source_round for c in backups} == {tail_round}
    reply = [c.unit for c in commands if isinstance(c, Execute) and c.source_round == tail_round]
    assert all(c.unit in reply for c in backups)
    assert robot.halts >= 1
    assert set(robot.executed) <= set(EPISODE.primitives)
