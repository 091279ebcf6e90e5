"""wss://: the TLS context, and TCP accepted by the server itself (:class:`TlsListener`), so that a
connection counts among ``max_connections`` from its accept and gets a TLS layer only once its
first TLS record has come, within ``hello_timeout_s``."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import socket
import ssl
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, cast

from websockets.asyncio.server import Server as WsServer
from websockets.asyncio.server import ServerConnection

from livevln.adapters.transport.channel import WebsocketsChannel
from livevln.core.errors import ConfigError

if TYPE_CHECKING:
    from livevln.adapters.transport.server import NavigatorServer

log = logging.getLogger("livevln.server")


ACCEPT_BATCH = 16
"""wss://: connections accepted per wake-up of the listening socket."""


ACCEPT_RETRY_S = 1.0
"""After accept() failed for want of descriptors, how long until it is tried again (asyncio's
own delay)."""


def server_ssl_context(cert: str | Path, key: str | Path) -> ssl.SSLContext:
    """A server-side TLS context (TLS 1.2 or later) with this certificate chain and key."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"server.tls_cert / server.tls_key: cannot load {cert} with {key}: "
                          f"{getattr(exc, 'strerror', None) or exc}") from None
    return context


def backlog(max_connections: int) -> int:
    """The listen backlog: a burst of connections waits in the kernel (which caps it at
    net.core.somaxconn), not in SYN resends of a second each."""
    return max(100, max_connections)


def listen(host: str, port: int, backlog: int) -> tuple[socket.socket, ...]:
    """Listening sockets on every address of ``host`` (as asyncio's create_server binds)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    sockets: list[socket.socket] = []
    try:
        for family, _, _, _, address in dict.fromkeys(infos):
            sock = socket.create_server(address[:2], family=family, backlog=backlog)
            sock.setblocking(False)
            sockets.append(sock)
    except OSError:
        for sock in sockets:
            sock.close()
        raise
    return tuple(sockets)


TLS_RECORD_HEADER = 5


TLS_RECORD_WAITS = 4
"""A wss:// socket's first TLS record (its ClientHello) is waited for whole, without a TLS
layer, over at most this many wake-ups (the kernel's SO_RCVLOWAT holds them back until the
record's bytes are there; where it does not, the TLS layer takes over after that many)."""


def _first_record(head: bytes) -> int:
    """The bytes of the first TLS record the peer sends, header included, as far as its
    first bytes tell: the whole record of a handshake (a ClientHello) of sane length, else
    just what came (the TLS layer refuses what is not TLS)."""
    if not head or head[0] != 0x16:  # not a handshake record: nothing to wait for
        return len(head)
    if len(head) < TLS_RECORD_HEADER:
        return TLS_RECORD_HEADER
    length = int.from_bytes(head[3:5], "big")
    return TLS_RECORD_HEADER + length if length <= 16_384 + 2_048 else len(head)


class PreTls:
    """A wss:// TCP connection from its accept until its TLS handshake is done: counted among
    the open connections, dropped by :meth:`abort` (at ``hello_timeout_s`` after the accept,
    or when shed); once the handshake is done its WebSocket channel stands in for it."""

    __slots__ = ("_gone", "_loop", "channel", "deadline", "dropped", "opened", "sock", "task",
                 "timer", "waits")

    def __init__(self, sock: socket.socket, deadline: float, loop: asyncio.AbstractEventLoop,
                 gone: Callable[[PreTls], None]) -> None:
        self.sock = sock
        self.opened = time.monotonic()
        self.deadline = deadline  # loop.time(): first byte and TLS handshake by then
        self.channel: WebsocketsChannel | None = None
        self.task: asyncio.Task[None] | None = None  # the TLS handshake, once a byte came
        self.timer: asyncio.TimerHandle | None = None
        self.waits = 0  # wake-ups spent waiting for its whole first TLS record
        self.dropped = False
        self._loop = loop
        self._gone = gone

    def abort(self) -> None:
        if self.channel is not None:
            self.channel.abort()
            return
        if self.dropped:
            return
        self.dropped = True
        if self.task is not None:  # cancelled, the handshake closes the socket
            self.task.cancel()
        else:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self.sock.fileno())
            self.sock.close()
        self._gone(self)  # no longer counted (nor picked again)


class _Handshaking(asyncio.Protocol):
    """The protocol of a wss:// connection while its TLS handshake runs: the WebSocket
    connection (websockets' objects, futures) is built only once the handshake is done, and
    takes the transport over then."""

    def __init__(self, make: Callable[[], ServerConnection]) -> None:
        self.make = make

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        connection = self.make()
        transport.set_protocol(connection)
        connection.connection_made(transport)


class TlsListener:
    """wss://: TCP accepted here, standing in for the asyncio.Server that websockets' Server
    wraps (``create``, ``close``, ``wait_closed``, ``is_serving``, ``sockets``).

    asyncio's own TLS server makes every accepted connection an SSLProtocol at once (a
    256 KiB buffer, zeroed), and counts it nowhere until its handshake is done: 6,000 idle TCP
    sockets took 730 MB that stayed. Here each accepted socket is counted among the open
    connections (the oldest unauthenticated dropped beyond ``max_connections``), waits for
    its first byte without a TLS layer, gets one (``connect_accepted_socket``) only then, and
    must be done with the handshake ``hello_timeout_s`` after its accept."""

    def __init__(self, server: NavigatorServer, context: ssl.SSLContext) -> None:
        self.server = server
        self.context = context
        self.ws: WsServer | None = None
        self.sockets: tuple[socket.socket, ...] = ()
        self._loop = asyncio.get_running_loop()
        self._pre: dict[PreTls, None] = {}  # before their TLS handshake is done, in accept order
        self._tasks: set[asyncio.Task[None]] = set()
        self._serving = False

    async def create(self) -> asyncio.Server:
        """Bind and start accepting (websockets' Server calls it as its create_server)."""
        cfg = self.server.config
        self.sockets = listen(cfg.host, cfg.port, backlog(cfg.max_connections))
        for sock in self.sockets:
            self._loop.add_reader(sock.fileno(), self._accept, sock)
        self._serving = True
        return cast(asyncio.Server, self)

    def _accept(self, listener: socket.socket) -> None:
        # A few at a time: the handshakes under way move on between two batches, before
        # newer connections can push them out (asyncio accepts a whole backlog at once).
        for _ in range(ACCEPT_BATCH):
            try:
                sock, _ = listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    self.server._out_of_descriptors(exc)
                    self._loop.remove_reader(listener.fileno())
                    self._loop.call_later(ACCEPT_RETRY_S, self._resume, listener)
                    return
                log.debug("accept failed: %s", exc)  # the peer gave up (ECONNABORTED)
                continue
            self._gate(sock)

    def _resume(self, listener: socket.socket) -> None:
        if self._serving:
            self._loop.add_reader(listener.fileno(), self._accept, listener)

    def _gate(self, sock: socket.socket) -> None:
        """Count the connection; wait for its first byte (or drop it at the deadline)."""
        sock.setblocking(False)
        # asyncio sets TCP_NODELAY only on sockets whose proto says TCP; an accepted socket's
        # is 0 (without it, every handshake waited 40 ms for a delayed ACK).
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        timeout = self.server.config.hello_timeout_s
        pending = PreTls(sock, self._loop.time() + timeout, self._loop, self._forget)
        self._pre[pending] = None
        pending.timer = self._loop.call_later(timeout, pending.abort)
        self.server._opened(pending)  # beyond max_connections the oldest goes, not this one
        if not pending.dropped:
            self._readable(pending, waited=False)  # its first bytes are often there already

    def oldest(self, n: int, opened_before: float | None) -> list[PreTls]:
        """Up to ``n`` of the connections not yet through their TLS handshake, the oldest
        first."""
        out: list[PreTls] = []
        for pending in self._pre:
            if len(out) >= n or (opened_before is not None and pending.opened >= opened_before):
                break
            if not pending.dropped:
                out.append(pending)
        return out

    def _readable(self, pending: PreTls, waited: bool = True) -> None:
        sock = pending.sock
        if waited:
            self._loop.remove_reader(sock.fileno())
        need = 0
        try:
            head = sock.recv(TLS_RECORD_HEADER, socket.MSG_PEEK)
            need = _first_record(head)
            if need > TLS_RECORD_HEADER and pending.waits < TLS_RECORD_WAITS:
                head = sock.recv(need, socket.MSG_PEEK)
        except (BlockingIOError, InterruptedError):
            self._loop.add_reader(sock.fileno(), self._readable, pending)
            return
        except OSError:
            head = b""
        if not head:  # closed (or reset) before its first byte: no TLS layer for it
            pending.abort()
            return
        if len(head) < need and pending.waits < TLS_RECORD_WAITS:
            # Its first TLS record is not all there (a ClientHello is one record): wait for
            # the rest without a TLS layer; the kernel wakes us once that many bytes came.
            pending.waits += 1
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, need)
            self._loop.add_reader(sock.fileno(), self._readable, pending)
            return
        if pending.waits:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, 1)
        task = self._loop.create_task(self._handshake(pending))
        pending.task = task
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _handshake(self, pending: PreTls) -> None:
        assert self.ws is not None
        server = self.ws

        def made() -> ServerConnection:
            return self.server._new_connection(server, pending)

        try:
            await self._loop.connect_accepted_socket(
                lambda: _Handshaking(made), pending.sock, ssl=self.context,
                ssl_handshake_timeout=max(0.01, pending.deadline - self._loop.time()))
        except (OSError, ssl.SSLError, TimeoutError) as exc:  # asyncio closed the socket
            log.debug("TLS handshake failed: %s: %s", type(exc).__name__, exc)
        finally:
            pending.task = None  # no cycle through a cancelled task's traceback
            if pending.channel is None:
                self._forget(pending)
            else:  # the channel is counted in its place
                self._pre.pop(pending, None)
                if pending.timer is not None:
                    pending.timer.cancel()

    def _forget(self, pending: PreTls) -> None:
        self._pre.pop(pending, None)
        if pending.timer is not None:
            pending.timer.cancel()
        self.server._connections.closed(pending)

    def close(self) -> None:
        """Stop accepting; drop the connections whose TLS handshake is not done."""
        if not self._serving:
            return
        self._serving = False
        for sock in self.sockets:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(sock.fileno())
            sock.close()
        for pending in list(self._pre):
            pending.abort()

    async def wait_closed(self) -> None:
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    def is_serving(self) -> bool:
        return self._serving

    def get_loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    async def start_serving(self) -> None:
        """Serving starts in :meth:`create`."""
