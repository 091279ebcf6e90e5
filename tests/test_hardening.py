"""The server against hostile clients (issue 11): one test per finding of the attack review.

A real server on loopback (``ServerThread``, the null navigator) and raw WebSocket clients for
the hostile input. Each hostile client connects from its own loopback address (127.0.0.x), as
it would from its own machine on a shared Wi-Fi, so that the per-address backoff after failed
authentications never touches the legitimate client (127.0.0.1).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.navigators.served import null_factory
from livevln.adapters.transport.limits import AuthBackoff, LogThrottle, TokenBucket
from livevln.adapters.transport.protocol import (
    Error,
    Hello,
    Infer,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
)
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.core.errors import ConfigError
from livevln.core.variants import PRESETS
from livevln.ports.navigator import NavRequest, Observation

PRESET = PRESETS["navida"]  # horizon 3: a pending prefix holds at most 6 units
TOKEN = "tok"
POSE_FRAME = {"pose": [0.0, 0.0, 0.0]}
SRC = Path(__file__).resolve().parents[1] / "src"


def _server(**overrides: Any) -> ServerThread:
    config: dict[str, Any] = {"port": 0, "token": TOKEN, **overrides}
    return ServerThread(NavigatorServer(ServerConfig("null", PRESET, null_factory(PRESET, {}),
                                                     **config)))


def _connect(url: str, src: str = "127.0.0.1", **kwargs: Any) -> ClientConnection:
    """A raw client from ``src``; a long-lived connection, entered here (close() leaves it)."""
    return connect(url, open_timeout=10, close_timeout=2, max_size=None, compression=None,
                   source_address=(src, 0), **kwargs).__enter__()


def _hello(url: str, src: str = "127.0.0.1", token: Any = TOKEN) -> tuple[ClientConnection, Any]:
    ws = _connect(url, src)
    ws.send(msgpack.packb({"type": "hello", "protocol_version": 1, "token": token,
                           "client": "test"}, use_bin_type=True))
    return ws, decode(ws.recv(timeout=10))


def _session(url: str, src: str = "127.0.0.1") -> ClientConnection:
    ws, welcome = _hello(url, src)
    assert isinstance(welcome, Welcome), welcome
    ws.send(encode(Reset()))
    assert isinstance(decode(ws.recv(timeout=10)), Ready)
    return ws


def _ask(ws: ClientConnection, message: Any, timeout: float = 10.0) -> Any:
    ws.send(message if isinstance(message, bytes) else encode(message))
    return decode(ws.recv(timeout=timeout))


def _latency(ws: ClientConnection, round_: int) -> float:
    started = time.perf_counter()
    reply = _ask(ws, Infer(round_, 0.0, POSE_FRAME))
    assert isinstance(reply, Reply) and reply.round == round_, reply
    return time.perf_counter() - started


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _no_errors_logged(caplog: pytest.LogCaptureFixture) -> None:
    """No error from the server's side (the hostile clients' own library may log theirs: a
    sync websockets client reset while it still sends says "unexpected internal error")."""
    bad = [r for r in caplog.records
           if r.levelno >= logging.ERROR and not r.name.startswith("websockets.client")]
    assert not bad, [r.getMessage() for r in bad]


def _pct(values: list[float], p: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(p / 100 * len(ordered)))]


# ---- finding 2: before authentication -----------------------------------------------------

EMPTY_MAPS_16MIB = b"\xdd" + struct.pack(">I", 16 * 2**20 - 8) + b"\x80" * (16 * 2**20 - 8)


def test_a_16_mib_first_frame_is_closed_at_once_while_others_are_served(
        caplog: pytest.LogCaptureFixture) -> None:
    """The review: one such frame stalled every session 3.0 s and took 1.1 GB; five at once
    stalled everyone 11.5 s (4.8 GB). Now the first frame may hold 64 KiB; the rest of a larger
    one is never read, and the connection is dropped a second after its close (1009), which a
    client still sending may not get to read (it sees the reset)."""
    caplog.set_level(logging.INFO, "livevln.server")
    with _server() as server:
        good = _session(server.url)
        idle = [_latency(good, r) for r in range(20)]
        rss_before = _rss_mib()
        closed: list[tuple[float, int | None]] = []
        peak = [rss_before]
        done = threading.Event()

        def hostile(i: int) -> None:
            ws = _connect(server.url, f"127.0.0.{10 + i}")
            started = time.perf_counter()
            code = None
            try:
                ws.send(EMPTY_MAPS_16MIB)
                ws.recv(timeout=10)
            except (ConnectionClosed, OSError, TimeoutError) as exc:
                code = getattr(getattr(exc, "rcvd", None), "code", None)
            closed.append((time.perf_counter() - started, code))
            ws.close()

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], _rss_mib())
                time.sleep(0.01)

        sampler = threading.Thread(target=sample)
        sampler.start()
        threads = [threading.Thread(target=hostile, args=(i,)) for i in range(5)]
        for t in threads:
            t.start()
        loaded = []
        r = 100
        while any(t.is_alive() for t in threads) or len(loaded) < 20:
            loaded.append(_latency(good, r))
            r += 1
            time.sleep(0.02)  # under the session's rate limit for the second they linger
        for t in threads:
            t.join()
        done.set()
        sampler.join()
        assert len(closed) == 5
        assert all(code in (1009, None) for _, code in closed), closed
        assert max(s for s, _ in closed) < 5.0, closed  # the clients' deadline
        # Generous on a loaded 2-core machine: the frames are only read as far as the header.
        assert max(loaded) < max(0.5, 20 * _pct(idle, 50)), (idle, loaded)
        # The 16 MiB frames themselves (five client copies) are most of what grows here.
        assert peak[0] - rss_before < 400, (rss_before, peak[0])
        assert _latency(good, 999) < 1.0
    assert "a first frame over 65536 bytes" in caplog.text
    _no_errors_logged(caplog)


def test_a_silent_connection_is_dropped_after_the_hello_timeout() -> None:
    with _server(hello_timeout_s=0.3) as server:
        ws = _connect(server.url)
        started = time.monotonic()
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        assert time.monotonic() - started < 3.0


def test_frames_are_bounded_after_the_hello_too() -> None:
    """After authentication the limit is max_frame_bytes, and decoding stays bounded: a 4 MiB
    frame of empty maps is refused by counting, never built."""
    with _server(max_frame_bytes=4 * 2**20) as server:
        ws = _session(server.url)
        maps = b"\x82\xa4type\xa5infer\xa7pending\xdd" + struct.pack(">I", 4_000_000)
        started = time.perf_counter()
        err = _ask(ws, maps + b"\x80" * 4_000_000)
        assert isinstance(err, Error) and err.code == "malformed"
        assert "infer.pending" in err.message and "4000000" in err.message
        assert time.perf_counter() - started < 2.0
        deep: Any = 1
        for _ in range(40):
            deep = [deep]
        err = _ask(ws, msgpack.packb({"type": "infer", "round": 0, "t": 0.0, "frame": deep}))
        assert isinstance(err, Error) and err.code == "malformed"
        assert "infer.frame[0]" in err.message and "nested deeper than 32" in err.message
        assert _latency(ws, 1) < 2.0


# ---- finding 3: one authenticated client starving the others ------------------------------


def test_a_huge_pending_list_is_refused_fast_naming_the_field() -> None:
    """The review: 380k pending units cost 2.8 s of server CPU per request."""
    with _server() as server:
        ws = _session(server.url)
        huge = encode(Infer(0, 0.0, POSE_FRAME, pending=[["forward", 1]] * 380_000))
        started = time.perf_counter()
        err = _ask(ws, huge)
        assert time.perf_counter() - started < 1.0
        assert isinstance(err, Error) and err.code == "malformed"
        assert err.message.startswith("infer.pending: ")
        # Longer than twice the horizon: refused by the schema, naming the field and the limit.
        err = _ask(ws, Infer(1, 0.0, POSE_FRAME, pending=[["forward", 1]] * 7))
        assert err.code == "malformed" and "infer.pending: 7 units, more than 6" in err.message
        err = _ask(ws, Infer(2, 0.0, POSE_FRAME, pending=[["forward", 9]]))
        assert err.code == "malformed" and "infer.pending[0]" in err.message
        assert isinstance(_ask(ws, Infer(3, 0.0, POSE_FRAME, pending=[["forward", 2]] * 3)),
                          Reply)


@pytest.mark.parametrize(("fields", "where"), [
    ({"seed": [1] * 2_000}, "reset.seed: must be an integer"),
    ({"seed": 2**64 - 1}, "reset.seed: must be in"),
    ({"index": True}, "reset.index: must be an integer, got bool"),
    ({"index": -1}, "reset.index: must be in"),
    ({"instruction": "x" * 10_000}, "reset.instruction: 10000 characters"),
    ({"episode": [1, 2]}, "reset.episode: must be a map"),
])
def test_reset_fields_are_checked_before_use(fields: dict[str, Any], where: str) -> None:
    """The review: seed as a list was multiplied before its type check (2.9 KB -> +1.5 GB)."""
    with _server() as server:
        ws = _session(server.url)
        rss = _rss_mib()
        err = _ask(ws, msgpack.packb({"type": "reset", **fields}))
        assert isinstance(err, Error) and err.code == "malformed" and where in err.message
        assert _rss_mib() - rss < 50
        assert _latency(ws, 0) < 2.0  # the episode of the earlier reset still runs


@pytest.mark.parametrize(("fields", "where"), [
    ({"t": 1e9}, "infer.t: must be in"),
    ({"t": float("nan")}, "infer.t: must be a finite number"),
    ({"t": "soon"}, "infer.t: must be a number, got str"),
    ({"round": -1}, "infer.round: must be in"),
    ({"round": 1.5}, "infer.round: must be an integer"),
    ({"progress": 2.0}, "infer.progress: must be in 0..1"),
    ({"steps_since_last": 10**9}, "infer.steps_since_last: must be in"),
    ({"frame": {"pose": [0.0, 0.0]}}, "infer.frame.pose: must be [x, y, yaw]"),
    ({"frame": {"pose": [0.0, float("inf"), 0.0]}}, "infer.frame.pose[1]: must be a finite"),
    ({"frame": {"rgb_jpeg": "not bytes"}}, "infer.frame.rgb_jpeg: must be bytes"),
    ({"frame": {"bumped": "no"}}, "infer.frame.bumped: must be true or false"),
    ({"frame": {"rgb_jpeg": b"\xff\xd8 not a jpeg"}}, "not a JPEG image"),
    ({"pending": [["fly", 1]]}, "infer.pending[0]: unknown kind 'fly'"),
])
def test_infer_fields_are_checked_before_use(fields: dict[str, Any], where: str) -> None:
    with _server() as server:
        ws = _session(server.url)
        message = {"type": "infer", "round": 0, "t": 0.0, "frame": POSE_FRAME, **fields}
        err = _ask(ws, msgpack.packb(message, use_bin_type=True))
        assert isinstance(err, Error) and err.code == "malformed", err
        assert where in err.message and "Traceback" not in err.message


def test_simulated_model_time_is_capped_and_stop_wakes_the_workers() -> None:
    """The review: a --profile server with t=1e9 slept every worker for good and ignored
    SIGTERM. t is now bounded, the simulated time capped at max_delay_s, and a stop wakes a
    sleeping worker at once."""
    def forever(reset: Reset) -> Any:
        return lambda message, n_units: 1e9

    with _server(delay=forever, max_delay_s=0.3) as server:
        ws = _session(server.url)
        started = time.perf_counter()
        reply = _ask(ws, Infer(0, 1e6, POSE_FRAME))
        assert isinstance(reply, Reply)
        assert 0.25 < time.perf_counter() - started < 3.0
        assert 0.25 < reply.timing["server_s"] < 1.0
    running = _server(delay=forever, max_delay_s=30.0)
    with running as server:
        ws = _session(server.url)
        ws.send(encode(Infer(0, 0.0, POSE_FRAME)))
        time.sleep(0.3)  # a worker now waits out its 30 s
        started = time.perf_counter()
    assert time.perf_counter() - started < 2.0
    assert not running._thread.is_alive()


SERVE_SCRIPT = textwrap.dedent("""
    import asyncio, sys, threading
    from livevln.adapters.navigators.served import null_factory
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig
    from livevln.core.variants import PRESETS

    preset = PRESETS["navida"]
    server = NavigatorServer(ServerConfig("null", preset, null_factory(preset, {}), port=0,
                                          delay=lambda reset: lambda m, n: 1e9, workers=2))
    ready = threading.Event()
    threading.Thread(target=lambda: (ready.wait(), print(server.bound_port, flush=True)),
                     daemon=True).start()
    asyncio.run(server.serve(ready))
    print("stopped", flush=True)
""")


def test_sigterm_stops_a_server_whose_workers_sleep_simulated_time() -> None:
    proc = subprocess.Popen([sys.executable, "-c", SERVE_SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONPATH": str(SRC)})
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        clients = [_session(f"ws://127.0.0.1:{port}") for _ in range(3)]
        for ws in clients:  # both workers (and a queued request) in simulated time
            ws.send(encode(Infer(0, 0.0, POSE_FRAME)))
        time.sleep(0.5)
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
        assert time.monotonic() - started < 2.0
        assert proc.returncode == 0 and "stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("token", [1, 3.5, None, b"tok", ["tok"], {"tok": 1}, [0] * 100,
                                   "x" * 5_000, "pässwörd"])
def test_a_token_of_any_type_is_refused_as_a_bad_token_without_a_traceback(
        token: Any, caplog: pytest.LogCaptureFixture) -> None:
    """The review: a non-string token raised inside compare_digest (1011 and a traceback);
    so did a non-ASCII string."""
    with _server(auth_backoff_s=0.0) as server:
        ws, answer = _hello(server.url, token=token)
        assert isinstance(answer, Error) and answer.code == "bad_token", answer
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
    _no_errors_logged(caplog)


def test_a_non_ascii_token_is_accepted_when_it_matches(caplog: pytest.LogCaptureFixture) -> None:
    with _server(token="pässwörd") as server:
        _, welcome = _hello(server.url, token="pässwörd")
        assert isinstance(welcome, Welcome)
    _no_errors_logged(caplog)


# ---- finding 4: limits ---------------------------------------------------------------------


def test_the_session_limit_refuses_with_busy_until_a_session_ends() -> None:
    with _server(max_sessions=2) as server:
        first, second = _session(server.url), _session(server.url)
        _, answer = _hello(server.url)
        assert isinstance(answer, Error) and answer.code == "busy"
        assert "at most 2" in answer.message
        with pytest.raises(ServerError, match="busy"):
            RemoteNavigator(RemoteConfig(server.url, token=TOKEN)).connect()
        first.close()
        deadline = time.monotonic() + 5
        while server.server.stats.sessions_active > 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _latency(_session(server.url), 0) < 2.0
        assert _latency(second, 0) < 2.0


def test_an_idle_session_is_closed_and_the_client_reconnects_transparently() -> None:
    with _server(idle_timeout_s=0.4) as server:
        ws = _session(server.url)
        started = time.monotonic()
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert 0.3 < time.monotonic() - started < 3.0
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1000
        assert closed.value.rcvd.reason == "idle timeout"
        events: list[tuple[str, str]] = []
        nav = RemoteNavigator(RemoteConfig(server.url, token=TOKEN),
                              on_connection=lambda *e: events.append(e))
        nav.start_episode(Reset())
        time.sleep(1.0)  # idle past the timeout: the server closes the session
        request = NavRequest(0, Observation(0, 0.0, POSE_FRAME, 0))
        reply = nav.infer(request)
        assert reply.readable and reply.units, reply
        assert nav.reconnects == 1 and events == []  # never "lost": the reset was replayed
        nav.close()


def test_the_rate_limit_answers_rate_limited_and_keeps_the_session() -> None:
    with _server(rate_per_s=5.0, rate_burst=3) as server:
        ws = _session(server.url)
        time.sleep(0.7)  # the bucket refills after the hello and the reset
        for r in range(10):
            ws.send(encode(Infer(r, 0.0, POSE_FRAME)))
        answers = [decode(ws.recv(timeout=10)) for _ in range(10)]
        limited = [a for a in answers if isinstance(a, Error) and a.code == "rate_limited"]
        served = [a for a in answers if isinstance(a, Reply)]
        assert len(served) >= 3 and len(limited) >= 4 and len(served) + len(limited) == 10
        assert "more than 5 messages per second" in limited[0].message
        time.sleep(0.5)
        assert _latency(ws, 50) < 2.0  # the same connection is served again


def test_a_session_sending_too_many_bytes_is_read_more_slowly_and_others_are_not() -> None:
    with _server(rate_bytes_per_s=64 * 1024, max_frame_bytes=16 * 1024) as server:
        heavy, light = _session(server.url), _session(server.url, "127.0.0.2")
        frame = {**POSE_FRAME, "pad": b"x" * 15_000}
        started = time.perf_counter()
        for r in range(9):  # 135 kB against a burst of 64 KiB at 64 KiB/s: ~1 s of debt
            heavy.send(encode(Infer(r, 0.0, frame)))
        assert _latency(light, 0) < 0.5  # another session is not slowed down
        answers = [decode(heavy.recv(timeout=10)) for _ in range(9)]
        assert all(isinstance(a, Reply) for a in answers), answers  # slowed, never refused
        assert time.perf_counter() - started > 0.6


def test_wrong_tokens_are_answered_ever_later_and_a_right_one_at_once() -> None:
    """The first review: 324 wrong tokens per second from one thread, each one answered at
    once. The second: with those refused unchecked ("backoff"), a wrong hello every 0.4 s
    from a robot's own address kept most of the robot's right hellos out."""
    with _server(auth_backoff_s=1.0, auth_backoff_max_s=2.0) as server:
        url = server.url
        _, answer = _hello(url, "127.0.0.2", token="wrong")
        assert answer.code == "bad_token" and "answered after 1.0 s" in answer.message
        started = time.perf_counter()
        _, answer = _hello(url, "127.0.0.2", token="wrong again")  # held for the backoff
        held = time.perf_counter() - started
        assert answer.code == "bad_token" and held > 0.8, (answer, held)
        started = time.perf_counter()
        _, answer = _hello(url, "127.0.0.2", token=TOKEN)  # the same address, the right token
        assert isinstance(answer, Welcome) and time.perf_counter() - started < held
        # A guessing loop from one address gets an answer per backoff, never a welcome.
        codes: list[str] = []
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            ws, answer = _hello(url, "127.0.0.4", token="guess")
            codes.append(answer.code)
            ws.close()
        assert set(codes) == {"bad_token"} and len(codes) <= 3, codes


def test_idle_sockets_beyond_max_connections_do_not_delay_a_handshake() -> None:
    """The review: 1,100 idle sockets under a 1,024 descriptor limit pushed a legitimate
    handshake to 3.0 s. Beyond max_connections the oldest unauthenticated socket goes."""
    with _server(max_connections=16, max_sessions=4) as server:
        good = _session(server.url)
        port = server.server.bound_port
        assert port is not None
        idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(60)]
        try:
            time.sleep(0.2)
            started = time.perf_counter()
            fresh = _session(server.url)
            assert time.perf_counter() - started < 1.0
            assert _latency(fresh, 0) < 1.0 and _latency(good, 0) < 1.0
            assert server.server.stats.connections_shed >= 44
        finally:
            for s in idle:
                s.close()


EXHAUST_SCRIPT = textwrap.dedent("""
    import asyncio, logging, resource, sys, threading
    resource.setrlimit(resource.RLIMIT_NOFILE, (int(sys.argv[1]), int(sys.argv[1])))
    from livevln.adapters.navigators.served import null_factory
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig
    from livevln.core.variants import PRESETS

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    preset = PRESETS["navida"]
    server = NavigatorServer(ServerConfig("null", preset, null_factory(preset, {}), port=0,
                                          token="tok", max_connections=1000,
                                          hello_timeout_s=30.0))
    ready = threading.Event()
    threading.Thread(target=lambda: (ready.wait(), print(server.bound_port, flush=True)),
                     daemon=True).start()
    asyncio.run(server.serve(ready))
""")


def test_out_of_descriptors_existing_sessions_are_served_and_it_is_logged_once(
        tmp_path: Path) -> None:
    """A server under RLIMIT_NOFILE=64 with max_connections above it: accept() fails with
    EMFILE; sessions already open carry on, the exhaustion is logged once, and the idle
    sockets older than a second are dropped so that a new client gets in."""
    log = tmp_path / "server.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-c", EXHAUST_SCRIPT, "64"],
                                stdout=subprocess.PIPE, stderr=err, text=True,
                                env={**os.environ, "PYTHONPATH": str(SRC)})
    idle: list[socket.socket] = []
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        url = f"ws://127.0.0.1:{port}"
        good = _session(url)
        for _ in range(100):
            with contextlib.suppress(OSError):
                idle.append(socket.create_connection(("127.0.0.1", port), timeout=1))
        time.sleep(0.3)
        latencies = [_latency(good, r) for r in range(10)]  # descriptors exhausted meanwhile
        assert max(latencies) < 1.0, latencies
        started = time.monotonic()
        fresh = None
        while fresh is None and time.monotonic() - started < 8.0:
            with contextlib.suppress(OSError, ConnectionClosed, TimeoutError):
                fresh = _session(url)
        assert fresh is not None, "no new session while idle sockets held the descriptors"
        assert time.monotonic() - started < 5.0
        assert _latency(fresh, 0) < 1.0 and _latency(good, 99) < 1.0
    finally:
        for s in idle:
            s.close()
        proc.terminate()
        proc.wait(timeout=10)
    text = log.read_text()
    assert text.count("out of file descriptors") == 1, text
    assert "Traceback" not in text


# ---- the configuration and the pure limits --------------------------------------------------


@pytest.mark.parametrize(("overrides", "message"), [
    ({"max_sessions": 0}, "server.max_sessions must be positive"),
    ({"max_connections": 8, "max_sessions": 16}, "server.max_connections (8) must be at least"),
    ({"rate_per_s": 0.0}, "server.rate_per_s must be positive"),
    ({"idle_timeout_s": 0.0}, "server.idle_timeout_s must be positive or None"),
    ({"auth_backoff_s": 2.0, "auth_backoff_max_s": 1.0}, "server.auth_backoff_max_s (1.0)"),
    ({"max_delay_s": -1.0}, "server.max_delay_s must be >= 0"),
    ({"tls_cert": "cert.pem"}, "server.tls_cert and server.tls_key go together"),
    ({"max_frame_bytes": 10}, "server.max_frame_bytes must be at least 1024"),
])
def test_server_limits_are_validated(overrides: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        ServerConfig("null", PRESET, null_factory(PRESET, {}), **overrides)
    assert message in str(err.value)


def test_token_bucket_backoff_and_throttle_follow_the_clock_they_are_given() -> None:
    bucket = TokenBucket(rate_per_s=2.0, burst=2.0)
    assert [bucket.allow(0.0) for _ in range(3)] == [True, True, False]
    assert bucket.allow(0.5) and not bucket.allow(0.5)
    inflow = TokenBucket(rate_per_s=100.0, burst=200.0)
    assert inflow.take(150, 0.0) == 0.0 and inflow.take(150, 0.0) == 1.0  # 100 owed: 1 s
    assert inflow.take(0, 1.0) == 0.0
    backoff = AuthBackoff(base_s=1.0, max_s=4.0)
    assert [backoff.failed("a", 0.0), backoff.failed("a", 0.0), backoff.failed("a", 0.0),
            backoff.failed("a", 0.0)] == [1.0, 2.0, 4.0, 4.0]
    assert backoff.wait_s("a", 1.0) == 3.0 and backoff.wait_s("b", 1.0) == 0.0
    assert backoff.wait_s("a", 8.0) == 0.0 and len(backoff) == 0  # forgotten after max_s quiet
    backoff.failed("a", 10.0)
    backoff.succeeded("a")
    assert backoff.wait_s("a", 10.0) == 0.0
    small = AuthBackoff(base_s=1.0, max_s=4.0, capacity=2)
    for i, address in enumerate("xyz"):
        small.failed(address, float(i))
    assert len(small) == 2 and small.wait_s("x", 2.0) == 0.0  # the oldest was forgotten
    throttle = LogThrottle(every_s=1.0)
    assert throttle.allow("k", 0.0) == 0
    assert throttle.allow("k", 0.5) is None and throttle.allow("k", 0.6) is None
    assert throttle.allow("k", 1.1) == 2


def test_the_client_decodes_replies_within_the_servers_horizon() -> None:
    with _server() as server:
        nav = RemoteNavigator(RemoteConfig(server.url, token=TOKEN))
        welcome = nav.connect()
        assert welcome.horizon == 3 and nav._limits.max_units == 6
        nav.close()
    # A reply of more units than twice the horizon is a protocol error on the client too.
    from livevln.adapters.transport.protocol import Limits

    too_many = encode(Reply(0, [["forward", 1]] * 7))
    with pytest.raises(Exception, match=r"reply\.units: 7 units, more than 6"):
        decode(too_many, Limits(horizon=3))
    assert isinstance(decode(encode(Hello(token="x"))), Hello)


def test_a_frame_without_a_pose_is_served_not_refused_as_malformed() -> None:
    # A camera-only robot reports "pose": None (benchmarks/deploy_overhead.py did): the client
    # leaves the key out instead of sending nil, which the server refuses as malformed.
    import numpy as np

    from livevln.adapters.navigators.remote import frame_to_wire

    assert frame_to_wire({"pose": None, "rgb": None, "bumped": None}) == {}
    rgb = np.zeros((48, 64, 3), np.uint8)
    assert set(frame_to_wire({"pose": None, "rgb": rgb})) == {"rgb_jpeg"}
    with _server() as server:
        nav = RemoteNavigator(RemoteConfig(server.url, token=TOKEN))
        nav.connect()
        nav.start_episode(Reset())
        reply = nav.infer(NavRequest(0, Observation(0, 0.0, {"pose": None, "rgb": rgb}, 1)))
        nav.close()
    assert reply.readable and "server_s" in reply.timing, reply.text


@pytest.fixture(autouse=True)
def _no_leaked_threads() -> Iterator[None]:
    before = {t.name for t in threading.enumerate()}
    yield
    time.sleep(0)
    leaked = {t.name for t in threading.enumerate()} - before
    assert not any(name == "livevln-server" for name in leaked), leaked
