"""A client connection as a session sees it (:class:`Channel`), whichever server carries it:
``websockets`` here (:class:`WebsocketsChannel`), Starlette behind Ray Serve (``ray_replica``)."""

from __future__ import annotations

import contextlib
from typing import Any, Protocol

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode


class ChannelClosed(Exception):
    """The client's connection is closed: ``code`` is the close code sent or received (None
    when unknown); ``oversized``: it was closed on our side for a frame over the limit
    (1009)."""

    def __init__(self, code: int | None = None, oversized: bool = False) -> None:
        super().__init__(f"connection closed ({code})")
        self.code = code
        self.oversized = oversized


class Channel(Protocol):
    """One client connection as a session sees it, whichever WebSocket server carries it:
    ``websockets`` here (:class:`WebsocketsChannel`), Starlette behind Ray Serve
    (``ray_replica.StarletteChannel``). ``recv`` and ``send`` raise :class:`ChannelClosed`
    once the connection is gone; ``close`` never raises."""

    @property
    def remote_address(self) -> Any:
        """The client's address: (host, port, ...) or what the server knows of it."""

    @property
    def close_code(self) -> int | None:
        """The close code, once closed."""

    async def recv(self) -> bytes | str:
        """The next message (str for a text frame)."""

    async def send(self, data: bytes) -> None:
        """Send one binary message."""

    async def close(self, code: int, reason: str) -> None:
        """Close with this code and reason (nothing if already closed)."""

    def abort(self) -> None:
        """Drop the connection now, without a close handshake where the server allows it."""

    def limit_frames(self, max_bytes: int) -> None:
        """From now on a message over ``max_bytes`` closes the connection with 1009."""


class WebsocketsChannel:
    """A connection of the ``websockets`` server as a :class:`Channel`."""

    __slots__ = ("ws",)

    def __init__(self, ws: ServerConnection) -> None:
        self.ws = ws

    @property
    def remote_address(self) -> Any:
        return self.ws.remote_address

    @property
    def close_code(self) -> int | None:
        return self.ws.close_code

    async def recv(self) -> bytes | str:
        try:
            return await self.ws.recv()
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    async def send(self, data: bytes) -> None:
        try:
            await self.ws.send(data)
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    async def close(self, code: int, reason: str) -> None:
        with contextlib.suppress(ConnectionClosed):
            await self.ws.close(code, reason)

    def abort(self) -> None:
        self.ws.transport.abort()

    def limit_frames(self, max_bytes: int) -> None:
        self.ws.protocol.max_message_size = max_bytes


def _closed(exc: ConnectionClosed) -> ChannelClosed:
    frame = exc.sent if exc.sent is not None else exc.rcvd
    return ChannelClosed(None if frame is None else int(frame.code),
                         exc.sent is not None and exc.sent.code == CloseCode.MESSAGE_TOO_BIG)


class Droppable(Protocol):
    """What the server counts among its open connections: anything it can drop."""

    def abort(self) -> None:
        """Drop the connection now."""
