"""The server against the second attack probe (issue 23): TLS connections held before their
handshake, a session pipelining, big JPEGs, wrong hellos from a robot's own address, a server
that restarts, a time scale that disagrees, SIGHUP.

Real servers on loopback (``ServerThread`` with the null navigator, or ``livevln serve`` in a
child process) and raw clients for the hostile side. The figures of each attack are
``benchmarks/hostile_clients.py``'s (tls-idle, pipeline, jpeg, hellos); these tests check the
behaviour, with margins for a loaded machine.
"""

from __future__ import annotations

import asyncio.sslproto
import contextlib
import gc
import io
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
from helpers import make_certificate
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.navigators.served import null_factory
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
from livevln.cli.deploy import start_server_process
from livevln.core.variants import PRESETS
from livevln.ports.navigator import NavRequest, Observation

PRESET = PRESETS["navida"]
TOKEN = "tok"
# A TLS record header announcing 512 bytes of handshake, a ClientHello's first bytes: the
# server's TLS layer waits for the rest, which never comes.
CLIENT_HELLO_START = bytes.fromhex("16030102000100" "01fc" "0303")


def _server(**overrides: Any) -> ServerThread:
    config: dict[str, Any] = {"port": 0, "token": TOKEN, **overrides}
    return ServerThread(NavigatorServer(ServerConfig("null", PRESET, null_factory(PRESET, {}),
                                                     **config)))


def _live_tls_layers() -> int:
    """asyncio TLS layers still attached to a socket (each holds a 256 KiB buffer)."""
    return sum(1 for o in gc.get_objects()  # type(): a weak proxy's isinstance may raise
               if type(o) is asyncio.sslproto.SSLProtocol and o._transport is not None)


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_certificate(tmp_path_factory.mktemp("tls"))


def _wss_hello(url: str, cert: Path) -> Any:
    import ssl

    context = ssl.create_default_context(cafile=str(cert))
    ws: ClientConnection = connect(url, open_timeout=10, close_timeout=1, compression=None,
                                   ssl=context).__enter__()
    try:
        ws.send(encode(Hello(token=TOKEN)))
        answer = ws.recv(timeout=10)
        assert isinstance(answer, bytes)
        return decode(answer)
    finally:
        ws.close()


@pytest.fixture
def sockets() -> Iterator[list[socket.socket]]:
    held: list[socket.socket] = []
    yield held
    for sock in held:
        sock.close()


# ---- item 1: TLS connections before their handshake ---------------------------------------


def test_tls_sockets_are_counted_and_shed_before_their_handshake(
        pair: tuple[Path, Path], sockets: list[socket.socket]) -> None:
    """The probe: 6,000 TCP connections to a wss:// server that never finished the TLS
    handshake took RSS from 53 to 990 MB; none counted among max_connections, each with
    asyncio's TLS layer (256 KiB) from its accept. Now an idle socket has no TLS layer, one
    that started a ClientHello has one only while it is among the max_connections open."""
    with _server(tls_cert=pair[0], tls_key=pair[1], max_connections=16,
                 max_sessions=4) as server:
        port = server.server.bound_port
        assert port is not None
        for k in range(160):
            sock = socket.create_connection(("127.0.0.1", port), timeout=5)
            if k % 2:
                sock.sendall(CLIENT_HELLO_START)
            sockets.append(sock)
        time.sleep(0.5)
        assert server.server.stats.connections_shed >= 160 - 17
        assert _live_tls_layers() <= 17
        started = time.perf_counter()
        assert isinstance(_wss_hello(server.url, pair[0]), Welcome)  # a robot still gets in
        assert time.perf_counter() - started < 2.0


def test_a_tls_handshake_that_stalls_is_dropped_at_the_hello_timeout(
        pair: tuple[Path, Path], sockets: list[socket.socket]) -> None:
    with _server(tls_cert=pair[0], tls_key=pair[1], hello_timeout_s=0.5) as server:
        port = server.server.bound_port
        assert port is not None
        idle = socket.create_connection(("127.0.0.1", port), timeout=5)
        stalled = socket.create_connection(("127.0.0.1", port), timeout=5)
        stalled.sendall(CLIENT_HELLO_START)
        sockets += [idle, stalled]
        for sock in (idle, stalled):  # the server closes both: EOF or a reset, within 3 s
            sock.settimeout(3.0)
            with contextlib.suppress(ConnectionResetError):
                assert sock.recv(1024) == b""
        assert _live_tls_layers() == 0


# ---- item 7: fairness and abuse -----------------------------------------------------------


def _connect(url: str, src: str = "127.0.0.1") -> ClientConnection:
    return connect(url, open_timeout=10, close_timeout=2, max_size=None, compression=None,
                   source_address=(src, 0)).__enter__()


def _session(url: str, src: str = "127.0.0.1") -> ClientConnection:
    ws = _connect(url, src)
    ws.send(encode(Hello(token=TOKEN)))
    assert isinstance(_recv(ws), Welcome)
    ws.send(encode(Reset()))
    assert isinstance(_recv(ws), Ready)
    return ws


def _recv(ws: ClientConnection, timeout: float = 10.0) -> Any:
    data = ws.recv(timeout=timeout)
    assert isinstance(data, bytes)
    return decode(data)


def _served(ws: ClientConnection, round_: int, frame: dict[str, Any] | None = None) -> bool:
    ws.send(encode(Infer(round_, 0.0, frame or {"pose": [0.0, 0.0, 0.0]})))
    answer = _recv(ws)
    return isinstance(answer, Reply) and answer.round == round_


def _jpeg(width: int, height: int, progressive: bool = False) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (width, height), (90, 120, 150)).save(buf, format="JPEG",
                                                           progressive=progressive)
    return buf.getvalue()


def test_a_pipelining_session_is_closed_after_a_bounded_number_of_violations() -> None:
    """The probe: a session pipelining 24k messages a second got 203k rate_limited frames
    back and kept its session."""
    with _server(rate_per_s=5.0, rate_burst=3, max_rate_violations=5) as server:
        flood, other = _session(server.url, "127.0.0.2"), _session(server.url)
        for r in range(200):
            with contextlib.suppress(ConnectionClosed):
                flood.send(encode(Infer(r, 0.0, {"pose": [0.0, 0.0, 0.0]})))
        codes: list[str] = []
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                answer = _recv(flood)
                codes.append(answer.code if isinstance(answer, Error) else "reply")
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        assert 1 <= codes.count("rate_limited") <= 10 and len(codes) <= 16, codes
        assert _served(other, 0)  # the other session is served meanwhile


def test_a_jpeg_too_big_is_refused_from_its_header_and_a_sessions_pixels_are_paced() -> None:
    """The probe: 4 sessions sending 4096x4096 progressive JPEGs took another session's p50
    from 6 to 202 ms and RSS to 930 MB: each was decoded in full (16.7 Mpixel allowed)."""
    with _server(max_image_pixels=1_000_000, rate_pixels_per_s=1_000_000.0) as server:
        big, heavy, light = (_session(server.url, f"127.0.0.{k}") for k in (2, 3, 4))
        big.send(encode(Infer(0, 0.0, {"rgb_jpeg": _jpeg(4096, 4096, progressive=True)})))
        refused = _recv(big)
        assert isinstance(refused, Error) and refused.code == "malformed"
        assert "a JPEG image of 4096x4096 pixels exceeds 1000000" in refused.message
        assert _served(big, 1)  # the session goes on
        frame = {"rgb_jpeg": _jpeg(1000, 1000)}  # at the cap: decoded, a second's share each
        started = time.perf_counter()
        for r in range(5):  # 5 Mpixel against a burst of 2 and 1 Mpixel/s: 3 s of pacing
            assert _served(heavy, r, frame)
        paced = time.perf_counter() - started
        started = time.perf_counter()
        assert _served(light, 0, {"rgb_jpeg": _jpeg(64, 48)})
        assert paced > 2.0 and time.perf_counter() - started < paced / 2


def test_wrong_hellos_from_a_robots_address_never_keep_its_right_token_out() -> None:
    """The probe: one wrong hello every 0.4 s from an address answered most of the right
    hellos from there with backoff, unchecked, and `livevln run` exited 2."""
    with _server(auth_backoff_s=0.5, auth_backoff_max_s=4.0) as server:
        stop = threading.Event()

        def guess() -> None:
            while not stop.is_set():
                with contextlib.suppress(Exception):
                    ws = _connect(server.url)
                    ws.send(encode(Hello(token="wrong")))
                    ws.recv(timeout=10)
                    ws.close()
                stop.wait(0.1)

        guesser = threading.Thread(target=guess, daemon=True)
        guesser.start()
        try:
            for _ in range(5):  # each within the backoff the guesses before it caused
                time.sleep(0.3)
                nav = RemoteNavigator(RemoteConfig(server.url, token=TOKEN))
                assert nav.connect().navigator == "null"
                nav.close()
        finally:
            stop.set()
            guesser.join(timeout=15)


def test_the_client_retries_a_busy_server_within_its_deadline() -> None:
    """`livevln run` told to wait (busy, or backoff from an older server) gave up at once."""
    with _server(max_sessions=1) as server:
        first = RemoteNavigator(RemoteConfig(server.url, token=TOKEN))
        first.connect()
        timer = threading.Timer(0.6, first.close)
        timer.start()
        try:
            second = RemoteNavigator(RemoteConfig(server.url, token=TOKEN,
                                                  connect_timeout_s=5.0))
            assert second.connect().navigator == "null"  # busy, then welcomed once it left
            second.close()
        finally:
            timer.cancel()
            first.close()
        with pytest.raises(ServerError, match="busy"):  # past the deadline: one line
            hog = RemoteNavigator(RemoteConfig(server.url, token=TOKEN))
            hog.connect()
            RemoteNavigator(RemoteConfig(server.url, token=TOKEN,
                                         connect_timeout_s=0.5)).connect()


# ---- item 8: reconnects and mismatches ----------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


REQUEST = NavRequest(0, Observation(0, 0.0, {"pose": [0.0, 0.0, 0.0]}, 0))


def test_the_welcome_announces_the_time_scale_and_a_client_at_another_refuses_it() -> None:
    """The probe: serve, the robot and run at different --time-scale values, and nothing
    noticed (the tables came out silently wrong)."""
    with _server(time_scale=0.1) as server:
        with pytest.raises(ServerError, match=r"--time-scale 0\.1 and this client runs at "
                                              r"--time-scale 0\.2"):
            RemoteNavigator(RemoteConfig(server.url, token=TOKEN, time_scale=0.2)).connect()
        same = RemoteNavigator(RemoteConfig(server.url, token=TOKEN, time_scale=0.1))
        assert same.connect().time_scale == 0.1
        same.close()
        # A client of protocol 1 gets a welcome of protocol 1: without the field it would
        # refuse as unknown.
        ws = _connect(server.url)
        ws.send(msgpack.packb({"type": "hello", "protocol_version": 1, "token": TOKEN,
                               "client": "v1"}, use_bin_type=True))
        raw = msgpack.unpackb(ws.recv(timeout=10), raw=False)
        ws.close()
        assert raw["type"] == "welcome" and raw["protocol_version"] == 1
        assert "time_scale" not in raw


def test_a_server_back_within_the_reconnect_window_answers_the_round_late_not_failed() -> None:
    """The probe: a server restarting took 8 s to load its model, and the episode had ended
    after 3 failed rounds. Within reconnect_s the call waits, reconnects, asks its round again
    and gets its reply; past the window the calls fail, the next ones at once."""
    port = _free_port()
    first = _server(port=port)
    first.__enter__()
    nav = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{port}", token=TOKEN,
                                       reconnect_s=20.0))
    nav.start_episode(Reset())
    assert nav.infer(REQUEST).readable
    first.__exit__(None, None, None)  # the server stops (its sessions closed)...
    answers: list[Any] = []
    caller = threading.Thread(target=lambda: answers.append(nav.infer(REQUEST)))
    started = time.perf_counter()
    caller.start()
    time.sleep(1.5)  # ...and takes 1.5 s to come back (loading its model)
    with _server(port=port):
        caller.join(timeout=30)
        waited = time.perf_counter() - started
        assert answers and answers[0].readable and answers[0].units, answers
        assert waited > 1.4 and nav.reconnects == 1 and nav.connection == "back"
        assert not [f for f in nav.failures if not f.startswith("reconnect:")], nav.failures
    short = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{port}", token=TOKEN,
                                         reconnect_s=1.0))
    with _server(port=port):
        short.start_episode(Reset())
    started = time.perf_counter()
    gone = short.infer(REQUEST)  # the server is gone for good: the window runs out
    window = time.perf_counter() - started
    assert not gone.readable and "lost for more than 1 s" in gone.text and window > 0.3
    started = time.perf_counter()
    again = short.infer(REQUEST)
    assert not again.readable and time.perf_counter() - started < window
    nav.close()
    short.close()


def test_sighup_stops_serve_cleanly() -> None:
    """Item 3: SIGHUP (a closed terminal, a service manager) killed serve at once, its
    sessions dropped without a close."""
    proc, port = start_server_process("navida-g1", 0.1, token=TOKEN, navigator="null")
    try:
        ws = _session(f"ws://127.0.0.1:{port}")
        proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=15)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and b"stopped" in err, err.decode()[-500:]
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
