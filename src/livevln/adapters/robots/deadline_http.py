"""HTTP requests under one deadline for the whole call (connect, send, every read of the answer)."""

from __future__ import annotations

import http.client
import io
import socket
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from _typeshed import WriteableBuffer


def deadline_request(host: str, port: int, method: str, path: str, body: bytes | None,
                     headers: Mapping[str, str], deadline: float, max_bytes: int
                     ) -> tuple[int, bytes]:
    """``(status, body)`` of one request, reading at most ``max_bytes`` of the body.

    ``deadline`` is a ``time.monotonic()`` instant: an answer trickled a byte at a time still
    ends there (urllib's timeout is per read, so a server sending a byte a second never times
    out). Raises ``TimeoutError`` past the deadline, ``OSError`` or ``http.client.HTTPException``
    when the request fails.
    """
    conn = _DeadlineConnection(host, port, deadline)
    try:
        conn.request(method, path, body=body, headers=dict(headers))
        reply = conn.getresponse()
        raw = reply.read(max_bytes)
        status = reply.status
    finally:
        conn.release()
    _remaining(deadline)
    return status, raw


def _remaining(deadline: float) -> float:
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError("deadline passed")
    return left


class _DeadlineReader(io.RawIOBase):
    """The socket's reading side, each read bounded by what is left of the call's deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        super().__init__()
        self._sock = sock
        self._deadline = deadline

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: WriteableBuffer) -> int:
        self._sock.settimeout(_remaining(self._deadline))
        return self._sock.recv_into(buffer)


class _DeadlineSocket:
    """What ``http.client`` uses of a socket, bounded by one deadline for the whole call."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self._sock = sock
        self._deadline = deadline

    def sendall(self, data: bytes) -> None:
        self._sock.settimeout(_remaining(self._deadline))  # a total for sendall since 3.5
        self._sock.sendall(data)

    def makefile(self, mode: str = "rb") -> io.BufferedReader:
        return io.BufferedReader(_DeadlineReader(self._sock, self._deadline))

    def close(self) -> None:
        # http.client closes the connection as soon as it has the headers of an answer that
        # ends with the connection, and reads the body after: the owner closes the socket.
        pass


class _DeadlineConnection(http.client.HTTPConnection):
    """One request under one deadline; ``release()`` closes the socket once done."""

    def __init__(self, host: str, port: int, deadline: float) -> None:
        super().__init__(host, port, timeout=_remaining(deadline))
        self._deadline = deadline
        self._raw: socket.socket | None = None

    def connect(self) -> None:
        self.timeout = _remaining(self._deadline)
        super().connect()
        self._raw = self.sock
        self.sock = _DeadlineSocket(self.sock, self._deadline)

    def release(self) -> None:
        self.close()
        if self._raw is not None:
            self._raw.close()
            self._raw = None


