"""The navigator server: WebSocket + msgpack, a navigator per session, inference off the loop.

Before a client has authenticated it may send one frame of at most ``HELLO_FRAME_BYTES``
within ``hello_timeout_s``; only then does the connection take frames of ``max_frame_bytes``.
Every frame is decoded within bounds (objects, depth, lengths) and every field is checked
(protocol.SCHEMA) before use; frames above a few KiB are decoded off the event loop. Sessions,
open connections, messages and bytes per second per session and failed authentications per
address are limited (``ServerConfig``; docs/deployment.md, "Security"). With ``tls_cert`` and
``tls_key`` the server speaks wss:// only, and accepts TCP itself (:class:`TlsListener`): a
connection counts among ``max_connections`` from its accept, its TLS layer (asyncio's, with a
256 KiB buffer) is made only once the client has sent a first byte, and the first byte and the
TLS handshake must come within ``hello_timeout_s`` of the accept.

A session reads and writes its connection through a :class:`Channel` (receive, send, close
with a code and reason, the peer's address): our own ``websockets`` server here, or Starlette
inside a Ray Serve replica (``ray_replica.py``, :meth:`NavigatorServer.handle`), so that both
run the same session.

Batching (``ServerConfig.max_batch`` > 1, off by default): the infer requests of sessions whose
navigators share a batch entry point (``ports.navigator.batch_entry``) wait in one queue on the
event loop; a pass over up to ``max_batch`` of them starts in a worker once that many wait,
once every session of the entry point waits (no company can come), or ``batch_window_s``
after the first arrived; one pass at a time per entry point (those arriving during a pass make
up the next). A session's next frame is read only once its request is
answered, so its requests stay in order; an error of one request goes to its session alone.

Logs (logger ``livevln.server``): INFO for each session opened and closed (peer, session id,
navigator, duration, requests served) and each episode reset; WARNING for each error sent to a
client (code and message; never a traceback to the client; at most one line a second per
session and code, with a count of the lines held back); ERROR with the traceback only for a
navigator or server bug; DEBUG for every request's timing (round, queue, inference and total
ms, batch, units returned), and every ``summary_every_s`` an INFO summary of each busy session.

The server's parts, one job each: ``channel`` (a connection as a session sees it),
``server_config`` (settings and limits, checked), ``auth`` (the token), ``limits`` (rates,
connection counts, authentication backoff), ``tls`` (wss://: the context and our own accept
loop), ``resources`` (descriptors, memory reclaimed); here the sessions, the batching and the
health check (``GET /healthz``: JSON); ``metrics`` (``GET /metrics``: Prometheus, with the
[metrics] extra; 501 and a one-line hint without it). Their public names are importable from
here too.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import http
import json
import logging
import math
import secrets
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from websockets.asyncio.server import Server as WsServer
from websockets.asyncio.server import ServerConnection, serve
from websockets.frames import CloseCode
from websockets.http11 import SERVER
from websockets.protocol import State
from websockets.server import ServerProtocol

from livevln import __version__
from livevln.adapters.transport.auth import about_token, token_matches
from livevln.adapters.transport.channel import Channel, ChannelClosed, Droppable, WebsocketsChannel
from livevln.adapters.transport.codec import jpeg_size, printable
from livevln.adapters.transport.limits import AuthBackoff, Connections, LogThrottle, TokenBucket
from livevln.adapters.transport.protocol import (
    HELLO_FRAME_BYTES,
    HELLO_LIMITS,
    MAX_TEXT_CHARS,
    SUPPORTED_VERSIONS,
    Error,
    Hello,
    Infer,
    Limits,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
    units_from_wire,
    units_to_wire,
)
from livevln.adapters.transport.resources import check_descriptors, malloc_trim, reclaim
from livevln.adapters.transport.server_config import NavigatorFactory, ServerConfig
from livevln.adapters.transport.tls import PreTls, TlsListener, backlog, server_ssl_context
from livevln.core.errors import LiveVLNError, RemoteProtocolError
from livevln.ports.navigator import (
    BatchInfer,
    Navigator,
    NavReply,
    NavRequest,
    Observation,
    batch_entry,
)

if TYPE_CHECKING:
    from livevln.adapters.transport.metrics import ServerMetrics

log = logging.getLogger("livevln.server")

# What tests, docs and the other transport modules import from here (defined in the modules
# this one was split into: channel, server_config, auth, tls, resources).
__all__ = ["Channel", "ChannelClosed", "NavigatorFactory", "NavigatorServer", "ServerConfig",
           "ServerStats", "ServerThread", "WebsocketsChannel", "request_from_wire",
           "server_ssl_context", "token_matches"]


INLINE_DECODE_BYTES = 4 * 1024
"""Frames up to this size are decoded on the event loop; larger ones in the decode pool."""


OVERSIZED_LINGER_S = 1.0
"""How long a connection whose first frame was oversized stays open, unread, for its peer to
read the close (1009) before it is dropped."""

HEAVY_FRACTION = 4
"""A request whose JPEG claims over ``max_image_pixels / HEAVY_FRACTION`` pixels is a big one:
at most half the workers decode big ones at once. 4 sessions sending 2048x2048 progressive
JPEGs held all 4 workers, and a robot's 640x480 frames waited for one (p50 45 ms)."""


TRIM_EVERY_S = 1.0
TRIM_AFTER_CONNECTIONS = 256
"""Every ``TRIM_EVERY_S``, once connections were opened or closed this many times since the
last time, memory is reclaimed: a full garbage collection (a TLS handshake that failed leaves
its SSLProtocol, 256 KiB of buffer, in a cycle through its exception's traceback, which only
the collector frees) and glibc's ``malloc_trim`` (the heap a burst leaves full of holes is
handed back; 25 ms for 120 MB here), in a thread. After 3,000 TLS handshakes begun and
dropped: RSS +83 MB left without either, +2 MB with both."""

WS_OPTIONS: dict[str, Any] = {"max_queue": 2, "ping_interval": 20.0, "ping_timeout": 20.0,
                              "close_timeout": 10.0, "write_limit": 2**15}
"""The WebSocket connection's options, the same on our ws:// and wss:// listeners (frames are
limited to HELLO_FRAME_BYTES until the hello is accepted; no compression)."""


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
    bucket: TokenBucket  # messages
    inflow: TokenBucket  # bytes
    pixels: TokenBucket  # JPEG pixels
    violations: TokenBucket  # frames dropped for the rate, before the session is closed
    peer: str = "?"
    opened: float = 0.0  # monotonic
    navigator: Navigator | None = None
    entry: BatchInfer | None = None  # the navigator's batch entry point, if it has one
    delay: Callable[[Infer, int], float] | None = None
    requests: int = 0
    errors: int = 0
    window: _Timings = field(default_factory=_Timings)  # since the last summary
    window_start: float = 0.0


@dataclass(slots=True)
class _Waiting:
    """An infer request waiting for its batch's pass; its answer goes to ``future``."""

    session: _Session
    message: Infer
    received: float  # monotonic, when its frame came in
    enqueued: float  # monotonic, when it joined the queue (its window starts)
    future: asyncio.Future[Reply | Error]


@dataclass(slots=True)
class _BatchQueue:
    """The requests waiting for one batch entry point, and whether its pass runs."""

    entry: BatchInfer
    waiting: list[_Waiting] = field(default_factory=list)
    timer: asyncio.TimerHandle | None = None
    running: list[_Waiting] | None = None  # the batch whose model pass runs


@dataclass(slots=True)
class ServerStats:
    sessions_opened: int = 0
    sessions_active: int = 0
    requests: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    connections_shed: int = 0  # unauthenticated connections dropped to stay under the limits
    accept_failures: int = 0  # accept() failing for want of descriptors (EMFILE, ENFILE)


class NavigatorServer:
    """Serves one navigator kind to many robot sessions (protocol: docs/deployment.md)."""

    def __init__(self, config: ServerConfig, session_prefix: str = "") -> None:
        self.config = config
        self.stats = ServerStats()
        self.session_prefix = session_prefix  # before each session id (a replica's name)
        self._ssl = (None if config.tls_cert is None or config.tls_key is None
                     else server_ssl_context(config.tls_cert, config.tls_key))
        self._pool = ThreadPoolExecutor(max_workers=config.workers,
                                        thread_name_prefix="livevln-infer")
        self._decoder = ThreadPoolExecutor(max_workers=2, thread_name_prefix="livevln-decode")
        # Requests whose JPEG is big (over max_image_pixels / HEAVY_FRACTION) take one of
        # half the workers: the rest stay free for the others' frames.
        self._heavy = asyncio.Semaphore(max(1, config.workers // 2))
        self._limits = Limits(max_frame_bytes=config.max_frame_bytes,
                              horizon=config.preset.horizon,
                              max_image_pixels=config.max_image_pixels)
        self._auth = AuthBackoff(config.auth_backoff_s, config.auth_backoff_max_s)
        self._connections: Connections[Droppable] = Connections()
        self._throttle = LogThrottle(1.0)
        self._exhausted = 0  # accept() failures since descriptors last ran out
        self._halt = threading.Event()  # set on stop: wakes workers out of simulated time
        self._stop: asyncio.Event | None = None
        self._queues: dict[int, _BatchQueue] = {}  # by id() of the batch entry point
        self._sessions: dict[int, _Session] = {}  # the authenticated ones, by id()
        self._passes: set[asyncio.Task[None]] = set()
        self._tracked = self._connection_class()
        self._tls: TlsListener | None = None  # wss://: our own accept loop, while serving
        self.bound_port: int | None = None
        self._started = time.monotonic()
        self._metrics = _server_metrics(self.stats, config.name)

    # ---- HTTP side -----------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """What ``GET /healthz`` answers (as JSON)."""
        return {"ok": True, "navigator": self.config.name, "grammar": self.config.preset.name,
                "sessions": self.stats.sessions_active, "requests": self.stats.requests,
                "errors": sum(self.stats.errors.values()), "version": __version__,
                "uptime_s": round(time.monotonic() - self._started, 3)}

    def _process_request(self, connection: ServerConnection, request: Any) -> Any:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return _respond(connection, http.HTTPStatus.OK, json.dumps(self.health()) + "\n",
                            "application/json")
        if path == "/metrics":
            if self._metrics is None:
                return connection.respond(http.HTTPStatus.NOT_IMPLEMENTED, METRICS_HINT + "\n")
            return _respond(connection, http.HTTPStatus.OK, self._metrics.exposition(),
                            self._metrics.content_type)
        return None

    # ---- connections and descriptors -----------------------------------------------------

    def _connection_class(self) -> type[ServerConnection]:
        """A ServerConnection that tells the server when its socket opens and closes."""
        server = self

        class _Tracked(ServerConnection):
            pending: PreTls | None = None  # wss://: the TCP connection, counted since accept

            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                super().connection_made(transport)
                self.channel = WebsocketsChannel(self)
                if self.pending is None:
                    server._opened(self.channel)
                else:  # the TLS handshake is done: the channel stands for the connection
                    self.pending.channel = self.channel
                    server._connections.replace(self.pending, self.channel)

            def connection_lost(self, exc: Exception | None) -> None:
                server._connections.closed(self.channel)
                super().connection_lost(exc)

            def data_received(self, data: bytes) -> None:
                super().data_received(data)
                sent = self.protocol.close_sent
                if (sent is not None and sent.code == CloseCode.MESSAGE_TOO_BIG
                        and self.transport.is_reading()
                        and not server._connections.is_authenticated(self.channel)):
                    # The rest of an oversized first frame is never read (reading and
                    # discarding 16 MiB took the loop 17 ms): the close frame has gone out; a
                    # second later the connection is dropped. A session's oversized frame is
                    # read to its end, so that its robot reads the 1009 and says why.
                    self.transport.pause_reading()
                    self.loop.call_later(OVERSIZED_LINGER_S, self.transport.abort)

        return _Tracked

    def _opened(self, conn: Droppable) -> None:
        now = time.monotonic()
        if self._exhausted:
            held = self._throttle.allow("descriptors-back", now, every_s=60.0)
            if held is not None:
                log.info("accepting connections again after %d failed accepts", self._exhausted)
            self._exhausted = 0
        self._connections.opened(conn, now)
        over = self._connections.count - self.config.max_connections
        if over > 0:
            self._shed(self._victims(over),
                       f"over max_connections={self.config.max_connections}", now)

    def _victims(self, n: int, opened_before: float | None = None) -> list[Droppable]:
        """Up to ``n`` unauthenticated connections to drop (only those opened before
        ``opened_before`` when given): wss:// sockets whose TLS handshake is not done first,
        then the rest, the oldest first in each. A flood of sockets that never finish their
        TLS handshake thus never pushes out a connection that has finished its own (a
        /healthz probe, a robot about to send its hello)."""
        out: list[Droppable] = []
        if self._tls is not None:
            out.extend(self._tls.oldest(n, opened_before))
        if len(out) < n:
            rest = self._connections.oldest_unauthenticated(n + len(out), opened_before)
            chosen = set(map(id, out))
            out.extend(c for c in rest if id(c) not in chosen)
        return out[:n]

    def _shed(self, victims: list[Droppable], why: str, now: float) -> None:
        for conn in victims:
            self._connections.authenticated(conn)  # counted once, even if abort is slow
            with contextlib.suppress(Exception):
                conn.abort()
        self.stats.connections_shed += len(victims)
        held = self._throttle.allow(f"shed:{why}", now) if victims else None
        if held is not None:
            log.warning("dropped %d unauthenticated connection(s) %s (%d open)%s", len(victims),
                        why, self._connections.count,
                        f"; {held} such lines held back" if held else "")

    def _loop_error(self, previous: Any) -> Callable[[asyncio.AbstractEventLoop,
                                                      dict[str, Any]], None]:
        """The loop's exception handler: accept() out of descriptors (asyncio retries it
        every second) is logged once a minute at most, and sheds the unauthenticated
        connections older than a second; anything else goes to the previous handler."""

        def handle(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
            exc = context.get("exception")
            if isinstance(exc, OSError) and exc.errno in (errno.EMFILE, errno.ENFILE):
                self._out_of_descriptors(exc)
                return
            if previous is not None:
                previous(loop, context)
            else:
                loop.default_exception_handler(context)

        return handle

    def _out_of_descriptors(self, exc: OSError) -> None:
        """accept() failed for want of descriptors: logged once a minute at most; the
        unauthenticated connections older than a second are dropped."""
        self.stats.accept_failures += 1
        self._exhausted += 1
        now = time.monotonic()
        held = self._throttle.allow("descriptors", now, every_s=60.0)
        if held is not None:
            log.warning("out of file descriptors (%s): new connections wait; existing "
                        "sessions are served; dropping unauthenticated connections "
                        "older than 1 s%s", errno.errorcode.get(exc.errno or 0, exc),
                        f" ({held} more failed accepts in the last minute)" if held else "")
        self._shed(self._victims(self._connections.unauthenticated, opened_before=now - 1.0),
            "for want of file descriptors", now)

    # ---- wss:// ----------------------------------------------------------------------------

    def _new_connection(self, server: WsServer, pending: PreTls) -> ServerConnection:
        """The WebSocket connection of a wss:// socket whose TLS handshake is done (the
        ServerConnection that websockets' serve() would make)."""
        protocol = ServerProtocol(max_size=HELLO_FRAME_BYTES, logger=server.logger)
        connection = self._tracked(protocol, server, **WS_OPTIONS)
        connection.pending = pending  # type: ignore[attr-defined]
        return connection

    async def _tls_connection(self, connection: ServerConnection) -> None:
        """A wss:// connection once its TLS handshake is done, as websockets' serve() runs
        one: the WebSocket handshake within ``hello_timeout_s``, then the session."""
        server = connection.server
        try:
            async with asyncio.timeout(self.config.hello_timeout_s):
                await connection.handshake(self._process_request, None, SERVER)
            if connection.protocol.state is not State.OPEN:
                connection.transport.abort()
                return
            server.all_connections.add(connection)
            connection.start_keepalive()
            try:
                async with connection:
                    await self._handler(connection)
            except Exception:
                log.error("connection handler failed", exc_info=True)
            finally:
                server.all_connections.discard(connection)
        except Exception:  # the handshake timed out or failed: nothing is left open
            connection.transport.abort()
        finally:
            task = asyncio.current_task()
            if task is not None:
                server.handler_tasks.discard(task)

    # ---- one WebSocket session -----------------------------------------------------------

    async def _send_error(self, ws: Channel, code: str, message: str,
                          round_: int | None = None, session: _Session | None = None) -> None:
        if len(message) > MAX_TEXT_CHARS:
            message = message[:MAX_TEXT_CHARS - 3] + "..."
        self.stats.errors[code] = self.stats.errors.get(code, 0) + 1
        if session is not None:
            session.errors += 1
        key = f"{'-' if session is None else session.id}:{code}"
        held = self._throttle.allow(key, time.monotonic())
        if held is not None:
            log.warning("session %s (%s): error %s sent%s: %s%s",
                        "-" if session is None else session.id, _peer(ws), code,
                        "" if round_ is None else f" for round {round_}",
                        printable(message, 1_000),
                        f" ({held} more since the last line)" if held else "")
        with contextlib.suppress(ChannelClosed):
            await ws.send(encode(Error(code, message, round_)))

    async def _refuse(self, ws: Channel, code: str, message: str, close_code: int,
                      reason: str) -> None:
        await self._send_error(ws, code, message)
        await ws.close(close_code, reason)

    async def _hello(self, ws: Channel) -> Hello | None:
        """The client's hello, authenticated; None when refused (the reason sent and logged)."""
        cfg = self.config
        host = _host(ws)
        try:
            first = await asyncio.wait_for(ws.recv(), cfg.hello_timeout_s)
        except (TimeoutError, ChannelClosed) as exc:
            oversized = isinstance(exc, ChannelClosed) and exc.oversized
            if oversized:  # reset at once: reading the rest to its end would cost as much
                ws.abort()
            log.info("connection from %s dropped before its hello (%s)", _peer(ws),
                     "timeout" if isinstance(exc, TimeoutError) else
                     f"a first frame over {HELLO_FRAME_BYTES} bytes" if oversized else "closed")
            return None
        try:
            if not isinstance(first, bytes):
                raise RemoteProtocolError("the first message must be a binary hello")
            hello = decode(first, HELLO_LIMITS)  # at most 64 KiB and 64 objects: at once
            if not isinstance(hello, Hello):
                raise RemoteProtocolError("the first message must be a hello")
        except RemoteProtocolError as exc:
            if about_token(exc):
                await self._wrong_token(ws, host)
            else:
                await self._refuse(ws, "malformed", str(exc), 1002, "malformed hello")
            return None
        if hello.protocol_version not in SUPPORTED_VERSIONS:
            await self._refuse(ws, "version", "server speaks protocol "
                                              f"{', '.join(map(str, SUPPORTED_VERSIONS))}, "
                                              f"client {hello.protocol_version}", 1002,
                               "protocol version")
            return None
        if cfg.token and not token_matches(hello.token, cfg.token):
            await self._wrong_token(ws, host)
            return None
        return hello  # a right token is never held back, whatever its address did before

    async def _wrong_token(self, ws: Channel, host: str) -> None:
        """Refuse a wrong (or missing, or malformed) token: at once the first time; while
        its address backs off after earlier ones, once its backoff is over, so that a guesser
        gets an answer every backoff at most, per connection it holds open."""
        now = time.monotonic()
        wait = self._auth.wait_s(host, now)
        backoff = self._auth.failed(host, now)
        if wait > 0:
            await self._pause(min(wait, self.config.auth_backoff_max_s))
        await self._refuse(ws, "bad_token", "the token is missing or wrong"
                           + (f"; this address's next wrong token is answered after "
                              f"{backoff:.1f} s" if backoff else ""), 1008, "bad token")

    async def _handler(self, conn: ServerConnection) -> None:
        """A connection of our own ``websockets`` server (counted since its socket opened)."""
        channel = getattr(conn, "channel", None)
        await self._session(channel if isinstance(channel, WebsocketsChannel)
                            else WebsocketsChannel(conn))

    async def handle(self, channel: Channel) -> None:
        """Serve one connection that another WebSocket server accepted (Ray Serve's
        Starlette, ``ray_replica.py``): the same session as on our own server, counted among
        the open connections while it lasts. Runs on that server's event loop; without
        :meth:`serve`, :meth:`shutdown` ends the workers."""
        if self._stop is None:
            self._stop = asyncio.Event()
        self._opened(channel)
        try:
            await self._session(channel)
        finally:
            self._connections.closed(channel)

    def sessions(self) -> dict[str, int]:
        """The open sessions: id -> requests served."""
        return {s.id: s.requests for s in list(self._sessions.values())}

    async def _session(self, ws: Channel) -> None:
        cfg = self.config
        hello = await self._hello(ws)
        if hello is None:
            return
        if self.stats.sessions_active >= cfg.max_sessions:
            await self._refuse(ws, "busy", f"the server serves at most {cfg.max_sessions} "
                                           "sessions at once; retry later", 1013, "busy")
            return
        self._connections.authenticated(ws)
        ws.limit_frames(4 * cfg.max_frame_bytes)  # over 4x: closed with 1009
        opened = time.monotonic()
        session = _Session(id=self.session_prefix + secrets.token_hex(4), peer=_peer(ws),
                           opened=opened,
                           window_start=opened,
                           bucket=TokenBucket(cfg.rate_per_s, float(cfg.rate_burst)),
                           inflow=TokenBucket(cfg.rate_bytes_per_s,
                                              max(cfg.rate_bytes_per_s,
                                                  2.0 * cfg.max_frame_bytes)),
                           pixels=TokenBucket(cfg.rate_pixels_per_s,
                                              max(cfg.rate_pixels_per_s,
                                                  2.0 * cfg.max_image_pixels)),
                           violations=TokenBucket(1.0, float(cfg.max_rate_violations)))
        self.stats.sessions_opened += 1
        self.stats.sessions_active += 1
        self._sessions[id(session)] = session
        log.info("session %s opened from %s (client %s, navigator %s)", session.id,
                 session.peer, printable(hello.client), cfg.name)
        try:
            version = hello.protocol_version  # the client's: answered in its own
            await ws.send(encode(Welcome(version, session.id, cfg.name, cfg.preset.name,
                                         cfg.preset.horizon, cfg.max_frame_bytes, True,
                                         list(cfg.inputs), cfg.time_scale), version))
            while True:
                try:
                    async with asyncio.timeout(cfg.idle_timeout_s):
                        data = await ws.recv()
                except TimeoutError:
                    log.info("session %s: no message for %g s: closing it", session.id,
                             cfg.idle_timeout_s)
                    await ws.close(1000, "idle timeout")
                    break
                pixels = await self._on_message(ws, session, data)
                now = time.monotonic()
                owed = max(session.inflow.take(len(data), now),
                           session.pixels.take(pixels, now) if pixels else 0.0)
                if owed > 0:  # read this session more slowly: TCP pushes back on its sender
                    await self._pause(owed)
        except ChannelClosed:
            pass
        except Exception:  # a bug of ours: the traceback stays here, the client gets a code
            log.exception("session %s: server error", session.id)
            await self._send_error(ws, "internal", "server error", session=session)
            await ws.close(1011, "server error")
        finally:
            self.stats.sessions_active -= 1
            del self._sessions[id(session)]
            for queue in list(self._queues.values()):  # those left may all be waiting now
                self._kick(queue)
            log.info("session %s closed (%s, navigator %s, %.1f s, %d requests served, "
                     "%d errors, close code %s)", session.id, session.peer, cfg.name,
                     time.monotonic() - session.opened, session.requests, session.errors,
                     ws.close_code)

    async def _pause(self, seconds: float) -> None:
        """Wait, unless the server stops meanwhile."""
        assert self._stop is not None
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), seconds)

    async def _decode(self, data: bytes) -> Any:
        """Decode a frame within the session's limits; a large one off the event loop."""
        if len(data) <= INLINE_DECODE_BYTES:
            return decode(data, self._limits)
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._decoder, decode, data, self._limits)

    async def _on_message(self, ws: Channel, session: _Session, data: Any) -> int:
        """Handle one message; the pixels of the JPEG it had decoded, if any (0 else)."""
        cfg = self.config
        received = time.monotonic()
        if not session.bucket.allow(received):
            if not session.violations.allow(received):
                await self._send_error(ws, "rate_limited",
                                       f"more than {cfg.max_rate_violations} messages dropped "
                                       f"for the rate limit ({cfg.rate_per_s:g} per second, "
                                       f"burst {cfg.rate_burst}): closing the session",
                                       session=session)
                # Its frames queued unread keep the close handshake from completing: it gets
                # the close frame, then the connection is dropped.
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(ws.close(1008, "rate limit"), OVERSIZED_LINGER_S)
                ws.abort()
                raise ChannelClosed(1008)
            await self._send_error(ws, "rate_limited",
                                   f"more than {cfg.rate_per_s:g} messages per second (burst "
                                   f"{cfg.rate_burst}): this one was dropped", session=session)
            return 0
        if isinstance(data, str):
            await self._send_error(ws, "malformed", "text frames are not accepted; send msgpack",
                                   session=session)
            return 0
        if len(data) > cfg.max_frame_bytes:
            await self._send_error(ws, "frame_too_large",
                                   f"frame of {len(data)} bytes exceeds the limit of "
                                   f"{cfg.max_frame_bytes}", session=session)
            return 0
        try:
            message = await self._decode(data)
        except RemoteProtocolError as exc:
            await self._send_error(ws, "malformed", str(exc), getattr(exc, "round", None),
                                   session=session)
            return 0
        loop = asyncio.get_running_loop()
        if isinstance(message, Reset):
            session.entry = None
            try:
                session.navigator = await loop.run_in_executor(self._pool, cfg.factory, message)
                session.navigator.reset()
                session.delay = cfg.delay(message) if cfg.delay else None
            except (LiveVLNError, ValueError, KeyError, TypeError) as exc:
                session.navigator = None
                await self._send_error(ws, "bad_episode", f"cannot start the episode: {exc}",
                                       session=session)
                return 0
            except Exception as exc:  # never a traceback to the client
                session.navigator = None
                log.exception("session %s: navigator factory failed", session.id)
                await self._send_error(ws, "internal", f"navigator failed: {type(exc).__name__}",
                                       session=session)
                return 0
            session.entry = batch_entry(session.navigator)
            episode = message.episode
            log.info("session %s: episode %s (index %s, seed %s) ready in %.1f ms", session.id,
                     printable(str(episode.get("episode_id", "-"))), message.index,
                     message.seed,
                     1000 * (time.monotonic() - received))
            await ws.send(encode(Ready(session.id)))
        elif isinstance(message, Infer):
            if session.navigator is None:
                await self._send_error(ws, "no_episode", "send a reset before infer",
                                       message.round, session=session)
                return 0
            self.stats.requests += 1
            session.requests += 1
            pixels = _pixels(message)
            if pixels > self.config.max_image_pixels // HEAVY_FRACTION:
                async with self._heavy:  # at most half the workers on big images
                    reply = await self._answer(session, message, received)
            else:
                reply = await self._answer(session, message, received)
            if isinstance(reply, Error):
                await self._send_error(ws, reply.code, reply.message, reply.round, session)
            else:
                with contextlib.suppress(ChannelClosed):
                    await ws.send(encode(reply))
                self._log_timing(session, reply)  # after the reply: logging never delays it
            return pixels
        else:
            await self._send_error(ws, "malformed",
                                   f"a client may not send {type(message).__name__.lower()}",
                                   session=session)
        return 0

    def _log_timing(self, session: _Session, reply: Reply) -> None:
        timing = reply.timing
        log.debug("session %s round %s: queue %.1f ms, inference %.1f ms, total %.1f ms, "
                  "batch %d, %d units", session.id, reply.round, 1000 * timing["queue_s"],
                  1000 * timing["infer_s"], 1000 * timing["server_s"], timing["batch"],
                  len(reply.units))
        session.window.add(timing["server_s"])
        if self._metrics is not None:
            self._metrics.observe(timing)
        every = self.config.summary_every_s
        now = time.monotonic()
        if every is not None and now - session.window_start >= every:
            log.info("session %s: %s in the last %.0f s (%d in all)", session.id,
                     session.window.describe(), now - session.window_start, session.requests)
            session.window, session.window_start = _Timings(), now

    async def _answer(self, session: _Session, message: Infer, received: float
                      ) -> Reply | Error:
        """The reply to one infer request: alone in a worker, or in a batch's pass."""
        loop = asyncio.get_running_loop()
        entry = session.entry if self.config.max_batch > 1 else None
        if entry is None:
            return await loop.run_in_executor(self._pool, self._infer, session, message,
                                              received)
        queue = self._queues.get(id(entry))
        if queue is None:
            queue = self._queues[id(entry)] = _BatchQueue(entry)
        future: asyncio.Future[Reply | Error] = loop.create_future()
        queue.waiting.append(_Waiting(session, message, received, time.monotonic(), future))
        self._kick(queue)
        return await future

    def _kick(self, queue: _BatchQueue) -> None:
        """Start the queue's next pass if it is due (max_batch waiting, or the first one's
        window over, or every session of its entry point waiting) and none runs; else make sure a
        timer looks again when it is due."""
        cfg = self.config
        queue.waiting = [w for w in queue.waiting if not w.future.done()]  # sessions gone
        if queue.running is not None:
            return  # the pass's end looks again
        if not queue.waiting:
            if queue.timer is not None:
                queue.timer.cancel()
            if self._queues.get(id(queue.entry)) is queue:
                del self._queues[id(queue.entry)]
            return
        wait = queue.waiting[0].enqueued + cfg.batch_window_s - time.monotonic()
        if len(queue.waiting) < cfg.max_batch and wait > 0 and self._could_join(queue):
            if queue.timer is None:
                queue.timer = asyncio.get_running_loop().call_later(wait, self._due, queue)
            return
        if queue.timer is not None:
            queue.timer.cancel()
            queue.timer = None
        batch, queue.waiting = queue.waiting[:cfg.max_batch], queue.waiting[cfg.max_batch:]
        queue.running = batch
        task = asyncio.get_running_loop().create_task(self._pass(queue, batch))
        self._passes.add(task)
        task.add_done_callback(self._passes.discard)

    def _could_join(self, queue: _BatchQueue) -> bool:
        """Whether a session of this entry point could still join the pass: one not waiting
        already (a lone robot never waits for a company that cannot come)."""
        members = sum(1 for s in self._sessions.values() if s.entry is queue.entry)
        return members > len(queue.waiting)

    def _due(self, queue: _BatchQueue) -> None:
        queue.timer = None
        self._kick(queue)

    async def _pass(self, queue: _BatchQueue, batch: list[_Waiting]) -> None:
        """Run one pass in a worker; each reply is handed to its session as soon as it is
        ready (a simulated delay may hold one longer than another)."""
        loop = asyncio.get_running_loop()

        def deliver(waiting: _Waiting, answer: Reply | Error) -> None:
            loop.call_soon_threadsafe(_settle, waiting.future, answer)

        def model_done() -> None:  # the model is free: the next pass may start
            loop.call_soon_threadsafe(self._free, queue, batch)

        why = "server error"
        try:
            await loop.run_in_executor(self._pool, self._infer_batch, queue.entry, batch,
                                       deliver, model_done)
        except Exception:
            if self._halt.is_set():  # the pool is shut down
                why = "the server is stopping"
            else:
                log.exception("a pass of %d requests failed", len(batch))
        finally:
            for waiting in batch:  # none is left waiting, whatever happened
                _settle(waiting.future, Error("internal", why, waiting.message.round))
            self._free(queue, batch)

    def _free(self, queue: _BatchQueue, batch: list[_Waiting]) -> None:
        """The model pass of ``batch`` is over: the queue's next may start."""
        if queue.running is batch:
            queue.running = None
            self._kick(queue)

    def _infer(self, session: _Session, message: Infer, received: float) -> Reply | Error:
        """One request alone (in a worker thread)."""
        started = time.monotonic()
        try:
            request = request_from_wire(message)
            assert session.navigator is not None
            result: NavReply | Exception = session.navigator.infer(request)
        except Exception as exc:
            result = exc
        model_s = time.monotonic() - started
        answer = self._checked(session, message, result)
        if isinstance(answer, Error):
            return answer
        wanted, nav_reply = answer
        return self._finish(message, nav_reply, received, started, model_s, wanted, 1)

    def _infer_batch(self, entry: BatchInfer, batch: list[_Waiting],
                     deliver: Callable[[_Waiting, Reply | Error], None],
                     model_done: Callable[[], None]) -> None:
        """One pass over a batch's requests (in a worker thread): each answer is delivered
        once ready, in the order of their simulated delays."""
        started = time.monotonic()
        items: list[tuple[_Waiting, NavRequest]] = []
        for waiting in batch:
            try:
                items.append((waiting, request_from_wire(waiting.message)))
            except Exception as exc:
                failed = self._checked(waiting.session, waiting.message, exc)
                assert isinstance(failed, Error)
                deliver(waiting, failed)
        results: list[NavReply | Exception] = []
        if items:
            try:
                pairs = []
                for waiting, request in items:
                    assert waiting.session.navigator is not None
                    pairs.append((waiting.session.navigator, request))
                results = entry.infer_batch(pairs)
                if len(results) != len(items):
                    raise RuntimeError(f"{len(results)} replies to {len(items)} requests")
            except Exception as exc:  # the batch entry point broke its contract
                log.exception("batch of %d requests failed", len(items))
                results = [exc] * len(items)
        model_s = time.monotonic() - started
        model_done()
        ready: list[tuple[float, _Waiting, NavReply]] = []
        for (waiting, _), result in zip(items, results, strict=True):
            answer = self._checked(waiting.session, waiting.message, result)
            if isinstance(answer, Error):
                deliver(waiting, answer)
            else:
                ready.append((answer[0], waiting, answer[1]))
        ready.sort(key=lambda r: r[0])  # the shortest simulated delay first
        for wanted, waiting, nav_reply in ready:
            try:
                reply = self._finish(waiting.message, nav_reply, waiting.received, started,
                                     model_s, wanted, len(items))
            except Exception as exc:  # this reply alone: the others of the pass still go
                log.exception("session %s: reply to round %s failed", waiting.session.id,
                              waiting.message.round)
                reply = Error("internal", f"reply failed: {type(exc).__name__}",
                              waiting.message.round)
            deliver(waiting, reply)

    def _checked(self, session: _Session, message: Infer, result: NavReply | Exception
                 ) -> tuple[float, NavReply] | Error:
        """The navigator's reply and the model time it should take in all (0: none
        simulated), or the typed error for its exception."""
        if isinstance(result, RemoteProtocolError):
            return Error("malformed", str(result), message.round)
        if isinstance(result, Exception):
            log.error("session %s: navigator failed on round %s", session.id, message.round,
                      exc_info=result)
            return Error("internal", f"navigator failed: {type(result).__name__}",
                         message.round)
        if session.delay is None:
            return 0.0, result
        try:
            wanted = session.delay(message, len(result.units))
        except Exception as exc:
            log.exception("session %s: simulated delay failed on round %s", session.id,
                          message.round)
            return Error("internal", f"delay failed: {type(exc).__name__}", message.round)
        return (0.0 if math.isnan(wanted) else min(wanted, self.config.max_delay_s)), result

    def _finish(self, message: Infer, nav_reply: NavReply, received: float, started: float,
                model_s: float, wanted: float, batch: int) -> Reply | Error:
        """The wire reply, once the simulated model time since ``started`` is over."""
        extra = started + wanted - time.monotonic()
        if extra > 0 and self._halt.wait(extra):
            # The server stops: a model time cut short is no reply.
            return Error("internal", "the server is stopping", message.round)
        done = time.monotonic()
        # The server's own fields win over a navigator's of the same name: a robot's runtime
        # goes by queue_s (the load-aware economy).
        own = {"queue_s": started - received, "infer_s": done - started, "model_s": model_s,
               "server_s": done - received}
        timing = {"batch": float(batch), **nav_reply.timing, **own}
        return Reply(message.round, units_to_wire(nav_reply.units), nav_reply.readable,
                     nav_reply.text, timing, nav_reply.fatal)

    # ---- running -------------------------------------------------------------------------

    async def serve(self, ready: threading.Event | None = None,
                    install_signals: bool = True) -> None:
        cfg = self.config
        self._stop = asyncio.Event()
        self._halt.clear()
        loop = asyncio.get_running_loop()
        if install_signals:  # SIGHUP too: a closed terminal stops the server as cleanly
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self.stop)
        previous = loop.get_exception_handler()
        loop.set_exception_handler(self._loop_error(previous))
        check_descriptors(cfg.max_connections)
        trimmer = loop.create_task(self._trim_after_bursts())
        try:
            if self._ssl is None:
                listening = serve(self._handler, cfg.host, cfg.port,
                                  process_request=self._process_request,
                                  max_size=HELLO_FRAME_BYTES, compression=None,
                                  open_timeout=cfg.hello_timeout_s,
                                  # A burst of connections waits in the kernel, not in SYN
                                  # resends (the default backlog of 100 cost a connect 1 s of
                                  # retries).
                                  backlog=backlog(cfg.max_connections),
                                  create_connection=self._tracked, **WS_OPTIONS)
            else:
                listener = self._tls = TlsListener(self, self._ssl)
                listening = WsServer(listener.create, self._tls_connection)
                listener.ws = listening
            async with listening as server:
                sock = next(iter(server.sockets))
                self.bound_port = int(sock.getsockname()[1])
                log.info("serving %s on %s://%s:%s", cfg.name, cfg.scheme, cfg.host,
                         self.bound_port)
                if ready is not None:
                    ready.set()
                await self._stop.wait()
                self._halt.set()
                server.close()
                await server.wait_closed()
        finally:
            self._halt.set()
            trimmer.cancel()
            self._tls = None
            loop.set_exception_handler(previous)
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._decoder.shutdown(wait=False, cancel_futures=True)

    async def _trim_after_bursts(self) -> None:
        """Reclaim memory after a burst of connections (see TRIM_AFTER_CONNECTIONS)."""
        trim = malloc_trim()
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(TRIM_EVERY_S)
            if self._connections.churn >= TRIM_AFTER_CONNECTIONS:
                self._connections.churn = 0
                await loop.run_in_executor(None, reclaim, trim)

    def stop(self) -> None:
        """Stop serving (from the server's loop): workers in simulated time wake at once."""
        self._halt.set()
        if self._stop is not None:
            self._stop.set()

    def shutdown(self) -> None:
        """End a server used through :meth:`handle` alone: workers in simulated time wake at
        once, queued work is dropped (:meth:`serve` does this itself when it returns)."""
        self._halt.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._decoder.shutdown(wait=False, cancel_futures=True)


METRICS_HINT = ("GET /metrics needs the prometheus-client package, which is not installed: "
                "pip install '.[metrics]' in a livevln checkout")


def _server_metrics(stats: ServerStats, name: str) -> ServerMetrics | None:
    """The server's Prometheus metrics, or None without prometheus-client (``/metrics``
    then answers 501 with ``METRICS_HINT``)."""
    try:
        from livevln.adapters.transport.metrics import ServerMetrics
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "prometheus_client":
            raise
        return None
    return ServerMetrics(lambda: stats, name)


def _respond(connection: ServerConnection, status: http.HTTPStatus, body: str | bytes,
             content_type: str) -> Any:
    """An HTTP answer to a plain GET, with its content type."""
    response = connection.respond(status, "")
    response.body = body.encode() if isinstance(body, str) else body
    del response.headers["Content-Type"], response.headers["Content-Length"]
    response.headers["Content-Type"] = content_type
    response.headers["Content-Length"] = str(len(response.body))
    return response


def _settle(future: asyncio.Future[Reply | Error], answer: Reply | Error) -> None:
    """Answer a waiting request, unless it is answered or its session is gone."""
    if not future.done():
        future.set_result(answer)


def _peer(ws: Channel) -> str:
    """The client's address as host:port (IPv6 in brackets)."""
    address = ws.remote_address
    if not isinstance(address, tuple) or len(address) < 2:
        return str(address)
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


def _host(ws: Channel) -> str:
    """The client's address without its port: what failed authentications are counted by."""
    address = ws.remote_address
    if isinstance(address, tuple) and address:
        return str(address[0])
    return str(address)


def _pixels(message: Infer) -> int:
    """The pixels of the request's JPEG (checked when its frame was decoded), or 0."""
    jpeg = message.frame.get("rgb_jpeg")
    if not isinstance(jpeg, bytes):
        return 0
    try:
        width, height = jpeg_size(jpeg)
    except RemoteProtocolError:
        return 0
    return width * height


def request_from_wire(message: Infer) -> NavRequest:
    """The navigator port's request from a decoded (hence checked) wire message."""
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
        try:
            self._loop.run_until_complete(self.server.serve(self._ready, install_signals=False))
        finally:
            self._loop.close()

    def __enter__(self) -> ServerThread:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("server did not start within 10 s")
        return self

    @property
    def url(self) -> str:
        return f"{self.server.config.scheme}://{self.server.config.host}:{self.server.bound_port}"

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop already ended
                self._loop.call_soon_threadsafe(self.server.stop)
        self._thread.join(timeout=10)
