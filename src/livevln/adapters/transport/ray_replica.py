"""The Ray Serve deployment of ``livevln serve --ray-serve``: one replica, one NavigatorServer.

Serve's proxy accepts a robot's WebSocket and relays it, message by message, to the replica
chosen at the handshake; there :meth:`NavigatorReplica.session` runs the session of
``livevln serve`` (hello and token, limits, reset, infer, batching among this replica's
sessions, typed errors) over :class:`StarletteChannel`. Also ``GET /healthz`` (answered by
one replica) and :meth:`NavigatorReplica.stats` for a deployment handle.

The only module that imports ray.serve, fastapi and starlette at its top: ``ray_serve.py``
imports it when a deployment starts, and Serve imports it in every replica.
"""

# No `from __future__ import annotations`: Serve's class-based view rebuilds each route's
# signature elsewhere, where FastAPI could not resolve "WebSocket" written as a string.
import asyncio
import contextlib
import logging
import os
from typing import Any

from fastapi import FastAPI, WebSocket
from ray import serve
from starlette.websockets import WebSocketDisconnect

from livevln.adapters.transport.protocol import HELLO_FRAME_BYTES
from livevln.adapters.transport.ray_serve import ReplicaSpec
from livevln.adapters.transport.server import ChannelClosed, NavigatorServer

_CLOSED = (WebSocketDisconnect, RuntimeError, OSError)
"""What Starlette raises on a connection that is gone (RuntimeError: once a close was sent)."""


class StarletteChannel:
    """A Starlette WebSocket (a replica's end of a connection Serve's proxy holds) as a
    ``server.Channel``. Messages arrive whole, read by the proxy (uvicorn closes those over
    16 MiB with 1009 itself): one over the limit is refused once it is here, with the close
    code ``websockets`` gives it (1009) before reading it. Nothing can abort the proxy's TCP
    connection from here: ``abort`` closes with 1013."""

    def __init__(self, ws: WebSocket, max_bytes: int = HELLO_FRAME_BYTES) -> None:
        self.ws = ws
        self._limit = max_bytes
        self._code: int | None = None
        self._closing: asyncio.Task[None] | None = None

    @property
    def remote_address(self) -> Any:
        client = self.ws.client  # the robot's address, as the proxy saw it
        return "?" if client is None else (client.host, client.port)

    @property
    def close_code(self) -> int | None:
        return self._code

    async def recv(self) -> bytes | str:
        if self._code is not None:
            raise ChannelClosed(self._code)
        message = await self.ws.receive()
        if message["type"] == "websocket.disconnect":
            self._code = int(message.get("code") or 1005)
            raise ChannelClosed(self._code, oversized=self._code == 1009)
        data: bytes | None = message.get("bytes")
        value: bytes | str = data if data is not None else str(message.get("text") or "")
        size = len(data) if data is not None else len(str(value).encode("utf-8", "replace"))
        if size > self._limit:
            await self.close(1009, f"frame of {size} bytes exceeds limit of {self._limit} bytes")
            raise ChannelClosed(1009, oversized=True)
        return value

    async def send(self, data: bytes) -> None:
        if self._code is not None:
            raise ChannelClosed(self._code)
        try:
            await self.ws.send_bytes(data)
        except _CLOSED as exc:
            self._code = int(getattr(exc, "code", None) or 1006)
            raise ChannelClosed(self._code) from None

    async def close(self, code: int, reason: str) -> None:
        if self._code is not None:
            return
        self._code = code
        with contextlib.suppress(*_CLOSED):
            await self.ws.close(code, reason)

    def abort(self) -> None:
        if self._code is None and self._closing is None:
            self._closing = asyncio.get_running_loop().create_task(self.close(1013, "dropped"))

    def limit_frames(self, max_bytes: int) -> None:
        self._limit = max_bytes


app = FastAPI(docs_url=None, redoc_url=None, openapi_url=None)


@serve.deployment(name="navigator")
@serve.ingress(app)
class NavigatorReplica:
    """One replica: a NavigatorServer whose sessions are the connections Serve routes here;
    its session ids start with the replica's name (``<replica>-<hex>``)."""

    def __init__(self, spec: ReplicaSpec) -> None:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        self.replica = str(serve.get_replica_context().replica_tag)
        self.name = spec.navigator
        self.server = NavigatorServer(spec.server_config(), session_prefix=f"{self.replica}-")

    @app.websocket("/")
    async def session(self, websocket: WebSocket) -> None:
        await websocket.accept()
        channel = StarletteChannel(websocket)
        try:
            await self.server.handle(channel)
        finally:
            # As websockets does when a handler returns: a normal close, not a dropped TCP.
            await channel.close(1000, "")

    @app.get("/healthz")
    def healthz(self) -> dict[str, Any]:
        return {**self.server.health(), "replica": self.replica}

    async def stats(self, hold_s: float = 0.0) -> dict[str, Any]:
        """This replica's name, process, open sessions (id -> requests) and totals, after
        ``hold_s`` (at most 1 s: a burst of held calls spreads over every replica)."""
        await asyncio.sleep(min(max(0.0, hold_s), 1.0))
        stats = self.server.stats
        return {"replica": self.replica, "pid": os.getpid(), "sessions": self.server.sessions(),
                "sessions_opened": stats.sessions_opened, "requests": stats.requests,
                "errors": dict(stats.errors)}

    def __del__(self) -> None:
        server = getattr(self, "server", None)  # None: the constructor failed
        if server is not None:
            server.shutdown()
