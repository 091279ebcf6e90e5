"""A user-space fault-injecting TCP proxy for network tests (``tc netem`` needs kernel modules).

``FaultProxy`` listens on 127.0.0.1 (a free port) and forwards every connection to a target
host and port. Its faults can be changed from any thread while it runs::

    with FaultProxy(server_port, seed=1) as proxy:
        nav = RemoteNavigator(RemoteConfig(proxy.url))
        proxy.set(delay_s=0.2, jitter_s=0.05)  # both directions; up_delay_s / down_delay_s
        proxy.stall(2.0)      # hold every byte for 2 s, then deliver it all, in order
        proxy.blackout(5.0)   # discard every byte for 5 s; the connections stay up
        proxy.refuse(3.0)     # no listener for 3 s: connects are refused (RST to the SYN)
        proxy.reset_all()     # RST every open connection now (SO_LINGER 0)
        proxy.clear()         # no delay, no jitter, no limit, and end any window above

"Up" is client -> target, "down" target -> client. Each chunk read from one side gets a
release time: its arrival, plus the direction's delay, plus a uniform draw in [0, jitter_s)
from the proxy's own seeded RNG; a release time is never earlier than the previous chunk's, so
delay and jitter never reorder bytes within a direction. A stall holds what would be released
until it ends. A blackout discards what arrives, or would be released, while it lasts (at the
granularity of one read: a small WebSocket message is one read in practice). Unlike a real
dead link, where TCP retransmits and the bytes arrive late, the bytes are gone for good: use
``stall`` for the retransmitting link. An end of stream (FIN) or a reset from one side is
passed on to the other after the bytes queued before it, and is never discarded. The
bandwidth limit paces each direction of each connection at ``bytes_per_s``.

One asyncio loop on a daemon thread runs everything; the control methods only swap settings
(read by the loop at every chunk, and every ``tick_s`` while a chunk waits), except
``reset_all`` and ``refuse``, which return once the loop has done it.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import enum
import math
import random
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

TICK_S = 0.005  # how often a waiting chunk looks at the settings again


class Direction(enum.Enum):
    UP = "up"  # client -> target
    DOWN = "down"  # target -> client


@dataclass(frozen=True, slots=True)
class Faults:
    """The steady faults: per-direction delay, jitter, bandwidth (``math.inf``: no limit)."""

    up_delay_s: float = 0.0
    down_delay_s: float = 0.0
    jitter_s: float = 0.0
    bytes_per_s: float = math.inf

    def __post_init__(self) -> None:
        for name in ("up_delay_s", "down_delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not self.bytes_per_s > 0:  # also refuses NaN
            raise ValueError(f"bytes_per_s must be > 0, got {self.bytes_per_s}")

    def delay(self, direction: Direction) -> float:
        return self.up_delay_s if direction is Direction.UP else self.down_delay_s


@dataclass(slots=True)
class ProxyStats:
    """What the proxy did so far (counted on the proxy's loop, readable from any thread)."""

    accepted: int = 0  # client connections accepted
    upstream_failed: int = 0  # accepted, but the target could not be reached: reset
    active: int = 0  # connections open now
    resets: int = 0  # connections reset by ``reset_all``
    bytes: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})
    dropped: dict[str, int] = field(default_factory=lambda: {"up": 0, "down": 0})


class _Mark(enum.Enum):
    EOF = "eof"  # the sending side closed its half: close ours after the queued bytes
    RESET = "reset"  # the sending side was reset: reset ours after the queued bytes


_LINGER_0 = struct.pack("ii", 1, 0)


def _abort(writer: asyncio.StreamWriter) -> None:
    """Close at once with an RST (SO_LINGER 0), whatever is still buffered."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _LINGER_0)
    writer.transport.abort()


@dataclass(slots=True, eq=False)  # hashed by identity: kept in a set
class _Link:
    """One proxied connection: the two sockets and a queue of (release time, chunk) each way."""

    client: asyncio.StreamWriter
    upstream: asyncio.StreamWriter
    queues: dict[Direction, deque[tuple[float, bytes | _Mark]]] = field(
        default_factory=lambda: {d: deque() for d in Direction})
    wake: dict[Direction, asyncio.Event] = field(
        default_factory=lambda: {d: asyncio.Event() for d in Direction})
    last_release: dict[Direction, float] = field(default_factory=lambda: dict.fromkeys(
        Direction, 0.0))
    tasks: list[asyncio.Task[None]] = field(default_factory=list)
    closed: bool = False

    def sink(self, direction: Direction) -> asyncio.StreamWriter:
        return self.upstream if direction is Direction.UP else self.client

    def abort(self) -> None:
        if not self.closed:
            self.closed = True
            _abort(self.client)
            _abort(self.upstream)
        for task in self.tasks:
            if task is not asyncio.current_task():
                task.cancel()


class FaultProxy:
    """A TCP proxy from 127.0.0.1:<free port> to ``target_host:target_port`` with faults
    that change while it runs (see the module's docstring). Use it as a context manager, or
    call ``start()`` and ``close()``."""

    def __init__(self, target_port: int, target_host: str = "127.0.0.1", *, seed: int = 0,
                 read_bytes: int = 65536, connect_timeout_s: float = 2.0) -> None:
        self.target = (target_host, target_port)
        self.read_bytes = read_bytes
        self.connect_timeout_s = connect_timeout_s
        self.stats = ProxyStats()
        self._faults = Faults()
        self._rng = random.Random(seed)
        self._stall_until = 0.0
        self._blackout_until = 0.0
        self._refuse_until = 0.0
        self._links: set[_Link] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._reopen: asyncio.TimerHandle | None = None
        self._thread: threading.Thread | None = None
        self._port = 0

    # ---- life cycle ----------------------------------------------------------------------

    def __enter__(self) -> FaultProxy:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Start the loop thread and listen; returns once connections are accepted."""
        ready = threading.Event()
        loop = asyncio.new_event_loop()
        self._loop = loop

        def run() -> None:
            asyncio.set_event_loop(loop)
            loop.run_until_complete(self._listen(0))
            ready.set()
            loop.run_forever()
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.close()

        self._thread = threading.Thread(target=run, name="faultproxy", daemon=True)
        self._thread.start()
        if not ready.wait(10):
            raise RuntimeError("the fault proxy did not start within 10 s")

    def close(self) -> None:
        """Reset every connection, stop listening and stop the loop thread."""
        loop = self._loop
        if loop is None or self._thread is None:
            return

        async def shutdown() -> None:
            self._unlisten()
            for link in list(self._links):
                link.abort()
            await asyncio.sleep(0)

        with contextlib.suppress(RuntimeError, TimeoutError):
            asyncio.run_coroutine_threadsafe(shutdown(), loop).result(timeout=5)
        loop.call_soon_threadsafe(loop.stop)
        self._thread.join(timeout=5)
        self._loop = None

    @property
    def port(self) -> int:
        return self._port

    @property
    def url(self) -> str:
        """The proxy's address as a WebSocket URL (what a ``RemoteNavigator`` dials)."""
        return f"ws://127.0.0.1:{self._port}"

    # ---- control (any thread) ------------------------------------------------------------

    @property
    def faults(self) -> Faults:
        return self._faults

    def set(self, *, delay_s: float | None = None, up_delay_s: float | None = None,
            down_delay_s: float | None = None, jitter_s: float | None = None,
            bytes_per_s: float | None = None) -> Faults:
        """Change the steady faults given (``delay_s`` sets both directions); the others keep
        their value. Bytes already queued keep the release time they got. Returns the new
        faults."""
        changes: dict[str, float] = {}
        if delay_s is not None:
            changes["up_delay_s"] = changes["down_delay_s"] = delay_s
        for name, value in (("up_delay_s", up_delay_s), ("down_delay_s", down_delay_s),
                            ("jitter_s", jitter_s), ("bytes_per_s", bytes_per_s)):
            if value is not None:
                changes[name] = value
        self._faults = dataclasses.replace(self._faults, **changes)
        return self._faults

    def clear(self) -> None:
        """No delay, jitter or limit; any stall, blackout or refusal ends now."""
        self._faults = Faults()
        self._stall_until = self._blackout_until = 0.0
        if self._refuse_until:
            self._refuse_until = 0.0
            self._call(self._listen_again)

    def stall(self, seconds: float) -> None:
        """Hold every byte, both ways, for ``seconds`` from now; then deliver it all in order."""
        self._stall_until = time.monotonic() + _seconds(seconds)

    def blackout(self, seconds: float) -> None:
        """Discard every byte, both ways, for ``seconds`` from now; connections stay open."""
        self._blackout_until = time.monotonic() + _seconds(seconds)

    def refuse(self, seconds: float) -> None:
        """Stop listening for ``seconds``: a new connection is refused (the kernel answers its
        SYN with an RST); open connections carry on. Returns once the listener is closed."""
        until = time.monotonic() + _seconds(seconds)

        async def stop_listening() -> None:
            self._refuse_until = until
            self._unlisten()
            assert self._loop is not None
            self._reopen = self._loop.call_later(max(0.0, until - time.monotonic()),
                                                 self._listen_again)

        self._run(stop_listening())

    def reset_all(self) -> int:
        """Reset every open connection now with an RST (SO_LINGER 0), in both directions;
        returns how many. New connections are accepted as before."""

        async def reset() -> int:
            links = list(self._links)
            for link in links:
                link.abort()
            self.stats.resets += len(links)
            return len(links)

        return int(self._run(reset()))

    # ---- the loop ------------------------------------------------------------------------

    def _run(self, coro: Any) -> Any:
        if self._loop is None:
            raise RuntimeError("the fault proxy is not running")
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout=10)

    def _call(self, fn: Any) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(fn)

    async def _listen(self, port: int) -> None:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", port,
                                                  reuse_address=True)
        self._port = int(self._server.sockets[0].getsockname()[1])

    def _unlisten(self) -> None:
        if self._reopen is not None:
            self._reopen.cancel()
            self._reopen = None
        if self._server is not None:
            self._server.close()
            self._server = None

    def _listen_again(self) -> None:
        self._refuse_until = 0.0
        if self._server is not None or self._loop is None:
            return

        async def listen() -> None:
            for _ in range(100):  # the port is ours; a lingering close may hold it briefly
                try:
                    await self._listen(self._port)
                    return
                except OSError:
                    await asyncio.sleep(0.01)

        self._loop.create_task(listen())

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.accepted += 1
        try:
            up_reader, up_writer = await asyncio.wait_for(
                asyncio.open_connection(*self.target), self.connect_timeout_s)
        except (OSError, TimeoutError):
            self.stats.upstream_failed += 1
            _abort(writer)  # as the target would: nothing listens there
            return
        link = _Link(client=writer, upstream=up_writer)
        self._links.add(link)
        self.stats.active += 1
        pumps = [
            asyncio.ensure_future(self._read(link, Direction.UP, reader)),
            asyncio.ensure_future(self._read(link, Direction.DOWN, up_reader)),
            asyncio.ensure_future(self._write(link, Direction.UP)),
            asyncio.ensure_future(self._write(link, Direction.DOWN)),
        ]
        link.tasks = pumps
        try:
            await asyncio.gather(*pumps[2:], return_exceptions=True)
        finally:
            if not link.closed:  # both ends closed their halves, or a pump failed
                link.closed = True
                link.client.close()
                link.upstream.close()
            for task in pumps:
                task.cancel()
            self._links.discard(link)
            self.stats.active -= 1

    def _blacked_out(self, now: float) -> bool:
        return now < self._blackout_until

    async def _read(self, link: _Link, direction: Direction, reader: asyncio.StreamReader
                    ) -> None:
        queue, wake = link.queues[direction], link.wake[direction]
        while True:
            try:
                data: bytes | _Mark = await reader.read(self.read_bytes)
            except OSError:
                data = _Mark.RESET
            now = time.monotonic()
            if isinstance(data, bytes) and data:
                self.stats.bytes[direction.value] += len(data)
                if self._blacked_out(now):
                    self.stats.dropped[direction.value] += len(data)
                    continue
            faults = self._faults
            release = now + faults.delay(direction)
            if faults.jitter_s > 0:
                release += self._rng.uniform(0.0, faults.jitter_s)
            release = max(release, link.last_release[direction])
            link.last_release[direction] = release
            queue.append((release, data or _Mark.EOF))
            wake.set()
            if not isinstance(data, bytes) or not data:
                return

    async def _write(self, link: _Link, direction: Direction) -> None:
        queue, wake, sink = link.queues[direction], link.wake[direction], link.sink(direction)
        name = direction.value
        next_free = 0.0  # the bandwidth limit: when the next byte may leave
        while True:
            while not queue:
                wake.clear()
                await wake.wait()
            release, data = queue[0]
            while (hold := max(release, self._stall_until) - time.monotonic()) > 0:
                await asyncio.sleep(min(hold, TICK_S))
            queue.popleft()
            if data is _Mark.EOF:
                with contextlib.suppress(OSError):
                    if sink.can_write_eof():
                        sink.write_eof()
                    await sink.drain()
                return
            if data is _Mark.RESET:
                link.abort()
                return
            assert isinstance(data, bytes)
            offset = 0
            while offset < len(data):
                now = time.monotonic()
                if self._blacked_out(now):
                    self.stats.dropped[name] += len(data) - offset
                    break
                rate = self._faults.bytes_per_s
                if math.isinf(rate):
                    piece = data[offset:]
                else:
                    if next_free > now:
                        await asyncio.sleep(min(next_free - now, 0.05))
                        continue
                    # Slices of about 10 ms at the rate: smooth pacing, few wake-ups.
                    piece = data[offset:offset + max(1, int(rate / 100))]
                    next_free = max(next_free, now) + len(piece) / rate
                try:
                    sink.write(piece)
                    await sink.drain()
                except OSError:
                    link.abort()
                    return
                offset += len(piece)


def _seconds(value: float) -> float:
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"seconds must be finite and >= 0, got {value}")
    return float(value)
