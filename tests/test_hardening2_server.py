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
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.served import null_factory
from livevln.adapters.transport.protocol import Hello, Welcome, decode, encode
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.core.variants import PRESETS

PRESET = PRESETS["navida"]
TOKEN = "tok"
OPENSSL = shutil.which("openssl")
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
    if OPENSSL is None:
        pytest.skip("needs the openssl command line")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "server.crt", folder / "server.key"
    subprocess.run([OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt",
                    "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "2", "-subj", "/CN=livevln-test",
                    "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=30)
    return cert, key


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
