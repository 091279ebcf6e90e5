"""The navigator server: WebSocket + msgpack, a navigator per session, inference off the loop.

Logs (logger ``livevln.server``): INFO for each session opened and closed (peer, session id,
navigator, duration, requests served) and each episode reset; WARNING for each error sent to a
client (code and message; never a traceback to the client); ERROR with the traceback only for a
navigator or server bug; DEBUG for every request's timing (round, queue, inference and total
ms, units returned), and every ``summary_every_s`` an INFO summary of each busy session.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import secrets
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from livevln.adapters.transport.protocol import (
    MAX_FRAME_BYTES,
    PROTOCOL_VERSION,
    Error,
    Hello,
    Infer,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
    units_from_wire,
    units_to_wire,
)
from livevln.core.errors import LiveVLNError, RemoteProtocolError
from livevln.core.validation import require_finite
from livevln.core.variants import NavigatorPreset
from livevln.ports.navigator import Navigator, NavRequest, Observation

log = logging.getLogger("livevln.server")

# Builds the session's navigator for an episode; may be slow (it runs in the worker pool).
NavigatorFactory = Callable[[Reset], Navigator]


@dataclass(slots=True)
class ServerConfig:
    name: str  # the navigator's name, stated in the handshake
    preset: NavigatorPreset
    factory: NavigatorFactory
    host: str = "127.0.0.1"
    port: int = 8765
    token: str = ""
    max_frame_bytes: int = MAX_FRAME_BYTES
    workers: int = 4
    hello_timeout_s: float = 5.0
    inputs: tuple[str, ...] = ("pose",)  # what the navigator needs in a frame
    # Simulated model time: built per episode from its reset, then (request, n_units) ->
    # the seconds a reply should take in all (the navigator's own time is subtracted).
    delay: Callable[[Reset], Callable[[Infer, int], float]] | None = None
    # Per-request timing is logged at DEBUG (10 requests/s per robot); each session's
    # requests are summed up at INFO at most this often (None: only when it closes).
    summary_every_s: float | None = 60.0

    def __post_init__(self) -> None:
        require_finite(self, "server")


@dataclass(slots=True)
class _Timings:
    """Server seconds of a run of requests: their count, sum and maximum."""

    n: int = 0
    total_s: float = 0.0
    max_s: float = 0.0

    def add(self, seconds: float) -> None:
        self.n += 1
        self.total_s += seconds
        self.max_s = max(self.max_s, seconds)

    def describe(self) -> str:
        if not self.n:
            return "no requests"
        return (f"{self.n} requests, server mean {1000 * self.total_s / self.n:.1f} ms, "
                f"max {1000 * self.max_s:.1f} ms")


@dataclass(slots=True)
class _Session:
    id: str
    peer: str = "?"
    opened: float = 0.0  # monotonic
    navigator: Navigator | None = None
    delay: Callable[[Infer, int], float] | None = None
    requests: int = 0
    errors: int = 0
    window: _Timings = field(default_factory=_Timings)  # since the last summary
    window_start: float = 0.0


@dataclass(slots=True)
class ServerStats:
    sessions_opened: int = 0
    sessions_active: int = 0
    requests: int = 0
    errors: dict[str, int] = field(default_factory=dict)


class NavigatorServer:
    """Serves one navigator kind to many robot sessions (protocol: docs/deployment.md)."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.stats = ServerStats()
        self._pool = ThreadPoolExecutor(max_workers=config.workers,
                                        thread_name_prefix="livevln-infer")
        self._stop: asyncio.Event | None = None
        self.bound_port: int | None = None

    # ---- HTTP side -----------------------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: Any) -> Any:
        if request.path == "/healthz":
            body = (f"ok {self.config.name} sessions={self.stats.sessions_active} "
                    f"requests={self.stats.requests}\n")
            return connection.respond(http.HTTPStatus.OK, body)
        return None

    # ---- one WebSocket session -----------------------------------------------------------

    async def _send_error(self, ws: ServerConnection, code: str, message: str,
                          round_: int | None = None, session: _Session | None = None) -> None:
        self.stats.errors[code] = self.stats.errors.get(code, 0) + 1
        if session is not None:
            session.errors += 1
        log.warning("session %s (%s): error %s sent%s: %s",
                    "-" if session is None else session.id, _peer(ws), code,
                    "" if round_ is None else f" for round {round_}", message)
        with contextlib.suppress(ConnectionClosed):
            await ws.send(encode(Error(code, message, round_)))

    async def _handler(self, ws: ServerConnection) -> None:
        cfg = self.config
        try:
            first = await asyncio.wait_for(ws.recv(), cfg.hello_timeout_s)
        except (TimeoutError, ConnectionClosed) as exc:
            log.info("connection from %s dropped before its hello (%s)", _peer(ws),
                     "timeout" if isinstance(exc, TimeoutError) else "closed")
            return
        try:
            hello = decode(first) if isinstance(first, bytes) else None
        except RemoteProtocolError as exc:
            await self._send_error(ws, "malformed", str(exc))
            await ws.close(1002, "malformed hello")
            return
        if not isinstance(hello, Hello):
            await self._send_error(ws, "malformed", "the first message must be a hello")
            await ws.close(1002, "expected hello")
            return
        if hello.protocol_version != PROTOCOL_VERSION:
            await self._send_error(ws, "version", f"server speaks protocol {PROTOCOL_VERSION}, "
                                                  f"client {hello.protocol_version}")
            await ws.close(1002, "protocol version")
            return
        if cfg.token and not secrets.compare_digest(hello.token, cfg.token):
            await self._send_error(ws, "bad_token", "the token is missing or wrong")
            await ws.close(1008, "bad token")
            return
        opened = time.monotonic()
        session = _Session(id=secrets.token_hex(4), peer=_peer(ws), opened=opened,
                           window_start=opened)
        self.stats.sessions_opened += 1
        self.stats.sessions_active += 1
        log.info("session %s opened from %s (client %s, navigator %s)", session.id,
                 session.peer, hello.client, cfg.name)
        try:
            await ws.send(encode(Welcome(PROTOCOL_VERSION, session.id, cfg.name, cfg.preset.name,
                                         cfg.preset.horizon, cfg.max_frame_bytes, True,
                                         list(cfg.inputs))))
            async for data in ws:
                await self._on_message(ws, session, data)
        except ConnectionClosed:
            pass
        except Exception:  # a bug of ours: the traceback stays here, the client gets a code
            log.exception("session %s: server error", session.id)
            await self._send_error(ws, "internal", "server error", session=session)
            await ws.close(1011, "server error")
        finally:
            self.stats.sessions_active -= 1
            log.info("session %s closed (%s, navigator %s, %.1f s, %d requests served, "
                     "%d errors, close code %s)", session.id, session.peer, cfg.name,
                     time.monotonic() - session.opened, session.requests, session.errors,
                     ws.close_code)

    async def _on_message(self, ws: ServerConnection, session: _Session, data: Any) -> None:
        received = time.monotonic()
        if isinstance(data, str):
            await self._send_error(ws, "malformed", "text frames are not accepted; send msgpack",
                                   session=session)
            return
        if len(data) > self.config.max_frame_bytes:
            await self._send_error(ws, "frame_too_large",
                                   f"frame of {len(data)} bytes exceeds the limit of "
                                   f"{self.config.max_frame_bytes}", session=session)
            return
        try:
            message = decode(data)
        except RemoteProtocolError as exc:
            await self._send_error(ws, "malformed", str(exc), session=session)
            return
        loop = asyncio.get_running_loop()
        if isinstance(message, Reset):
            try:
                session.navigator = await loop.run_in_executor(
                    self._pool, self.config.factory, message)
                session.navigator.reset()
            except (LiveVLNError, ValueError, KeyError, TypeError) as exc:
                session.navigator = None
                await self._send_error(ws, "bad_episode", f"cannot start the episode: {exc}",
                                       session=session)
                return
            except Exception as exc:  # never a traceback to the client
                log.exception("session %s: navigator factory failed", session.id)
                await self._send_error(ws, "internal", f"navigator failed: {type(exc).__name__}",
                                       session=session)
                return
            session.delay = self.config.delay(message) if self.config.delay else None
            episode = message.episode
            log.info("session %s: episode %s (index %s, seed %s) ready in %.1f ms", session.id,
                     episode.get("episode_id", "-") if isinstance(episode, dict) else "-",
                     message.index, message.seed, 1000 * (time.monotonic() - received))
            await ws.send(encode(Ready(session.id)))
        elif isinstance(message, Infer):
            if session.navigator is None:
                await self._send_error(ws, "no_episode", "send a reset before infer",
                                       message.round, session=session)
                return
            self.stats.requests += 1
            session.requests += 1
            reply = await loop.run_in_executor(self._pool, self._infer, session, message,
                                               received)
            if isinstance(reply, Error):
                await self._send_error(ws, reply.code, reply.message, reply.round, session)
                return
            with contextlib.suppress(ConnectionClosed):
                await ws.send(encode(reply))
            self._log_timing(session, reply)  # after the reply: logging never delays it
        else:
            await self._send_error(ws, "malformed",
                                   f"a client may not send {type(message).__name__.lower()}",
                                   session=session)

    def _log_timing(self, session: _Session, reply: Reply) -> None:
        timing = reply.timing
        log.debug("session %s round %s: queue %.1f ms, inference %.1f ms, total %.1f ms, "
                  "%d units", session.id, reply.round, 1000 * timing["queue_s"],
                  1000 * timing["infer_s"], 1000 * timing["server_s"], len(reply.units))
        session.window.add(timing["server_s"])
        every = self.config.summary_every_s
        now = time.monotonic()
        if every is not None and now - session.window_start >= every:
            log.info("session %s: %s in the last %.0f s (%d in all)", session.id,
                     session.window.describe(), now - session.window_start, session.requests)
            session.window, session.window_start = _Timings(), now

    def _infer(self, session: _Session, message: Infer, received: float) -> Reply | Error:
        started = time.monotonic()
        try:
            request = request_from_wire(message)
            assert session.navigator is not None
            nav_reply = session.navigator.infer(request)
        except RemoteProtocolError as exc:
            return Error("malformed", str(exc), message.round)
        except Exception as exc:
            log.exception("session %s: navigator failed on round %s", session.id, message.round)
            return Error("internal", f"navigator failed: {type(exc).__name__}", message.round)
        model_s = time.monotonic() - started
        if session.delay is not None:
            extra = session.delay(message, len(nav_reply.units)) - model_s
            if extra > 0:
                time.sleep(extra)
        done = time.monotonic()
        timing = {"queue_s": started - received, "infer_s": done - started, "model_s": model_s,
                  "server_s": done - received, **nav_reply.timing}
        return Reply(message.round, units_to_wire(nav_reply.units), nav_reply.readable,
                     nav_reply.text, timing)

    # ---- running -------------------------------------------------------------------------

    async def serve(self, ready: threading.Event | None = None,
                    install_signals: bool = True) -> None:
        self._stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self._stop.set)
        async with serve(self._handler, self.config.host, self.config.port,
                         process_request=self._process_request,
                         max_size=4 * self.config.max_frame_bytes) as server:
            sock = next(iter(server.sockets))
            self.bound_port = int(sock.getsockname()[1])
            log.info("serving %s on ws://%s:%s", self.config.name, self.config.host,
                     self.bound_port)
            if ready is not None:
                ready.set()
            await self._stop.wait()
            server.close()
            await server.wait_closed()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        if self._stop is not None:
            self._stop.set()


def _peer(ws: ServerConnection) -> str:
    """The client's address as host:port (IPv6 in brackets)."""
    address = ws.remote_address
    if not isinstance(address, tuple) or len(address) < 2:
        return str(address)
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


def request_from_wire(message: Infer) -> NavRequest:
    """The navigator port's request from a wire message; bad field types are the peer's fault."""
    if not isinstance(message.round, int) or not isinstance(message.frame, dict):
        raise RemoteProtocolError("infer: round must be an integer and frame a map")
    if not isinstance(message.t, int | float) or not isinstance(message.progress, int | float):
        raise RemoteProtocolError("infer: t and progress must be numbers")
    if not isinstance(message.steps_since_last, int):
        raise RemoteProtocolError("infer: steps_since_last must be an integer")
    obs = Observation(message.round, float(message.t), message.frame, message.steps_since_last)
    return NavRequest(message.round, obs, units_from_wire(message.pending),
                      float(message.progress), message.instruction)


class ServerThread:
    """A server on a background thread with its own event loop (tests, loopback runs)."""

    def __init__(self, server: NavigatorServer) -> None:
        self.server = server
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="livevln-server", daemon=True)
        self._loop: asyncio.AbstractEventLoop | None = None

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._loop.run_until_complete(self.server.serve(self._ready, install_signals=False))

    def __enter__(self) -> ServerThread:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("server did not start within 10 s")
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.server.bound_port}"

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self.server.stop)
        self._thread.join(timeout=10)
