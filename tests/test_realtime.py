"""The real-time driver: the same core, the same decisions as virtual time, a halted robot."""

from __future__ import annotations

import dataclasses
import random
import threading
import time
from typing import Any

import pytest
from helpers import assert_lines_are_final

from livevln.adapters.navigators.delayed import DelayedNavigator
from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.timemodel import load_profile
from livevln.adapters.timemodel.profile import Distribution
from livevln.core import Runtime, make_config
from livevln.core.budget import LatencyBudget
from livevln.core.events import Execute, Outcome, Sense
from livevln.core.metrics import continuity_metrics
from livevln.core.variants import PRESETS
from livevln.drivers.eventlog import EventLog, read_log, record_from_log
from livevln.drivers.realtime import RealtimeDriver
from livevln.drivers.virtual import VirtualDriver
from livevln.eval.routes import generate_route

SCALE = 0.05  # a ~30 s episode in ~1.5 s


def _steady(name: str = "navida-g1"):
    """A profile with constant times, so that both drivers must take the same decisions: the
    budget (0.25 s + 0.2 s margin) sits half a second away from any unit's duration (>= 1 s),
    so thread wake-up delays on a busy machine cannot tip a guard-sizing decision."""
    base = load_profile(name)
    const = Distribution("constant", 0.0)
    return dataclasses.replace(base, sense=Distribution("constant", 0.05), network=const,
                               inference=Distribution("constant", 0.2), per_frame_s=0.0,
                               relative_noise=0.0)


def _decisions(commands: list[object]) -> list[tuple[object, ...]]:
    out: list[tuple[object, ...]] = []
    for c in commands:
        if isinstance(c, Execute):
            out.append(("execute", c.seq, c.unit, c.role))
        elif isinstance(c, Sense):
            out.append(("sense", c.round, c.pending))
    return out


class Recording:
    """Wraps a runtime's poll to keep the commands it returned (what the driver acted on)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime, self.commands = runtime, []
        original = runtime.poll

        def poll(now: float) -> list[object]:
            out = original(now)
            self.commands.extend(out)
            return out

        runtime.poll = poll  # type: ignore[method-assign]


@pytest.mark.parametrize("variant", ["blocking", "livevln"])
def test_both_drivers_take_the_same_decisions_on_a_scripted_input(variant: str) -> None:
    profile = _steady()
    episode = generate_route(0, 1, PRESETS["navida"])
    virtual = Recording(Runtime(make_config(variant, "navida", profile.duration_prior())))
    VirtualDriver(virtual.runtime, RouteNavigator(episode.units, 3), RouteRobot(),
                  profile.for_episode(0, 1)).run()
    real = Recording(Runtime(make_config(variant, "navida", profile.duration_prior())))
    robot = RouteRobot()
    scale = 0.1
    RealtimeDriver(real.runtime,
                   DelayedNavigator(RouteNavigator(episode.units, 3), profile.for_episode(0, 1),
                                    scale),
                   TimedRobot(robot, profile.for_episode(0, 1), scale), time_scale=scale).run()
    assert _decisions(real.commands) == _decisions(virtual.commands)
    assert robot.executed == [p for p in episode.primitives if not p.is_stop]
    rm, vm = continuity_metrics(real.runtime.record), continuity_metrics(virtual.runtime.record)
    # Same decisions; the clock only adds thread wake-up delays (loose: a loaded 2-core box).
    assert rm["t_episode"] == pytest.approx(vm["t_episode"], rel=0.1)
    assert rm["t_episode"] == pytest.approx(rm["t_execution"] + rm["t_wait"], abs=1e-6)


def test_event_log_is_complete_and_a_cut_log_still_reads(tmp_path) -> None:
    profile = _steady()
    episode = generate_route(0, 2, PRESETS["navida"])
    log = EventLog(tmp_path / "ep.jsonl", {"runtime": "livevln", "profile": profile.name})
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    driver = RealtimeDriver(runtime, DelayedNavigator(RouteNavigator(episode.units, 3),
                                                      profile.for_episode(0, 2), SCALE),
                            TimedRobot(RouteRobot(), profile.for_episode(0, 2), SCALE),
                            time_scale=SCALE, log=log)
    record = driver.run()
    log.close(record)
    contents = read_log(tmp_path / "ep.jsonl")
    assert sorted(r["round"] for r in contents.rounds) == [r.round for r in record.rounds]
    assert len(contents.units) == len(record.units)  # the final STOP too
    assert contents.summary is not None and not contents.truncated
    # Under LiveVLN a newer round exists while the guard still runs: its line must wait.
    assert_lines_are_final(contents, record)
    assert continuity_metrics(record_from_log(contents)) == continuity_metrics(record)
    # Cut the file in the middle of a line, as a killed process would leave it.
    lines = (tmp_path / "ep.jsonl").read_text().splitlines(keepends=True)
    keep = len(lines) // 2
    half_line = lines[keep][: len(lines[keep]) // 2]
    (tmp_path / "cut.jsonl").write_text("".join(lines[:keep]) + half_line)
    cut = read_log(tmp_path / "cut.jsonl")
    assert cut.truncated and cut.summary is None
    assert_lines_are_final(cut, record)
    rebuilt = record_from_log(cut)
    assert rebuilt.outcome is Outcome.ERROR and 0 < len(rebuilt.rounds) < len(record.rounds)
    m = continuity_metrics(rebuilt)
    assert m["t_episode"] == pytest.approx(m["t_execution"] + m["t_wait"], abs=1e-6)


class ExplodingRobot(RouteRobot):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def execute(self, unit) -> None:  # type: ignore[no-untyped-def]
        self.calls += 1
        if self.calls == 3:
            raise OSError("motor driver fault")
        super().execute(unit)


def test_a_robot_fault_ends_the_episode_with_the_robot_halted() -> None:
    profile = _steady()
    episode = generate_route(0, 3, PRESETS["navida"])
    robot = TimedRobot(ExplodingRobot(), profile.for_episode(0, 3), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    record = RealtimeDriver(runtime, RouteNavigator(episode.units, 3), robot,
                            time_scale=SCALE).run()
    assert record.outcome is Outcome.ERROR and "motor driver fault" in record.reason
    assert robot.halts >= 1 and not robot.moving


class BlindRobot(RouteRobot):
    """Its camera fails on the third frame (a 500 from the motion API, a bad JPEG)."""

    def __init__(self) -> None:
        super().__init__()
        self.frames = 0

    def sense(self, in_progress=None):  # type: ignore[no-untyped-def]
        self.frames += 1
        if self.frames == 3:
            raise OSError("camera: HTTP 500")
        return super().sense(in_progress)


def test_a_sensing_fault_ends_the_episode_instead_of_hanging_it() -> None:
    profile = _steady()
    episode = generate_route(0, 3, PRESETS["navida"])
    robot = TimedRobot(BlindRobot(), profile.for_episode(0, 3), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    result: dict[str, object] = {}
    worker = threading.Thread(target=lambda: result.update(record=RealtimeDriver(
        runtime, RouteNavigator(episode.units, 3), robot, time_scale=SCALE).run()), daemon=True)
    worker.start()
    worker.join(timeout=20)
    assert not worker.is_alive(), "the driver hung after the camera failed"
    record = result["record"]
    assert record.outcome is Outcome.ERROR  # type: ignore[attr-defined]
    assert "sensing failed: OSError: camera: HTTP 500" in record.reason  # type: ignore[attr-defined]
    assert robot.halts >= 1 and not robot.moving


def test_an_interrupt_halts_the_robot_first() -> None:
    profile = _steady()
    episode = generate_route(0, 4, PRESETS["navida"], "r2r")
    inner = RouteRobot()
    robot = TimedRobot(inner, profile.for_episode(0, 4), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    driver = RealtimeDriver(runtime, RouteNavigator(episode.units, 3), robot, time_scale=SCALE)
    main = threading.main_thread()
    assert threading.current_thread() is main
    import _thread

    timer = threading.Timer(0.5, _thread.interrupt_main)
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        driver.run()
    assert runtime.record.outcome is Outcome.ERROR
    assert "interrupted" in runtime.record.reason
    time.sleep(0.05)
    assert not robot.moving and robot.halts >= 1


# ---- robot faults on the core's thread and in the halt: the episode ends, nothing starts -----


class CommitFailingRobot(TimedRobot):
    """Plans across units (CommitAware); the third ``commit`` fails (its odometry read, say).
    Keeps when each unit started, and when the fault came."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.commits = 0
        self.starts: list[float] = []
        self.fault_at: float | None = None

    def commit(self, units) -> None:  # type: ignore[no-untyped-def]
        self.commits += 1
        if self.commits == 3:
            self.fault_at = time.monotonic()
            raise OSError("odometry stale")

    def execute(self, unit) -> None:  # type: ignore[no-untyped-def]
        self.starts.append(time.monotonic())
        super().execute(unit)


def _run_bounded(driver: RealtimeDriver, timeout: float = 20.0):  # type: ignore[no-untyped-def]
    result: dict[str, object] = {}
    worker = threading.Thread(target=lambda: result.update(record=driver.run()), daemon=True)
    worker.start()
    worker.join(timeout=timeout)
    assert not worker.is_alive(), "the driver hung"
    return result["record"]


def test_a_fault_while_committing_ends_the_episode_and_starts_nothing_more() -> None:
    profile = _steady()
    episode = generate_route(0, 3, PRESETS["navida"])
    robot = CommitFailingRobot(RouteRobot(), profile.for_episode(0, 3), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    driver = RealtimeDriver(runtime, RouteNavigator(episode.units, 3), robot, time_scale=SCALE)
    record = _run_bounded(driver)
    assert record.outcome is Outcome.ERROR
    assert "robot fault: OSError: odometry stale" in record.reason
    assert robot.fault_at is not None
    assert all(t < robot.fault_at for t in robot.starts)  # no unit began after the fault
    assert robot.halts >= 1 and not robot.moving


class StuckBrakesRobot(TimedRobot):
    """Its halt never works (the stop endpoint is gone)."""

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.halt_calls = 0

    def halt(self) -> None:
        self.halt_calls += 1
        super().halt()
        raise OSError("POST /stop: refused")


def test_a_halt_that_fails_ends_the_episode_once_and_is_reported() -> None:
    profile = _steady()
    episode = generate_route(0, 3, PRESETS["navida"])
    robot = StuckBrakesRobot(ExplodingRobot(), profile.for_episode(0, 3), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    driver = RealtimeDriver(runtime, RouteNavigator(episode.units, 3), robot, time_scale=SCALE)
    record = _run_bounded(driver)
    assert record.outcome is Outcome.ERROR and "motor driver fault" in record.reason
    assert driver.halt_failures and all("POST /stop: refused" in f
                                        for f in driver.halt_failures)
    assert robot.halt_calls <= 4  # the fault's halt, End's, and the final ones: no cascade


class ResetFailingRobot(RouteRobot):
    def reset(self) -> None:
        raise OSError("GET /pose: refused")


def test_a_reset_that_fails_ends_the_episode_before_it_starts() -> None:
    profile = _steady()
    episode = generate_route(0, 3, PRESETS["navida"])
    robot = TimedRobot(ResetFailingRobot(), profile.for_episode(0, 3), SCALE)
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    record = _run_bounded(RealtimeDriver(runtime, RouteNavigator(episode.units, 3), robot,
                                         time_scale=SCALE))
    assert record.outcome is Outcome.ERROR
    assert record.reason == "robot fault: reset failed: OSError: GET /pose: refused"
    assert robot.halts >= 1 and not record.units


class StallOnce:
    """A steady profile's timing whose ``stall``-th inference (from 0) takes ``stall_s``: one
    request lost in a WAN's tail, which a hedge from a fresh observation escapes."""

    def __init__(self, timing: Any, stall: int, stall_s: float) -> None:
        self.timing, self.stall, self.stall_s = timing, stall, stall_s
        self.calls = 0
        self._lock = threading.Lock()

    def sense_s(self) -> float:
        return float(self.timing.sense_s())

    def inference_s(self, *, frames: int, units: int, t: float, steps: int = 0) -> float:
        with self._lock:
            index, self.calls = self.calls, self.calls + 1
        if index == self.stall:
            return self.stall_s
        return float(self.timing.inference_s(frames=frames, units=units, t=t, steps=steps))

    def unit_s(self, unit: Any) -> float:
        return float(self.timing.unit_s(unit))

    def duration_prior(self) -> Any:
        return self.timing.duration_prior()


class OneAtATime:
    """A navigator that answers one request at a time (it does not say ``concurrent``)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def reset(self) -> None:
        self.inner.reset()

    def infer(self, request: Any) -> Any:
        return self.inner.infer(request)


def _session_budget() -> LatencyBudget:
    """livevln-adaptive's budget after a session of 0.2-0.6 s latencies: confident, its 85%
    quantile well above the steady profile's 0.25 s, so only the stalled request is hedged."""
    budget = LatencyBudget(make_config("livevln-adaptive", "navida").budget)
    rng = random.Random(0)
    for _ in range(60):
        budget.update(rng.uniform(0.2, 0.6), rng.randint(1, 4), 0.0)
    assert budget.confident
    return budget


def test_a_hedge_on_a_concurrent_navigator_escapes_a_stalled_request() -> None:
    """The same episode with one request stalled 6 s, hedged (two inference threads) and on a
    navigator that answers one request at a time (hedges off): the hedge's reply is used, the
    robot runs the whole route, and it waits less than without the hedge."""
    profile = _steady()
    episode = generate_route(0, 1, PRESETS["navida"])
    scale = 0.1
    waits = {}
    for concurrent in (True, False):
        timing = StallOnce(profile.for_episode(0, 1), stall=4, stall_s=6.0)
        inner = RouteNavigator(episode.units, 3)
        navigator: Any = DelayedNavigator(inner if concurrent else OneAtATime(inner), timing,
                                          scale)
        robot = RouteRobot()
        runtime = Runtime(make_config("livevln-adaptive", "navida", profile.duration_prior()),
                          budget=_session_budget())
        driver = RealtimeDriver(runtime, navigator, TimedRobot(robot, timing, scale),
                                time_scale=scale)
        assert runtime.config.hedge is concurrent
        record = _run_bounded(driver)
        assert record.outcome is Outcome.STOPPED
        assert robot.executed == [p for p in episode.primitives if not p.is_stop]
        hedges = [r for r in record.rounds if r.hedge_of is not None]
        if concurrent:
            stalled = record.rounds[4]
            (hedge,) = [r for r in hedges if r.hedge_of == stalled.round]
            assert hedge.applied and not stalled.applied
            assert stalled.t_recv is None or stalled.t_recv > (hedge.t_recv or 0.0)
        else:
            assert hedges == []
        waits[concurrent] = continuity_metrics(record)["t_wait_after_boot"]
    assert waits[True] < waits[False]


def test_a_unit_the_robot_began_after_its_execute_counts_the_hop_as_waiting() -> None:
    """``UnitStarted``: the robot got the unit later than the core issued it; the core moves
    the unit's (and its round's) issue there and counts the hop as waiting."""
    from helpers import runtime as make_runtime

    from livevln.core.events import ReplyReceived, RequestSent, Start, UnitDone, UnitStarted
    from livevln.core.units import FORWARD

    rt = make_runtime("blocking")
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    rt.handle(RequestSent(0), 0.1)
    rt.handle(ReplyReceived(0, (FORWARD, FORWARD)), 1.0)
    rt.poll(1.0)
    assert rt.record.t_wait == pytest.approx(1.0)
    rt.handle(UnitStarted(0), 1.002)
    rt.handle(UnitDone(0), 2.0)
    unit, first = rt.record.units[0], rt.record.rounds[0]
    assert unit.t_issue == first.t_issue == pytest.approx(1.002)
    assert rt.record.t_wait == pytest.approx(1.002)
    assert first.l_gap == pytest.approx(1.002)
    rt.poll(2.0)
    rt.handle(UnitStarted(1), 2.0)  # at its Execute: nothing held
    rt.handle(UnitDone(1), 3.0)
    assert rt.record.units[1].t_issue == pytest.approx(2.0)
    assert rt.record.t_wait == pytest.approx(1.002)


def test_real_time_t_wait_holds_the_drivers_own_dispatch() -> None:
    """Each unit is issued when the robot's execute() is entered, not when the core's
    Execute went to the execution thread: the hop between is waiting. Orderings only (a
    loaded 2-core machine delays threads)."""
    profile = _steady()
    episode = generate_route(0, 1, PRESETS["navida"])
    runtime = Runtime(make_config("livevln", "navida", profile.duration_prior()))
    issued: dict[int, float] = {}
    original = runtime.poll

    def poll(now: float) -> list[object]:
        out = original(now)
        issued.update((c.seq, now) for c in out if isinstance(c, Execute))
        return out

    runtime.poll = poll  # type: ignore[method-assign]
    entered: list[float] = []

    class Stamped(TimedRobot):
        def execute(self, unit) -> None:  # type: ignore[no-untyped-def]
            entered.append(driver.now())
            super().execute(unit)

    scale = 0.2
    driver = RealtimeDriver(
        runtime, DelayedNavigator(RouteNavigator(episode.units, 3), profile.for_episode(0, 1),
                                  scale),
        Stamped(RouteRobot(), profile.for_episode(0, 1), scale), time_scale=scale)
    record = driver.run()
    moving = [u for u in record.units if not u.unit.is_stop]
    assert len(moving) == len(entered) > 3
    hops = [u.t_issue - issued[u.seq] for u in moving]
    assert min(hops) > 0  # the Execute reaches the robot after the core issued it
    for u, t in zip(moving, entered, strict=True):
        assert u.t_issue <= t  # stamped just before execute() is entered
    m = continuity_metrics(record)
    assert m["t_episode"] == pytest.approx(m["t_execution"] + m["t_wait"], abs=1e-6)
    assert m["t_wait"] >= sum(hops)
