"""Live status: the driver's snapshots, the one-line renderer, connection events, server logs."""

from __future__ import annotations

import dataclasses
import io
import itertools
import logging
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from helpers import runtime as make_runtime

from livevln.adapters.navigators.delayed import DelayedNavigator
from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.navigators.route import RouteNavigator
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.timemodel import load_profile
from livevln.adapters.transport.protocol import (
    Error,
    Hello,
    Infer,
    Ready,
    Reply,
    Reset,
    decode,
    encode,
)
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.cli.live import LiveStatus, live_line
from livevln.core import Runtime, make_config
from livevln.core.events import Outcome, ReplyReceived, RequestSent, Start, UnitDone
from livevln.core.records import EpisodeRecord
from livevln.core.units import ActionUnit, Kind
from livevln.core.variants import PRESETS
from livevln.drivers.realtime import RealtimeDriver
from livevln.drivers.status import Status, snapshot
from livevln.eval.routes import generate_route
from livevln.ports.navigator import NavReply, NavRequest, Observation

SCALE = 0.05
PROFILE = load_profile("navida-g1")
EPISODE = generate_route(0, 1, PRESETS["navida"])
F1 = ActionUnit(Kind.FORWARD, 1)


def _frames(output: str) -> list[str]:
    """What a terminal would show, piece by piece: every carriage return starts a new one."""
    return [piece.replace("\x1b[K", "") for line in output.split("\n")
            for piece in line.split("\r")]


# ---- the snapshot ------------------------------------------------------------------------


def test_snapshot_counts_the_open_wait_and_follows_the_core() -> None:
    rt = make_runtime("blocking")  # 1.14 s per forward step
    assert snapshot(rt, 0.0).phase == "idle" and snapshot(rt, 0.0).elapsed_s == 0.0
    rt.handle(Start(), 0.0)
    rt.poll(0.0)
    boot = snapshot(rt, 0.5, label="blocking ep 1/1")
    assert (boot.label, boot.phase, boot.round, boot.guard) == ("blocking ep 1/1", "bootstrap",
                                                                 0, 0)
    assert boot.t_wait_s == pytest.approx(0.5) and boot.idle  # the core has accrued nothing yet
    assert rt.record.t_wait == 0.0
    assert boot.at(0.75).t_wait_s == pytest.approx(0.75)  # an open wait keeps growing
    rt.handle(RequestSent(0), 0.1)
    rt.handle(ReplyReceived(0, (F1, F1)), 1.0)
    rt.poll(1.0)
    running = snapshot(rt, 1.5)
    assert (running.phase, running.guard, running.committed) == ("running", 2, 1)
    assert running.t_wait_s == pytest.approx(1.0) and running.n_miss == 0
    assert running.psi_s == rt.budget.psi() and running.psi_s > 0.9  # one 0.9 s sample
    assert running.at(3.0).t_wait_s == running.t_wait_s  # motion is not waiting
    rt.handle(UnitDone(0), 2.14)
    rt.handle(UnitDone(1), 3.28)  # blocking: the guard is used up, a miss, a halt
    waiting = snapshot(rt, 4.0)
    assert (waiting.phase, waiting.round, waiting.n_miss, waiting.n_halt) == ("waiting", 1, 1, 1)
    assert waiting.t_wait_s == pytest.approx(1.0 + 0.72)
    assert waiting.elapsed_s == pytest.approx(4.0) and waiting.outcome is None
    with pytest.raises(ValueError, match="connection"):
        dataclasses.replace(waiting, connection="down")


@pytest.fixture(scope="module")
def blocking_run() -> Iterator[dict[str, Any]]:
    """One short real-time blocking episode (a miss every round), watched by a renderer."""
    timing = PROFILE.for_episode(0, 1)
    runtime = Runtime(make_config("blocking", "navida", PROFILE.duration_prior()))
    published: list[Status] = []
    stream = io.StringIO()
    live = LiveStatus(stream, live=True, width=80, interval_s=0.02)
    driver = RealtimeDriver(runtime, DelayedNavigator(RouteNavigator(EPISODE.units, 3), timing,
                                                      SCALE),
                            TimedRobot(RouteRobot(), timing, SCALE), time_scale=SCALE,
                            label="blocking ep 1/1", on_status=published.append)
    polled: list[Status] = []
    done = threading.Event()

    def reader() -> None:  # another thread, as a renderer reads it
        while not done.is_set():
            status = driver.status()
            if status is not None:
                polled.append(status)
            time.sleep(0.01)

    thread = threading.Thread(target=reader, daemon=True)
    assert driver.status() is None  # nothing before the episode starts
    thread.start()
    live.start_episode("blocking ep 1/1", driver)
    record = driver.run()
    live.end_episode(record)
    live.close()
    done.set()
    thread.join(timeout=5)
    yield {"record": record, "published": published, "polled": polled, "driver": driver,
           "output": stream.getvalue()}


def test_the_driver_publishes_snapshots_that_follow_the_episode(blocking_run: dict[str, Any]
                                                                ) -> None:
    record: EpisodeRecord = blocking_run["record"]
    published: list[Status] = blocking_run["published"]
    assert record.outcome is Outcome.STOPPED and record.n_miss >= 5
    rounds = [s.round for s in published if s.round is not None]
    misses = [s.n_miss for s in published]
    assert rounds == sorted(rounds) and rounds[-1] == record.rounds[-1].round
    assert misses == sorted(misses) and len(set(misses)) == record.n_miss + 1  # seen one by one
    assert {"bootstrap", "running", "waiting", "done"} <= {s.phase for s in published}
    final = blocking_run["driver"].status()
    assert final == published[-1]  # an ended episode does not age
    assert (final.outcome, final.n_miss, final.n_halt) == ("stopped", record.n_miss,
                                                            record.n_halt)
    assert final.t_wait_s == pytest.approx(record.t_wait, abs=1e-9)
    assert final.elapsed_s == pytest.approx(record.t_end - record.t_start, abs=1e-9)
    waits = [s.t_wait_s for s in published]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(waits))
    # Read from another thread: a consistent, advancing view.
    polled: list[Status] = blocking_run["polled"]
    assert len({s.round for s in polled}) >= 3
    elapsed = [s.elapsed_s for s in polled]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(elapsed))


def test_the_live_line_is_rewritten_in_place_and_fits_80_columns(blocking_run: dict[str, Any]
                                                                  ) -> None:
    output: str = blocking_run["output"]
    frames = [f for f in _frames(output) if f]
    assert all(len(f) <= 80 for f in frames), max(frames, key=len)
    live = [f for f in frames if f.startswith("blocking ep 1/1 ") and " · r" in f]
    assert len(set(live)) >= 5  # redrawn as the episode went
    assert any("waiting" in f and "miss" in f and "wait " in f for f in live)
    assert output.count("\n") == 1  # one permanent line: the episode's end
    last = output.rstrip("\n").split("\r")[-1].replace("\x1b[K", "")
    record: EpisodeRecord = blocking_run["record"]
    assert last.startswith("blocking ep 1/1: stopped in ")
    # A blocking round waits by design: its n_miss counts it, the line does not call it a miss.
    n_round = sum(1 for r in record.rounds if r.applied)
    assert record.n_miss == n_round - 1 >= 2
    assert f", {n_round} stop-and-go rounds" in last and "miss" not in last
    assert f"waited {record.t_wait:.2f}s" in last


def _status(**changes: Any) -> Status:
    base = Status(label="livevln", elapsed_s=12.34, round=5, phase="running", guard=3,
                  committed=2, psi_s=0.8234, n_miss=0, n_backup=0, n_halt=0, t_wait_s=0.5)
    return dataclasses.replace(base, **changes)


@pytest.mark.parametrize("status,label", [
    (_status(), "livevln ep 2/3"),
    (_status(), "livevln-unit-backup ep 12/40"),
    (_status(round=123456, n_miss=9999, n_backup=9999, n_halt=9999, elapsed_s=123456.7,
             t_wait_s=99999.99, psi_s=123.4, guard=99, phase="bootstrap"),
     "livevln-unit-backup ep 12/40"),
    (_status(connection="lost", round=123456, elapsed_s=99999.9), "x" * 120),
])
def test_live_lines_fit_the_terminal(status: Status, label: str) -> None:
    for width in (80, 60, 40):
        line = live_line(status, width, label=label)
        assert len(line) <= width - 1 and "\n" not in line and "\r" not in line
        assert f"r{status.round} {status.phase}" in line or width < 60
        assert ("SERVER LOST" in line) == (status.connection == "lost")


def test_a_common_live_line_keeps_every_field_and_drops_the_least_useful_first() -> None:
    line = live_line(_status(), 80, label="livevln ep 2/3")
    assert line == ("livevln ep 2/3 12.3s · r5 running · guard 3 · psi 0.82s · miss 0 · "
                    "wait 0.50s")
    long = live_line(_status(n_halt=12), 80, label="livevln-unit-backup ep 12/40")
    assert "wait 0.50s" in long and "miss 0" in long and "halt" not in long
    lost = live_line(_status(), 80, label="x" * 120, connection="lost")
    assert lost.startswith("xxx") and "~" in lost and " 12.3s · SERVER LOST · r5 " in lost


def test_without_a_terminal_only_the_permanent_lines_are_written(blocking_run: dict[str, Any]
                                                                 ) -> None:
    stream = io.StringIO()
    live = LiveStatus(stream)  # a StringIO is not a terminal
    assert not live.live
    live.start_episode("livevln ep 1/2", blocking_run["driver"])
    live.connection("lost", "closed: ConnectionClosedError")
    live.connection("lost", "refused: ConnectionRefusedError")  # still lost: no new line
    live.connection("back", "reconnected after 0.8 s")
    live.connection("back", "reconnected after 0.9 s")  # not lost: nothing
    live.end_episode(blocking_run["record"])
    live.close()
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and len(lines) == 3
    assert lines[0].startswith("livevln ep 1/2: server lost at ")
    assert lines[0].endswith(": closed: ConnectionClosedError")
    assert lines[1].startswith("livevln ep 1/2: server back at ")
    assert lines[2].startswith("livevln ep 1/2: stopped in ")


def test_quiet_prints_only_errors() -> None:
    stream = io.StringIO()
    live = LiveStatus(stream, quiet=True, live=True)
    assert not live.live
    live.connection("lost", "closed")
    live.end_episode(EpisodeRecord("livevln", t_end=4.0, outcome=Outcome.STOPPED))
    _logger(live).warning("slow")
    assert stream.getvalue() == ""
    live.end_episode(EpisodeRecord("livevln", t_end=4.0, outcome=Outcome.ERROR,
                                   reason="3 rounds in a row failed: server unreachable"))
    _logger(live).error("server gone")
    assert stream.getvalue() == ("livevln: error in 4.0s, waited 0.00s (0%), 0 rounds, "
                                 "0 misses: 3 rounds in a row failed: server unreachable\n"
                                 "livevln.test: server gone\n")


def _logger(live: LiveStatus) -> logging.Logger:
    """A logger of its own whose only handler is ``live``'s."""
    logger = logging.getLogger("livevln.test")
    logger.propagate = False
    logger.handlers = [live.log_handler()]
    return logger


def test_a_log_record_clears_the_live_line_and_prints_on_its_own(blocking_run: dict[str, Any]
                                                                 ) -> None:
    stream = io.StringIO()
    live = LiveStatus(stream, live=True, width=80, interval_s=10.0)
    live.start_episode("livevln ep 1/1", blocking_run["driver"])
    _logger(live).warning("hello there")
    _logger(live).info("not at INFO")
    live.close()
    out = stream.getvalue()
    assert "\r\x1b[Klivevln.test: hello there\n\rlivevln ep 1/1 " in out
    assert "not at INFO" not in out
    assert out.endswith("\r\x1b[K")  # closing leaves a clean line


# ---- connection events: a real server on loopback -----------------------------------------


class WireRoute:
    """The route navigator behind a server: the robot's position travels as {"value": x}."""

    def __init__(self, delay_rounds: tuple[int, ...] = (), delay_s: float = 0.0) -> None:
        self.inner = RouteNavigator(EPISODE.units, 3)
        self.delay_rounds, self.delay_s = delay_rounds, delay_s

    def reset(self) -> None:
        pass

    def infer(self, request: NavRequest) -> NavReply:
        if request.round in self.delay_rounds:
            time.sleep(self.delay_s)
        if request.round == 99:
            raise RuntimeError("a bug in the navigator")
        frame = float(request.observation.frame["value"])
        obs = dataclasses.replace(request.observation, frame=frame)
        return self.inner.infer(dataclasses.replace(request, observation=obs))


def _server(port: int = 0, summary_every_s: float | None = 60.0, **route: Any) -> ServerThread:
    return ServerThread(NavigatorServer(ServerConfig(
        "route", PRESETS["navida"], lambda reset: WireRoute(**route), port=port,
        summary_every_s=summary_every_s)))


def _request(round_: int, position: float = 0.0) -> NavRequest:
    return NavRequest(round_, Observation(round_, 0.0, position, 0), (), 0.0, "")


def test_a_server_stopped_mid_episode_is_lost_then_back(tmp_path: Any) -> None:
    events: list[tuple[str, str]] = []
    stream = io.StringIO()
    live = LiveStatus(stream, live=False)

    def listener(state: str, detail: str) -> None:
        events.append((state, detail))
        live.connection(state, detail)

    first = _server()
    first.__enter__()
    port = first.server.bound_port
    assert port is not None
    nav = RemoteNavigator(RemoteConfig(first.url, request_timeout_s=3.0, backoff_s=0.05,
                                       backoff_max_s=0.1), on_connection=listener)
    nav.start_episode(Reset())
    timing = PROFILE.for_episode(0, 1)
    runtime = Runtime(make_config("livevln", "navida", PROFILE.duration_prior()))
    driver = RealtimeDriver(runtime, nav, TimedRobot(RouteRobot(), timing, 0.1), time_scale=0.1,
                            label="livevln ep 1/1")
    result: dict[str, EpisodeRecord] = {}
    worker = threading.Thread(target=lambda: result.update(record=driver.run()), daemon=True)
    live.start_episode("livevln ep 1/1", driver)
    worker.start()
    time.sleep(0.4)
    assert nav.connection == "ok" and not events
    first.__exit__(None, None, None)  # the server goes away mid-episode
    deadline = time.monotonic() + 5
    while not events and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)
    assert [e[0] for e in events] == ["lost"] and nav.connection == "lost"
    assert events[0][1].startswith("closed: ")
    status = driver.status()
    assert status is not None and status.connection == "lost"
    second = _server(port=port)  # and comes back on the same port
    second.__enter__()
    try:
        worker.join(timeout=30)
        assert not worker.is_alive()
    finally:
        second.__exit__(None, None, None)
        nav.close()
    record = result["record"]
    live.end_episode(record)
    assert record.outcome is Outcome.STOPPED
    assert [e[0] for e in events] == ["lost", "back"] and nav.connection == "back"
    assert events[1][1].startswith("reconnected after ")
    assert events[1][1].endswith(" s (episode reset replayed)")
    assert nav.reconnects == 1 and any(r.failed for r in record.rounds)
    lines = stream.getvalue().splitlines()
    assert [line.split(": ")[1].split(" at ")[0] for line in lines[:2]] == [
        "server lost", "server back"]
    assert lines[2].startswith("livevln ep 1/1: stopped in ") and len(lines) == 3


def test_refused_and_timeout_are_losses_and_a_reply_brings_it_back() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    events: list[tuple[str, str]] = []
    refused = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{free}", request_timeout_s=0.3,
                                           connect_timeout_s=0.3),
                              on_connection=lambda *e: events.append(e))
    reply = refused.infer(_request(0))
    assert not reply.readable and refused.connection == "lost"
    assert len(events) == 1 and events[0][0] == "lost" and events[0][1].startswith("refused: ")

    events.clear()
    with _server(delay_rounds=(0,), delay_s=0.6) as server:
        slow = RemoteNavigator(RemoteConfig(server.url, request_timeout_s=0.3),
                               on_connection=lambda *e: events.append(e))
        slow.start_episode(Reset())
        assert slow.infer(_request(0)).text == "deadline passed"
        assert events == [("lost", "timeout: no reply to round 0 within 0.3 s")]
        time.sleep(0.5)  # a session's requests are served in turn: let round 0 finish
        assert slow.infer(_request(1)).units  # the late reply 0 is skipped, 1 answered
        assert [e[0] for e in events] == ["lost", "back"] and slow.connection == "back"
        assert events[1][1].startswith("round 1 answered after ")
        slow.close()


def test_a_listener_that_fails_does_not_make_infer_raise() -> None:
    def broken(state: str, detail: str) -> None:
        raise RuntimeError("listener bug")

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    nav = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{free}", request_timeout_s=0.2,
                                       connect_timeout_s=0.2), on_connection=broken)
    assert not nav.infer(_request(0)).readable and nav.connection == "lost"


# ---- server logs ---------------------------------------------------------------------------


def _messages(caplog: pytest.LogCaptureFixture, level: int | None = None) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "livevln.server"
            and (level is None or r.levelno == level)]


def _wait_for(caplog: pytest.LogCaptureFixture, text: str, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(text in m for m in _messages(caplog)):
            return
        time.sleep(0.02)
    raise AssertionError(f"no server log line with {text!r} in {_messages(caplog)}")


def test_the_server_logs_sessions_errors_and_request_timing(
        caplog: pytest.LogCaptureFixture) -> None:
    from websockets.sync.client import connect

    caplog.set_level(logging.DEBUG, logger="livevln.server")
    with _server(summary_every_s=0.0) as server:
        ws = connect(server.url, open_timeout=5).__enter__()
        ws.send(encode(Hello(client="test-robot")))
        session = decode(ws.recv(timeout=5)).session
        peer = f"127.0.0.1:{ws.local_address[1]}"
        ws.send(encode(Reset(episode={"episode_id": "ep7"}, index=2)))
        assert isinstance(decode(ws.recv(timeout=5)), Ready)
        ws.send(encode(Infer(round=0, t=0.0, frame={"value": 0.0})))
        assert isinstance(decode(ws.recv(timeout=5)), Reply)
        ws.send(b"\x93\x01\x02")  # not a map
        assert decode(ws.recv(timeout=5)).code == "malformed"
        ws.send(encode(Infer(round=99, t=0.0, frame={"value": 0.0})))  # the navigator's bug
        internal = decode(ws.recv(timeout=5))
        assert isinstance(internal, Error) and internal.code == "internal"
        assert internal.message == "navigator failed: RuntimeError"  # no traceback
        ws.close()
        _wait_for(caplog, f"session {session} closed")
        bad = connect(server.url, open_timeout=5).__enter__()
        bad.send(b"not msgpack at all")
        assert decode(bad.recv(timeout=5)).code == "malformed"
        bad.close()
        _wait_for(caplog, "session - (")
    info = _messages(caplog, logging.INFO)
    assert f"session {session} opened from {peer} (client test-robot, navigator route)" in info
    assert any(m.startswith(f"session {session}: episode ep7 (index 2, seed 0) ready in ")
               for m in info)
    assert any(m.startswith(f"session {session}: 1 requests, server mean ") for m in info)
    closed = next(m for m in info if m.startswith(f"session {session} closed"))
    assert (f"({peer}, navigator route, " in closed
            and " s, 2 requests served, 2 errors, close code 1000)" in closed)
    debug = _messages(caplog, logging.DEBUG)
    timing = next(m for m in debug if m.startswith(f"session {session} round 0: "))
    assert "queue " in timing and " ms, inference " in timing and timing.endswith(" 3 units")
    warnings = _messages(caplog, logging.WARNING)
    assert any(m.startswith(f"session {session} ({peer}): error malformed sent: ")
               for m in warnings)
    assert (f"session {session} ({peer}): error internal sent for round 99: navigator "
            "failed: RuntimeError") in warnings
    assert any(m.startswith("session - (127.0.0.1:") and "error malformed sent" in m
               for m in warnings)  # before any session: no id
    bug = next(r for r in caplog.records if r.levelno == logging.ERROR)
    assert bug.exc_info is not None and "round 99" in bug.getMessage()  # traceback kept here


def test_a_server_still_lost_at_the_next_episode_is_still_shown_lost(
        blocking_run: dict[str, Any]) -> None:
    stream = io.StringIO()
    live = LiveStatus(stream, live=True, width=80, interval_s=10.0)
    live.start_episode("livevln ep 1/2", blocking_run["driver"])
    live.connection("lost", "closed: ConnectionClosedError")
    live.end_episode(blocking_run["record"])
    live.start_episode("livevln ep 2/2", blocking_run["driver"])
    assert "SERVER LOST" in (live.line() or "")
    live.connection("back", "reconnected after 2.0 s")
    assert "server back" in (live.line() or "")
    live.close()
    assert stream.getvalue().count("server back at ") == 1
