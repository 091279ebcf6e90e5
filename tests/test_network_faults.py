"""Network faults between the real-time driver and ``livevln serve``, through a fault proxy.

A real server process, the real driver, ``RemoteNavigator`` and the simulated robot in real
time (x0.1); the proxy (tests/faultproxy.py) delays, jitters, blacks out, cuts and refuses.
Every episode must keep the safety properties (``assert_safe``) whatever the fault: each unit
the core issued reached the robot once, in order, and nothing else did; no unit of a failed
round ran; after a HALT the robot stayed still until a new reply was applied; after the end
nothing started and the robot was left halted. The episode either resumes after the fault or
ends in ``error`` with the reason. Times are asserted as orderings, with generous tolerances.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

pytest.importorskip("mujoco")

from faultproxy import FaultProxy

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.robots.sim import SimRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.timemodel import load_profile
from livevln.adapters.transport.protocol import Reset
from livevln.cli.deploy import start_server_process
from livevln.core import Runtime
from livevln.core.events import End, Execute, Halt, Outcome, Role, Sense
from livevln.core.records import EpisodeRecord
from livevln.core.units import ActionUnit
from livevln.deploy.client import episode_runtime
from livevln.drivers.realtime import RealtimeDriver
from livevln.eval.world_runner import WorldCache, WorldConfig, episode_seed
from livevln.motion.chain import MotionMode
from livevln.ports.navigator import supports_prefix
from livevln.ports.robot import InProgress
from livevln.world.episodes import load_episodes, to_vlnce

SCALE = 0.1  # a ~30 s episode in ~3 s of wall time
PROFILE = load_profile("navida-g1")
EPISODE = load_episodes("val_unseen")[0]
SLACK_S = 0.5  # profile seconds: thread wake-ups on a loaded 2-core machine (0.05 s of wall)


# ---- the proxy itself ----------------------------------------------------------------------


@pytest.fixture
def echo() -> Iterator[int]:
    """A TCP echo server on loopback; yields its port."""
    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            threading.Thread(target=pump, args=(conn,), daemon=True).start()

    def pump(conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):  # the proxy resets it at the end
            while data := conn.recv(65536):
                conn.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    yield server.getsockname()[1]
    server.shutdown(socket.SHUT_RDWR)
    server.close()


def _recv_exactly(conn: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = conn.recv(65536)
        if not chunk:
            raise EOFError
        data += chunk
    return data


def test_the_proxy_delays_keeps_order_limits_drops_refuses_and_resets(echo: int) -> None:
    with FaultProxy(echo, seed=7) as proxy, \
            socket.create_connection(("127.0.0.1", proxy.port), timeout=5) as conn:
        started = time.monotonic()
        conn.sendall(b"ping")
        assert _recv_exactly(conn, 4) == b"ping"
        baseline = time.monotonic() - started
        proxy.set(up_delay_s=0.1, down_delay_s=0.05)
        started = time.monotonic()
        conn.sendall(b"ping")
        _recv_exactly(conn, 4)
        assert 0.15 <= time.monotonic() - started < 0.15 + baseline + 0.5
        # Jitter far above the gap between sends would reorder a naive proxy.
        proxy.set(delay_s=0.0, jitter_s=0.05)
        sent = [b"%05d" % i for i in range(200)]
        for message in sent:
            conn.sendall(message)
            time.sleep(0.0005)
        assert _recv_exactly(conn, 1000) == b"".join(sent)
        proxy.set(jitter_s=0.0, bytes_per_s=100_000)  # 20 kB each way: 0.2 s at the least
        started = time.monotonic()
        conn.sendall(bytes(20_000))
        assert _recv_exactly(conn, 20_000) == bytes(20_000)
        assert time.monotonic() - started >= 0.19
        proxy.clear()
        proxy.blackout(0.3)
        conn.sendall(b"lost")
        time.sleep(0.5)
        conn.sendall(b"kept")
        assert _recv_exactly(conn, 4) == b"kept" and proxy.stats.dropped["up"] == 4
        proxy.refuse(0.5)
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
        conn.sendall(b"open")  # a refusal leaves open connections alone
        assert _recv_exactly(conn, 4) == b"open"
        assert proxy.reset_all() == 1
        with pytest.raises(ConnectionResetError):
            conn.recv(16)
    assert proxy.stats.resets == 1


# ---- an episode through the proxy ----------------------------------------------------------


@dataclass(slots=True)
class Motion:
    """One ``execute`` call on the robot, in the driver's clock (profile seconds)."""

    unit: ActionUnit
    start: float
    end: float | None = None


class Witness:
    """Wraps the robot and writes down every call it got, stamped on the driver's clock."""

    def __init__(self, inner: TimedRobot) -> None:
        self.inner = inner
        self.clock: Callable[[], float] = time.monotonic
        self.motions: list[Motion] = []
        self.halts: list[float] = []
        self._started = threading.Condition()

    @property
    def moving(self) -> bool:
        return self.inner.moving

    def reset(self) -> None:
        self.inner.reset()

    def sense(self, in_progress: InProgress | None = None) -> Any:
        return self.inner.sense(in_progress)

    def execute(self, unit: ActionUnit) -> None:
        motion = Motion(unit, self.clock())
        with self._started:
            self.motions.append(motion)
            self._started.notify_all()
        try:
            self.inner.execute(unit)
        finally:
            motion.end = self.clock()

    def halt(self) -> None:
        self.halts.append(self.clock())
        self.inner.halt()

    def wait_units(self, n: int, timeout_s: float = 30.0) -> None:
        with self._started:
            if not self._started.wait_for(lambda: len(self.motions) >= n, timeout_s):
                raise AssertionError(f"the robot started {len(self.motions)} < {n} units")


@dataclass(slots=True)
class Run:
    record: EpisodeRecord
    commands: list[tuple[float, Any]]  # (core time, command), as the driver received them
    robot: Witness
    navigator: RemoteNavigator
    connection: list[tuple[str, str]] = field(default_factory=list)

    def executes(self) -> list[tuple[float, Execute]]:
        return [(t, c) for t, c in self.commands if isinstance(c, Execute)]

    def __str__(self) -> str:
        """The episode in a few lines, for assertion messages (printed by ``-s`` runs too)."""
        r = self.record
        lines = [f"{r.outcome} {r.reason!r} at {r.t_end:.1f}s: {len(r.rounds)} rounds, "
                 f"{r.n_miss} misses, {r.n_halt} halts, {self.navigator.reconnects} "
                 f"reconnects, connection {self.connection}"]
        for t, c in self.commands:
            if isinstance(c, Execute):
                lines.append(f"  {t:6.2f} execute #{c.seq} {c.unit} r{c.source_round} "
                             f"{c.role.value}")
            elif not isinstance(c, Sense):
                lines.append(f"  {t:6.2f} {c}")
        for x in r.rounds:
            lines.append(f"  r{x.round} sensed {x.t_sense:.2f} received "
                         + ("-" if x.t_recv is None else f"{x.t_recv:.2f}")
                         + ("" if x.psi is None else f" psi {x.psi:.2f}")
                         + f" guard {x.guard} tail {x.tail}" + (f" failed: {x.failed}"
                                                                if x.failed else ""))
        return "\n".join(lines)


@pytest.fixture(scope="module")
def cache() -> Iterator[WorldCache]:
    worlds = WorldCache(WorldConfig())
    yield worlds
    worlds.close()


@pytest.fixture(scope="module")
def server() -> Iterator[int]:
    """``livevln serve`` (oracle, navida-g1 model times x0.1) in its own process: its port."""
    proc, port = start_server_process("navida-g1", SCALE)
    yield port
    proc.terminate()
    proc.wait(timeout=10)


def drive(url: str, cache: WorldCache, fault: Callable[[Witness], None] | None = None,
          request_timeout_s: float = 5.0, margin_s: float | None = None) -> Run:
    """One real-time LiveVLN episode against ``url``; ``fault(robot)`` runs on its own thread
    meanwhile (it waits for the robot to get going, then breaks the network). ``margin_s``
    replaces the budget's safety margin (delta, 0.2 s)."""
    world = cache.world(EPISODE)
    world.reseed(episode_seed(0, 0))
    connection: list[tuple[str, str]] = []
    navigator = RemoteNavigator(RemoteConfig(url, request_timeout_s=request_timeout_s),
                                on_connection=lambda *change: connection.append(change))
    navigator.start_episode(Reset(instruction=EPISODE.instruction,
                                  episode=to_vlnce([EPISODE])["episodes"][0], seed=0, index=0))
    runtime = episode_runtime("livevln", PROFILE, MotionMode.DISCRETE, 500,
                              supports_prefix(navigator))
    if margin_s is not None:
        budget = dataclasses.replace(runtime.config.budget, delta_s=margin_s)
        runtime = Runtime(dataclasses.replace(runtime.config, budget=budget))
    robot = Witness(TimedRobot(SimRobot(world, EPISODE), PROFILE.for_episode(0, 0), SCALE))
    driver = RealtimeDriver(runtime, navigator, robot, time_scale=SCALE,
                            instruction=EPISODE.instruction)
    robot.clock = driver.now
    commands: list[tuple[float, Any]] = []
    poll = runtime.poll

    def recording_poll(now: float) -> list[Any]:
        out = poll(now)
        commands.extend((now, c) for c in out)
        return out

    runtime.poll = recording_poll  # type: ignore[method-assign]
    errors: list[BaseException] = []

    def script() -> None:
        try:
            assert fault is not None
            fault(robot)
        except BaseException as exc:  # surfaced on the test's thread below
            errors.append(exc)

    worker = threading.Thread(target=script, daemon=True) if fault else None
    if worker is not None:
        worker.start()
    try:
        record = driver.run()
    finally:
        navigator.close()
    if worker is not None:
        worker.join(timeout=30)
    if errors:
        raise errors[0]
    return Run(record, commands, robot, navigator, connection)


def assert_safe(run: Run) -> None:
    """The safety properties, whatever the fault was."""
    print(run)
    record, robot = run.record, run.robot
    executes = run.executes()
    # Each unit the core issued reached the robot once, in order; nothing else did.
    assert [m.unit for m in robot.motions] == [c.unit for _, c in executes]
    assert [c.seq for _, c in executes] == [u.seq for u in record.units if not u.unit.is_stop]
    # No unit of a failed round ran (a backup comes from the tail of an applied round).
    rounds = {r.round: r for r in record.rounds}
    for _, command in executes:
        source = rounds[command.source_round]
        assert source.failed is None and source.applied, f"ran a unit of {source}"
    # After a HALT nothing moves until a new reply is applied: the robot got the halt, no
    # motion was under way across it, and the next unit is the guard of a round answered
    # after it. At the end (a HALT, or the driver's halt after STOP) nothing starts.
    for i, (t_halt, command) in enumerate(run.commands):
        if not isinstance(command, Halt | End):
            continue
        assert any(abs(t - t_halt) <= SLACK_S for t in robot.halts), f"{command} not sent"
        for m in robot.motions:
            assert m.start <= t_halt + SLACK_S or not isinstance(command, End), m
            assert not (m.start < t_halt - SLACK_S and (m.end is None or m.end > t_halt + SLACK_S)
                        ), f"{m} ran across {command} at {t_halt:.2f}"
        later = [c for _, c in run.commands[i + 1:] if isinstance(c, Execute)]
        if later:
            assert later[0].role is Role.GUARD, f"{later[0]} after {command}"
            t_recv = rounds[later[0].source_round].t_recv
            assert t_recv is not None and t_recv >= t_halt
    # The end is the last command, after a HALT unless the navigator stopped; the robot was
    # halted after its last unit started, and is still.
    _, last = run.commands[-1]
    assert isinstance(last, End) and last.outcome is record.outcome
    assert sum(isinstance(c, End) for _, c in run.commands) == 1
    if record.outcome is not Outcome.STOPPED:
        assert isinstance(run.commands[-2][1], Halt)
    assert robot.halts and robot.halts[-1] >= max((m.start for m in robot.motions), default=0)
    assert not robot.moving
    # The episode resumed (and stopped at its goal) or ended in error, saying why.
    assert record.outcome in (Outcome.STOPPED, Outcome.ERROR), record.outcome
    if record.outcome is Outcome.ERROR:
        assert "rounds in a row failed" in record.reason, record.reason


def _backup_then_halt(run: Run) -> bool:
    """A miss handled as the paper says: backup unit(s), then a HALT until the reply."""
    steps = [c.role.value if isinstance(c, Execute) else "halt" for _, c in run.commands
             if isinstance(c, Execute | Halt)]
    return ("backup", "halt") in itertools.pairwise(steps)


# ---- the faults ----------------------------------------------------------------------------


def test_jitter_small_against_the_guard_costs_no_miss(server: int, cache: WorldCache) -> None:
    with FaultProxy(server, seed=1) as proxy:
        proxy.set(delay_s=0.002, jitter_s=0.004)  # <= 0.12 s of profile time per round trip
        # A margin of 1 s over the latency estimate (0.2 s by default): the jitter, the
        # profile's own spread (one round late by 0.15 s at the default) and a loaded
        # machine's wake-ups (10 ms of wall time are 0.1 s here) all fit in it.
        run = drive(proxy.url, cache, margin_s=1.0)
    assert_safe(run)
    assert run.record.outcome is Outcome.STOPPED, run
    assert run.record.n_miss == 0 and run.record.n_halt == 0, run
    assert run.navigator.reconnects == 0 and not run.connection


def test_a_delay_past_the_guard_backs_up_then_halts_and_a_stall_past_the_deadline(
        server: int, cache: WorldCache) -> None:
    def fault(robot: Witness) -> None:
        robot.wait_units(2)
        proxy.set(delay_s=0.15)  # 3 s of profile time per round trip: past any guard
        time.sleep(1.5)
        proxy.clear()
        robot.wait_units(len(robot.motions) + 2)
        proxy.stall(1.5)  # past the 1 s deadline: the reply comes, late, for an old round

    with FaultProxy(server, seed=2) as proxy:
        run = drive(proxy.url, cache, fault, request_timeout_s=1.0)
    assert_safe(run)
    record = run.record
    assert record.outcome is Outcome.STOPPED, run
    assert record.n_miss >= 2 and record.n_halt >= 1 and _backup_then_halt(run), run
    # Late replies are applied (a reply may disagree with the backups run in its place:
    # then it is dropped and asked again); the one past its deadline never is.
    failed = [r for r in record.rounds if r.failed and "disagreed" not in r.failed]
    assert failed and all("deadline passed" in str(r.failed) and r.t_recv is None
                          for r in failed), run
    assert run.navigator.reconnects == 0 and run.connection[-1][0] == "back"


def test_a_five_second_blackout(server: int, cache: WorldCache) -> None:
    began: list[float] = []

    def fault(robot: Witness) -> None:
        robot.wait_units(2)
        began.append(robot.clock())
        proxy.blackout(5.0)

    with FaultProxy(server, seed=3) as proxy:
        run = drive(proxy.url, cache, fault, request_timeout_s=3.0)
    assert_safe(run)
    record = run.record
    failed = [r for r in record.rounds if r.failed and "disagreed" not in r.failed]
    assert failed and all("deadline passed" in str(r.failed) for r in failed), run
    assert proxy.stats.dropped["up"] > 0
    assert run.connection[0][0] == "lost" and "timeout" in run.connection[0][1]
    # The guard and the backups ran out during the blackout: halted, and still until its end.
    start, end = began[0], began[0] + 5.0 / SCALE
    halts = [t for t, c in run.commands if isinstance(c, Halt) and start <= t < end]
    assert halts, run
    assert not [m for m in run.robot.motions if halts[0] < m.start < end - SLACK_S], run
    if record.outcome is Outcome.STOPPED:  # resumed on the same connection
        assert run.connection[-1][0] == "back" and run.navigator.reconnects == 0, run


def test_cuts_and_a_refusing_server_reconnect_and_resume(server: int,
                                                         cache: WorldCache) -> None:
    def fault(robot: Witness) -> None:
        robot.wait_units(2)
        assert proxy.reset_all() == 1
        robot.wait_units(len(robot.motions) + 3)
        proxy.refuse(1.0)  # reconnects are refused for a second, with backoff
        assert proxy.reset_all() == 1

    with FaultProxy(server, seed=4) as proxy:
        run = drive(proxy.url, cache, fault)
    assert_safe(run)
    record = run.record
    assert record.outcome is Outcome.STOPPED
    assert run.navigator.reconnects == 2 and proxy.stats.resets == 2, run
    failed = [r.failed for r in record.rounds if r.failed and "disagreed" not in r.failed]
    assert failed and all("connection lost" in f or "unreachable" in f for f in failed), run
    assert any("refused" in f for f in run.navigator.failures)
    assert [state for state, _ in run.connection] == ["lost", "back", "lost", "back"]


def test_the_server_killed_behind_the_proxy_and_restarted(cache: WorldCache) -> None:
    proc, port = start_server_process("navida-g1", SCALE)
    restarted: list[Any] = []

    def fault(robot: Witness) -> None:
        robot.wait_units(2)
        proc.kill()
        proc.wait()
        time.sleep(0.5)
        restarted.append(start_server_process("navida-g1", SCALE, port=port)[0])

    try:
        with FaultProxy(port, seed=5) as proxy:
            proxy.set(delay_s=0.002, jitter_s=0.004)
            run = drive(proxy.url, cache, fault)
    finally:
        for p in [proc, *restarted]:
            p.terminate()
            p.wait(timeout=10)
    assert_safe(run)
    assert run.record.outcome is Outcome.STOPPED and run.navigator.reconnects >= 1, run
    assert proxy.stats.upstream_failed >= 1  # reconnects met the dead server: reset
    assert any("connection lost" in str(r.failed) for r in run.record.rounds), run


def test_a_reconnect_never_outlasts_the_calls_deadline() -> None:
    """A cut into a blackout: the next call reconnects (connect, hello, the episode's reset)
    within its own deadline, not within connect_timeout_s plus 10 s of reset."""
    from livevln.adapters.navigators.served import build_factory
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
    from livevln.ports.navigator import NavRequest, Observation

    preset, factory = build_factory("null", "navida")
    server = NavigatorServer(ServerConfig("null", preset, factory, port=0, inputs=("pose",)))
    with ServerThread(server) as running, FaultProxy(int(running.url.rsplit(":", 1)[1])) as proxy:
        nav = RemoteNavigator(RemoteConfig(proxy.url, request_timeout_s=1.0,
                                           connect_timeout_s=3.0))
        nav.connect()
        nav.start_episode(Reset(instruction="go"))

        def ask(i: int) -> tuple[float, bool]:
            request = NavRequest(i, Observation(i, 0.1 * i, {"pose": [0.0, 0.0, 0.0]}, 1), (),
                                 0.0, "go")
            started = time.monotonic()
            reply = nav.infer(request)
            return time.monotonic() - started, reply.readable

        assert ask(0)[1]
        proxy.reset_all()
        proxy.blackout(30.0)  # new connections open, and nothing gets through them
        took = [ask(i)[0] for i in (1, 2)]
        proxy.clear()
        nav.close()
    assert all(t < 1.0 + 0.5 for t in took), took  # the call's 1 s, with slack for a busy box
