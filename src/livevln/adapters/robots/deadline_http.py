"""HTTP requests under one deadline for the whole call (connect, send, every read of the answer).

Shared by the HTTP robots and the HTTP navigators (the OpenAI-compatible chat adapter, the
StreamVLN and LiveVLN demo proxies): ``deadline_request`` reads a bounded answer whole,
``deadline_response`` hands over the answer to read as it comes (a stream of events), every
read still bounded by what is left of the one deadline. No redirect is followed and no proxy
of the environment is used.
"""

from __future__ import annotations

import contextlib
import http.client
import io
import socket
import ssl
import time
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from _typeshed import WriteableBuffer


class DeadlinePassed(TimeoutError):
    """The call's deadline passed. ``sending``: bytes of the answer were still coming (the
    server answered, and did not finish within the deadline: a trickle, an endless body, an
    event stream of keep-alives), as opposed to a server that sent nothing at all."""

    def __init__(self, sending: bool = False) -> None:
        super().__init__("deadline passed")
        self.sending = sending


def deadline_request(host: str, port: int, method: str, path: str, body: bytes | None,
                     headers: Mapping[str, str], deadline: float, max_bytes: int,
                     tls: ssl.SSLContext | None = None) -> tuple[int, bytes]:
    """``(status, body)`` of one request, reading at most ``max_bytes`` of the body (over
    HTTPS with ``tls``, as ``deadline_response``).

    ``deadline`` is a ``time.monotonic()`` instant: an answer trickled a byte at a time still
    ends there (urllib's timeout is per read, so a server sending a byte a second never times
    out). Raises ``DeadlinePassed`` (a ``TimeoutError``) past the deadline, ``OSError`` or
    ``http.client.HTTPException`` when the request fails.
    """
    with deadline_response(host, port, method, path, body, headers, deadline, tls) as reply:
        raw = reply.read(max_bytes)
        status = reply.status
    _remaining(deadline)
    return status, raw


@contextlib.contextmanager
def deadline_response(host: str, port: int, method: str, path: str, body: bytes | None,
                      headers: Mapping[str, str], deadline: float,
                      tls: ssl.SSLContext | None = None
                      ) -> Iterator[http.client.HTTPResponse]:
    """The answer of one request (status and headers read), to read within the block: every
    read of it (``read``, ``readline``, a chunked body's sizes) ends at ``deadline`` too, and
    the connection is closed when the block ends, whatever is left unread. ``tls``: speak
    HTTPS with this context (the server's name checked against its certificate). Raises as
    ``deadline_request`` does."""
    conn = _DeadlineConnection(host, port, deadline, tls)
    try:
        conn.request(method, path, body=body, headers=dict(headers))
        yield conn.getresponse()
    except TimeoutError:  # the reads' timeouts included: was the server sending?
        raise DeadlinePassed(conn.received > 0) from None
    finally:
        conn.release()


def kept_sending(exc: BaseException) -> bool:
    """Whether ``exc`` is a deadline that passed while the server was still sending."""
    return isinstance(exc, DeadlinePassed) and exc.sending


def _remaining(deadline: float) -> float:
    left = deadline - time.monotonic()
    if left <= 0:
        raise DeadlinePassed()
    return left


class _DeadlineReader(io.RawIOBase):
    """The socket's reading side, each read bounded by what is left of the call's deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        super().__init__()
        self._sock = sock
        self._deadline = deadline
        self.received = 0  # bytes of the answer read so far

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: WriteableBuffer) -> int:
        self._sock.settimeout(_remaining(self._deadline))
        n = self._sock.recv_into(buffer)
        self.received += n
        return n


class _DeadlineSocket:
    """What ``http.client`` uses of a socket, bounded by one deadline for the whole call."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self._sock = sock
        self._deadline = deadline
        self.reader: _DeadlineReader | None = None

    def sendall(self, data: bytes) -> None:
        self._sock.settimeout(_remaining(self._deadline))  # a total for sendall since 3.5
        self._sock.sendall(data)

    def makefile(self, mode: str = "rb") -> io.BufferedReader:
        self.reader = _DeadlineReader(self._sock, self._deadline)
        return io.BufferedReader(self.reader)

    def close(self) -> None:
        # http.client closes the connection as soon as it has the headers of an answer that
        # ends with the connection, and reads the body after: the owner closes the socket.
        pass


class _DeadlineConnection(http.client.HTTPConnection):
    """One request under one deadline, over TLS when given a context; ``release()`` closes
    the socket once done."""

    def __init__(self, host: str, port: int, deadline: float,
                 tls: ssl.SSLContext | None = None) -> None:
        super().__init__(host, port, timeout=_remaining(deadline))
        self._deadline = deadline
        self._tls = tls
        self._raw: socket.socket | None = None
        self._socket: _DeadlineSocket | None = None

    @property
    def received(self) -> int:
        """Bytes of the answer read so far."""
        reader = None if self._socket is None else self._socket.reader
        return 0 if reader is None else reader.received

    def connect(self) -> None:
        self.timeout = _remaining(self._deadline)
        super().connect()
        raw: socket.socket = self.sock
        if self._tls is not None:  # the handshake in what is left (a total, as sendall)
            raw.settimeout(_remaining(self._deadline))
            raw = self._tls.wrap_socket(raw, server_hostname=self.host)
        self._raw = raw
        self._socket = _DeadlineSocket(raw, self._deadline)
        self.sock = self._socket

    def release(self) -> None:
        self.close()
        if self._raw is not None:
            self._raw.close()
            self._raw = None


