"""wss://: a TLS server (ServerConfig.tls_cert/tls_key) and a client that verifies it
(RemoteConfig.ca_file), end to end on loopback, and each way of getting it wrong failing in
one clear line.

The certificate is self-signed, made with the ``openssl`` command line (no Python package
needed), for IP:127.0.0.1 and DNS:localhost.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import make_certificate

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.navigators.served import null_factory
from livevln.adapters.transport.protocol import Reset
from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
from livevln.core.errors import ConfigError
from livevln.core.variants import PRESETS
from livevln.ports.navigator import NavRequest, Observation

OPENSSL = shutil.which("openssl")
pytestmark = pytest.mark.skipif(OPENSSL is None, reason="needs the openssl command line")

PRESET = PRESETS["navida"]
TOKEN = "s3cret-token-on-the-wire"
REQUEST = NavRequest(0, Observation(0, 0.0, {"pose": [0.0, 0.0, 0.0]}, 0))


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_certificate(tmp_path_factory.mktemp("tls"))


def _server(cert: Path | None = None, key: Path | None = None) -> ServerThread:
    return ServerThread(NavigatorServer(ServerConfig(
        "null", PRESET, null_factory(PRESET, {}), port=0, token=TOKEN, tls_cert=cert,
        tls_key=key)))


@pytest.fixture(scope="module")
def tls_server(pair: tuple[Path, Path]) -> Iterator[ServerThread]:
    with _server(*pair) as running:
        yield running


def _no_errors_logged(caplog: pytest.LogCaptureFixture) -> None:
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not bad, [r.getMessage() for r in bad]


def test_a_wss_session_end_to_end(tls_server: ServerThread, pair: tuple[Path, Path],
                                  caplog: pytest.LogCaptureFixture) -> None:
    assert tls_server.url.startswith("wss://127.0.0.1:")
    started = time.perf_counter()
    nav = RemoteNavigator(RemoteConfig(tls_server.url, token=TOKEN, ca_file=pair[0]))
    welcome = nav.connect()
    nav.start_episode(Reset(instruction="go"))
    reply = nav.infer(REQUEST)
    first = time.perf_counter() - started
    assert welcome.navigator == "null" and welcome.horizon == 3
    assert reply.readable and len(reply.units) == 3
    assert first < 5.0  # TLS handshake, hello, reset and the first request
    again = nav.infer(NavRequest(1, Observation(1, 0.1, {"pose": [0.0, 0.0, 0.0]}, 1)))
    assert again.readable and again.round == 1
    nav.close()
    _no_errors_logged(caplog)


def test_a_client_without_the_ca_is_refused_in_one_clear_line(
        tls_server: ServerThread, caplog: pytest.LogCaptureFixture) -> None:
    nav = RemoteNavigator(RemoteConfig(tls_server.url, token=TOKEN))  # the system's store
    with pytest.raises(ServerError) as err:
        nav.connect()
    text = str(err.value)
    assert "TLS failed: the server's certificate is not trusted" in text
    assert "ca_file" in text and "\n" not in text
    _no_errors_logged(caplog)


def test_a_certificate_for_another_host_is_refused(tmp_path: Path,
                                                   tls_server: ServerThread) -> None:
    other, _ = make_certificate(tmp_path, "other")  # a CA that did not sign the server's
    with pytest.raises(ServerError, match="certificate is not trusted"):
        RemoteNavigator(RemoteConfig(tls_server.url, token=TOKEN, ca_file=other)).connect()


def test_ws_against_a_tls_server_fails_cleanly(tls_server: ServerThread,
                                               caplog: pytest.LogCaptureFixture) -> None:
    plain = tls_server.url.replace("wss://", "ws://")
    started = time.monotonic()
    with pytest.raises((ServerError, OSError)) as err:
        RemoteNavigator(RemoteConfig(plain, token=TOKEN, connect_timeout_s=3.0)).connect()
    assert time.monotonic() - started < 5.0
    assert "\n" not in str(err.value)
    _no_errors_logged(caplog)


def test_wss_against_a_plain_server_fails_cleanly(pair: tuple[Path, Path],
                                                  caplog: pytest.LogCaptureFixture) -> None:
    with _server() as plain:
        url = plain.url.replace("ws://", "wss://")
        with pytest.raises(ServerError) as err:
            RemoteNavigator(RemoteConfig(url, token=TOKEN, ca_file=pair[0])).connect()
    text = str(err.value)
    assert "TLS failed" in text and "speak wss://" in text and "\n" not in text
    _no_errors_logged(caplog)


def test_the_token_is_not_readable_on_the_wire_with_tls(tls_server: ServerThread,
                                                        pair: tuple[Path, Path]) -> None:
    """The review: the token reads off the first frame of a ws:// session. A relay between
    client and server records every byte: the token is there with ws://, not with wss://."""
    with _server() as plain:
        for server, expect_token in ((plain, True), (tls_server, False)):
            port = server.server.bound_port
            assert port is not None
            relay = _Relay(port)
            scheme = "wss" if server is tls_server else "ws"
            # A busy 2-core machine may take seconds for a handshake through the relay.
            nav = RemoteNavigator(RemoteConfig(f"{scheme}://127.0.0.1:{relay.port}",
                                               token=TOKEN, connect_timeout_s=20.0,
                                               ca_file=pair[0] if scheme == "wss" else None))
            nav.connect()
            nav.close()
            relay.close()
            seen = bytes(relay.seen)
            assert (b"GET / HTTP/1.1" in seen) is expect_token
            assert (TOKEN.encode() in _unmasked_first_frame(seen)) is expect_token


def _unmasked_first_frame(seen: bytes) -> bytes:
    """The payload of the first WebSocket frame after the HTTP upgrade, unmasked (a client's
    frames are XORed with a key sent in the clear: masking hides nothing)."""
    head_end = seen.find(b"\r\n\r\n")
    if head_end < 0:
        return b""
    frame = seen[head_end + 4:]
    length, at = frame[1] & 0x7F, 2
    if length == 126:
        length, at = int.from_bytes(frame[2:4], "big"), 4
    key, payload = frame[at:at + 4], frame[at + 4:at + 4 + length]
    return bytes(b ^ key[i % 4] for i, b in enumerate(payload))


class _Relay:
    """A TCP relay on loopback that keeps a copy of every byte the client sends."""

    def __init__(self, upstream: int) -> None:
        self.seen = bytearray()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        self._upstream = upstream
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        client, _ = self._listener.accept()
        server = socket.create_connection(("127.0.0.1", self._upstream))
        threading.Thread(target=self._pipe, args=(server, client, False), daemon=True).start()
        self._pipe(client, server, True)

    def _pipe(self, src: socket.socket, dst: socket.socket, record: bool) -> None:
        try:
            while data := src.recv(65536):
                if record:
                    self.seen += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._thread.join(timeout=5)
        self._listener.close()


def test_tls_configuration_mistakes_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"tls_cert and server\.tls_key go together"):
        ServerConfig("null", PRESET, null_factory(PRESET, {}), tls_key="k.pem")
    config = ServerConfig("null", PRESET, null_factory(PRESET, {}), tls_cert=tmp_path / "no.crt",
                          tls_key=tmp_path / "no.key")
    with pytest.raises(ConfigError, match="cannot load"):
        NavigatorServer(config)
    with pytest.raises(ConfigError, match=r"ca_file is for wss:// servers"):
        RemoteConfig("ws://127.0.0.1:1", ca_file="ca.pem")
    with pytest.raises(ConfigError, match=r"remote\.ca_file: cannot load"):
        RemoteNavigator(RemoteConfig("wss://127.0.0.1:1", ca_file=tmp_path / "missing.pem"))
