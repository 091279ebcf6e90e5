"""The Navigator port over the network: a client of ``livevln serve``, with deadlines, retries.

``wss://`` URLs are verified against ``RemoteConfig.ca_file`` (a PEM CA bundle) or, without
one, the system's trust store; a TLS failure is a :class:`ServerError` that says what to fix.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidMessage, InvalidURI
from websockets.protocol import State
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.transport.protocol import (
    DEFAULT_LIMITS,
    MAX_FRAME_BYTES,
    PROTOCOL_VERSION,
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
from livevln.core.errors import ConfigError, LiveVLNError, RemoteProtocolError
from livevln.core.validation import require_finite
from livevln.ports.navigator import NavReply, NavRequest

log = logging.getLogger("livevln.client")

ConnectionListener = Callable[[str, str], None]
"""Called with ("lost", detail) when the server is lost, the detail starting with the reason
(refused, timeout, closed or unreachable, then a colon), and with ("back", detail) when it
answers again ("reconnected after 0.8 s (episode reset replayed)", "round 7 answered after
6.1 s")."""


def loss_reason(exc: BaseException) -> str:
    """Why a call found the server gone, in one word."""
    if isinstance(exc, ConnectionRefusedError | ServerError):
        return "refused"  # nothing listens on the port, or the handshake was turned down
    if isinstance(exc, TimeoutError):
        return "timeout"
    if isinstance(exc, ConnectionClosed | ConnectionError | EOFError):
        return "closed"
    return "unreachable"  # no route, unknown host and the other OSErrors


class ServerError(LiveVLNError):
    """The server refused us (bad token, wrong protocol, bad episode, busy, backoff) or the
    TLS handshake failed; the message says what to fix, in one line. ``retry_s``: for a
    refusal that passes (``busy``, ``backoff``), when to try again; ``permanent``: the server
    answered a refusal that trying again cannot change (a token, a version, an episode, a
    time scale)."""

    def __init__(self, message: str, retry_s: float | None = None,
                 permanent: bool = False) -> None:
        super().__init__(message)
        self.retry_s = retry_s
        self.permanent = permanent


TRANSIENT = ("busy", "backoff")
"""Refusals a client retries within its deadline: the server is full, or (servers before
this one) its address backs off after failed authentications."""

_RETRY_IN = re.compile(r"retry in ([0-9]+(?:\.[0-9]+)?) s")


@dataclass(frozen=True, slots=True)
class RemoteConfig:
    url: str
    token: str = ""
    request_timeout_s: float = 5.0  # deadline of one inference call, in wall seconds
    connect_timeout_s: float = 3.0
    backoff_s: float = 0.2  # first reconnect delay, doubled up to backoff_max_s
    backoff_max_s: float = 2.0
    # wss:// only: verify the server against this CA bundle (PEM) instead of the system's
    # trust store (a self-signed server certificate is its own CA).
    ca_file: str | Path | None = None
    # Once the server is lost (its connection closed, refused), calls keep reconnecting for
    # this long and then ask their round again on the new connection: the round is late, not
    # failed, and the robot waits halted (a server restarting, its model reloading). Past it
    # a call fails at once. 0: each call reconnects within its own deadline, or fails.
    reconnect_s: float = 0.0
    # The client's time scale: a server that announces another one (welcome.time_scale,
    # serve --profile --time-scale) is refused. None: not checked.
    time_scale: float | None = None

    def __post_init__(self) -> None:
        require_finite(self, "remote")
        if self.reconnect_s < 0:
            raise ConfigError(f"remote.reconnect_s must be >= 0, got {self.reconnect_s}")
        if self.time_scale is not None and not self.time_scale > 0:
            raise ConfigError(f"remote.time_scale must be positive, got {self.time_scale}")
        if self.ca_file is not None and not self.url.startswith("wss://"):
            raise ConfigError(f"remote.ca_file is for wss:// servers; {self.url!r} is not one "
                              "(use wss://host:port with a server that has a certificate)")


def client_ssl_context(config: RemoteConfig) -> ssl.SSLContext | None:
    """The TLS context of a wss:// URL (None for ws://): TLS 1.2 or later, the server's
    certificate and host name verified against ``ca_file`` or the system's trust store."""
    if not config.url.startswith("wss://"):
        return None
    try:
        context = ssl.create_default_context(
            cafile=None if config.ca_file is None else str(config.ca_file))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"remote.ca_file: cannot load {config.ca_file}: "
                          f"{getattr(exc, 'strerror', None) or exc}") from None
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


def tls_failure(url: str, exc: ssl.SSLError) -> str:
    """What a failed TLS handshake means, in the words an operator needs."""
    if isinstance(exc, ssl.SSLCertVerificationError):
        return (f"TLS failed: the server's certificate is not trusted "
                f"({exc.verify_message or exc.reason}); pass the CA that signed it "
                "(RemoteConfig.ca_file, --ca) or install it in the system's trust store")
    plain = url.replace("wss://", "ws://", 1)
    return (f"TLS failed ({exc.reason or type(exc).__name__}): the server does not speak "
            f"wss:// (one without a certificate serves ws://: {plain})")


class RemoteNavigator:
    """Talks to a navigator server. ``infer`` never raises: a lost server, a timeout or an
    error reply comes back as an unreadable reply, which the runtime treats as a miss; the
    next call reconnects (with backoff) and replays the episode's reset.

    ``connection`` is "ok" until the server is first lost, "lost" from a closed connection,
    a refused reconnect or a passed deadline until it answers again, then "back". Each change
    to "lost" or "back" is logged and passed to ``on_connection`` (on the calling thread: the
    driver's inference thread), once per change. With a listener the log line is INFO (the
    listener tells the operator), without one WARNING.
    """

    def __init__(self, config: RemoteConfig,
                 on_connection: ConnectionListener | None = None) -> None:
        self.config = config
        self.on_connection = on_connection
        self.connection = "ok"
        self._lost_at = 0.0
        self._ws: ClientConnection | None = None
        self.welcome: Welcome | None = None
        self._reset: Reset | None = None
        self._next_attempt = 0.0  # earliest time of the next reconnect attempt
        self._backoff = config.backoff_s
        self.reconnects = 0
        self.failures: list[str] = []
        self._lock = threading.RLock()  # one call on the socket at a time
        self._ssl = client_ssl_context(config)  # built once: a bad ca_file fails here
        self._limits = DEFAULT_LIMITS  # sized from the server's welcome once it comes
        self._refused = ""  # why the last reconnect was refused for good, if it was

    # ---- connection ----------------------------------------------------------------------

    def connect(self, deadline: float | None = None) -> Welcome:
        """Open the session (raises ServerError when refused or when TLS fails, OSError when
        unreachable): each attempt within ``connect_timeout_s``; a refusal that passes
        (``busy``, ``backoff``) is tried again when the server says, until ``deadline`` (a
        ``time.monotonic()`` instant: a call's own deadline) or without one for
        ``connect_timeout_s``."""
        if deadline is None:
            deadline = time.monotonic() + self.config.connect_timeout_s
        while True:
            try:
                return self._open(deadline)
            except ServerError as exc:
                left = deadline - time.monotonic()
                if exc.retry_s is None or exc.retry_s >= left:
                    raise
                log.info("%s; retrying in %.1f s", exc, exc.retry_s)
                time.sleep(exc.retry_s)

    def _open(self, deadline: float | None = None) -> Welcome:
        """One attempt at opening the session (see :meth:`connect`)."""
        self.close()
        timeout = self.config.connect_timeout_s
        if deadline is not None:
            timeout = max(0.01, min(timeout, deadline - time.monotonic()))
        try:
            # A long-lived connection: enter the context ourselves (close() leaves it).
            ws = connect(self.config.url, open_timeout=timeout,
                         max_size=4 * MAX_FRAME_BYTES, compression=None,
                         ssl=self._ssl).__enter__()
        except ssl.SSLError as exc:
            raise ServerError(f"cannot open {self.config.url}: "
                              f"{tls_failure(self.config.url, exc)}") from None
        except InvalidMessage as exc:
            hint = (" (a TLS server? use wss://)" if self.config.url.startswith("ws://")
                    else "")
            raise ServerError(f"cannot open {self.config.url}: {exc}{hint}") from None
        except (InvalidURI, InvalidHandshake) as exc:
            raise ServerError(f"cannot open {self.config.url}: {exc}") from None
        with contextlib.suppress(ConnectionClosed):  # refused at once: the reason is queued
            ws.send(encode(Hello(token=self.config.token)))
        try:
            answer = decode(self._recv(ws, timeout))
        except (ConnectionClosed, TimeoutError, RemoteProtocolError) as exc:
            ws.close()
            raise ServerError(f"handshake with {self.config.url} failed: {exc}") from None
        if isinstance(answer, Error):
            ws.close()
            retry: float | None = None
            if answer.code in TRANSIENT:
                said = _RETRY_IN.search(answer.message)
                retry = max(self.config.backoff_s, float(said.group(1)) if said else 0.0)
            hint = (f" (this client speaks protocol {PROTOCOL_VERSION}: upgrade livevln on the "
                    "server)" if answer.code == "version" else "")
            raise ServerError(f"server refused the session: {answer.code}: {answer.message}"
                              f"{hint}", retry, permanent=retry is None)
        if not isinstance(answer, Welcome):
            ws.close()
            raise ServerError(f"expected welcome, got {type(answer).__name__}")
        mine, theirs = self.config.time_scale, answer.time_scale
        if mine is not None and theirs is not None and not math.isclose(mine, theirs,
                                                                        rel_tol=1e-9):
            ws.close()
            raise ServerError(f"{self.config.url} simulates model time at --time-scale "
                              f"{theirs:g} and this client runs at --time-scale {mine:g}: "
                              "give serve, the robot and run the same --time-scale",
                              permanent=True)
        self._ws, self.welcome = ws, answer
        self._limits = Limits(max_frame_bytes=max(answer.max_frame_bytes, MAX_FRAME_BYTES),
                              horizon=answer.horizon)
        self._backoff = self.config.backoff_s
        return answer

    def _decode(self, data: bytes) -> Any:
        return decode(data, self._limits)

    def _drop_if_closed(self) -> None:
        """Forget a connection the server closed normally (1000: the session was idle past
        the server's idle_timeout_s), so that the next call reconnects before it sends. A
        connection lost any other way still fails the call that finds it gone."""
        ws = self._ws
        if ws is not None and ws.state is State.CLOSED and ws.close_code == 1000:
            log.info("server %s closed the idle session (%s): reconnecting", self.config.url,
                     ws.close_reason or "no reason given")
            self.close()

    @staticmethod
    def _recv(ws: ClientConnection, timeout: float) -> bytes:
        data = ws.recv(timeout=timeout)
        if isinstance(data, str):
            raise RemoteProtocolError("server sent a text frame")
        return data

    def close(self) -> None:
        if self._ws is not None:
            with contextlib.suppress(Exception):  # a dead socket fails to close in many ways
                self._ws.close()
            self._ws = None

    def start_episode(self, reset: Reset) -> None:
        """Tell the server which episode comes next (kept, and replayed after a reconnect);
        a server lost within ``reconnect_s`` is waited for."""
        with self._lock:
            self._reset = reset
            self._drop_if_closed()
            if self._ws is None and self._window_end() > time.monotonic():
                if not self._ensure(self._window_end()):  # the reset is replayed there
                    raise ServerError(self._gone_why())
                return
            if self._ws is None:
                try:
                    self.connect()
                except OSError as exc:
                    if self.connection != "lost":
                        raise
                    raise ServerError(f"{self._gone_why()}: {exc.strerror or exc}") from None
            self._send_reset()

    def _window_end(self) -> float:
        """Until when a lost server is waited for (0: it is not lost, or there is no
        reconnect window)."""
        if self.connection != "lost" or self.config.reconnect_s <= 0:
            return 0.0
        return self._lost_at + self.config.reconnect_s

    def _gone_why(self) -> str:
        if self._refused:
            return self._refused
        if self.config.reconnect_s > 0:
            return (f"server {self.config.url} lost for more than {self.config.reconnect_s:g} "
                    "s (the reconnect window)")
        return "server unreachable"

    def _send_reset(self, deadline: float | None = None) -> None:
        """Replay the episode's reset and wait for ready, by ``deadline`` when given (a
        reconnect inside a call), else within max(request_timeout_s, 10 s)."""
        assert self._ws is not None and self._reset is not None
        self._ws.send(encode(self._reset))
        if deadline is None:
            deadline = time.monotonic() + max(self.config.request_timeout_s, 10.0)
        while True:
            answer = self._decode(self._recv(self._ws, max(0.01, deadline - time.monotonic())))
            if isinstance(answer, Ready):
                return
            if isinstance(answer, Error):
                raise ServerError(f"server refused the episode: {answer.code}: {answer.message}",
                                  permanent=True)

    def _ensure(self, deadline: float, once: bool = False) -> bool:
        """Reconnect (replaying the episode's reset) with exponential backoff until
        ``deadline`` (``once``: one attempt, if its backoff is over); False when the server
        stayed unreachable, or refused us for good (``_refused`` says why)."""
        self._drop_if_closed()
        self._refused = ""
        while self._ws is None:
            now = time.monotonic()
            if now < self._next_attempt:
                if once or self._next_attempt >= deadline:
                    return False
                time.sleep(self._next_attempt - now)
            try:  # within the call's deadline: a reconnect must not outlast the call
                self._open(deadline)
                if self._reset is not None:
                    self._send_reset(deadline)
                self.reconnects += 1
                self._back("reconnected",
                           "" if self._reset is None else "episode reset replayed")
            except (OSError, ServerError, TimeoutError, ConnectionClosed,
                    RemoteProtocolError) as exc:
                self.close()
                self.failures.append(f"reconnect: {type(exc).__name__}: {exc}")
                self._lost(exc)
                if getattr(exc, "permanent", False):  # a token, a version, a time scale
                    self._refused = str(exc)
                    return False
                self._next_attempt = time.monotonic() + max(
                    self._backoff, getattr(exc, "retry_s", None) or 0.0)
                self._backoff = min(self.config.backoff_max_s, self._backoff * 2)
                if once or time.monotonic() >= deadline:
                    return False
        return True

    # ---- the Navigator port --------------------------------------------------------------

    @property
    def supports_prefix(self) -> bool:
        """As the server declared in its welcome."""
        return self.welcome.supports_prefix if self.welcome is not None else True

    def reset(self) -> None:
        pass  # the episode was announced by start_episode

    def infer(self, request: NavRequest) -> NavReply:
        with self._lock:
            return self._infer(request)

    def _infer(self, request: NavRequest) -> NavReply:
        started = time.monotonic()
        deadline = started + self.config.request_timeout_s
        message = Infer(round=request.round, t=request.observation.t,
                        frame=frame_to_wire(request.observation.frame),
                        pending=units_to_wire(request.pending), progress=request.progress,
                        steps_since_last=request.observation.steps_since_last,
                        instruction=request.instruction)
        data = encode(message)
        while True:
            window = self._window_end()
            if self._ws is None and window > 0:  # lost: wait for it within the window
                past = time.monotonic() >= window
                if not self._ensure(deadline if past else window, once=past):
                    return self._failed(request, self._gone_why())
                deadline = max(deadline, time.monotonic() + self.config.request_timeout_s)
            elif not self._ensure(deadline):
                if not self._refused and self._window_end() > time.monotonic():
                    continue  # lost just now: waited for within the window
                return self._failed(request, self._refused or "server unreachable")
            reply = self._ask(request, data, started, deadline)
            if reply is not None:
                return reply
            # The connection was lost within the reconnect window: the round is asked again
            # once the server is back (its reply is late, not failed).

    def _ask(self, request: NavRequest, data: bytes, started: float, deadline: float
             ) -> NavReply | None:
        """Send the request on the open connection and wait for its reply; None when the
        connection was lost and the reconnect window lets the round be asked again."""
        assert self._ws is not None
        try:
            sent = time.monotonic()  # before the send: the server may answer before it returns
            self._ws.send(data)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                answer = self._decode(self._recv(self._ws, left))
                if isinstance(answer, Reply) and answer.round == request.round:
                    received = time.monotonic()
                    if self.connection == "lost":  # lost to a deadline, never disconnected
                        self._back(f"round {request.round} answered")
                    timing = dict(answer.timing)
                    timing["client_s"] = received - started
                    timing["transport_s"] = (received - sent) - timing.get("server_s", 0.0)
                    return NavReply(request.round, units_from_wire(answer.units),
                                    answer.readable, answer.text, timing, answer.fatal)
                if isinstance(answer, Error) and answer.round in (None, request.round):
                    return self._failed(request, f"server error {answer.code}: {answer.message}")
                # A reply for an older round arrived late: never applied to this one.
        except TimeoutError as exc:
            # The reply may still come: carrying its round id, it is skipped when it does.
            self._lost(exc, f"no reply to round {request.round} within "
                            f"{self.config.request_timeout_s:g} s")
            return self._failed(request, "deadline passed")
        except (ConnectionClosed, OSError) as exc:
            self.close()
            self._lost(exc)
            if self._window_end() > time.monotonic():
                return None
            return self._failed(request, f"connection lost: {type(exc).__name__}")
        except RemoteProtocolError as exc:
            return self._failed(request, f"bad reply: {exc}")

    # ---- connection events ---------------------------------------------------------------

    def _lost(self, exc: BaseException, detail: str = "") -> None:
        if self.connection == "lost":
            log.debug("server %s still unreachable: %s: %s", self.config.url,
                      type(exc).__name__, exc)
            return
        self.connection = "lost"
        self._lost_at = time.monotonic()
        self._tell("lost", f"{loss_reason(exc)}: {detail or f'{type(exc).__name__}: {exc}'}")

    def _back(self, what: str, note: str = "") -> None:
        if self.connection != "lost":
            return
        self.connection = "back"
        self._tell("back", f"{what} after {time.monotonic() - self._lost_at:.1f} s"
                           + (f" ({note})" if note else ""))

    def _tell(self, state: str, detail: str) -> None:
        log.log(logging.INFO if self.on_connection is not None else logging.WARNING,
                "server %s %s: %s", self.config.url, state, detail)
        if self.on_connection is None:
            return
        try:
            self.on_connection(state, detail)
        except Exception:  # a listener's bug must not make infer raise
            log.exception("connection listener failed on %r", state)

    def _failed(self, request: NavRequest, why: str) -> NavReply:
        self.failures.append(why)
        return NavReply(request.round, (), readable=False, text=why)


def frame_to_wire(frame: Any) -> dict[str, Any]:
    """The robot's frame as a wire map: a pose as [x, y, yaw], an RGB array as JPEG.

    A key whose value is ``None`` (a robot without odometry, or no image yet) is left out:
    the protocol has no nil for ``pose``, ``rgb_jpeg`` or ``bumped``, and the server refuses
    ``pose: nil`` as malformed; an absent key is what a frame without it is on the wire.
    """
    from livevln.adapters.transport.codec import jpeg_encode

    if isinstance(frame, dict):
        out: dict[str, Any] = {}
        for key, value in frame.items():
            if value is None:
                continue
            if key == "pose" and hasattr(value, "yaw"):
                out["pose"] = [value.x, value.y, value.yaw]
            elif key == "rgb":
                out["rgb_jpeg"] = jpeg_encode(value)
            elif key == "depth":
                continue  # depth stays on the robot unless a navigator asks for it
            else:
                out[key] = value
        return out
    return {"value": frame}
