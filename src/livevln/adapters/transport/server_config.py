"""The navigator server's settings (:class:`ServerConfig`): its navigator, listener, TLS files, and
the limits on sessions, connections, rates, frames and images, each checked when built."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from livevln.adapters.transport.protocol import (
    MAX_FRAME_BYTES,
    Infer,
    Reset,
)
from livevln.core.errors import ConfigError
from livevln.core.validation import require_finite
from livevln.core.variants import NavigatorPreset
from livevln.ports.navigator import Navigator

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
    max_frame_bytes: int = MAX_FRAME_BYTES  # after the hello (before it: HELLO_FRAME_BYTES)
    workers: int = 4
    # Each of the TLS handshake, the WebSocket handshake and the hello must come this fast.
    hello_timeout_s: float = 5.0
    inputs: tuple[str, ...] = ("pose",)  # what the navigator needs in a frame
    # Simulated model time: built per episode from its reset, then (request, n_units) ->
    # the seconds a reply should take in all (the navigator's own time is subtracted).
    delay: Callable[[Reset], Callable[[Infer, int], float]] | None = None
    # The time scale of that simulated time (serve --profile --time-scale), announced in the
    # welcome (protocol 2) so that a client at another scale refuses it; None: none announced.
    time_scale: float | None = None
    # Per-request timing is logged at DEBUG (10 requests/s per robot); each session's
    # requests are summed up at INFO at most this often (None: only when it closes).
    summary_every_s: float | None = 60.0
    # TLS: a PEM certificate (chain) and its private key; both or neither. With them the
    # server speaks wss:// only (TLS 1.2 or later).
    tls_cert: str | Path | None = None
    tls_key: str | Path | None = None
    max_delay_s: float = 30.0  # the most simulated model time one reply may take
    max_sessions: int = 32  # authenticated sessions at once; more are refused with "busy"
    # Open connections, authenticated or not; beyond it the oldest unauthenticated one is
    # dropped. Keep it well under the descriptor limit (ulimit -n).
    max_connections: int = 256
    idle_timeout_s: float | None = 300.0  # an authenticated session silent this long is closed
    rate_per_s: float = 100.0  # messages per second per session, on average...
    rate_burst: int = 200  # ...and at once; beyond: an error "rate_limited", the frame dropped
    # A session whose frames are dropped for the rate this many times in quick succession
    # (the allowance refills at one a second) is closed (1008): a client pipelining 24k
    # messages a second got 203k "rate_limited" frames back.
    max_rate_violations: int = 50
    # Bytes per second per session (bursts of two full frames): beyond, the server reads the
    # session's frames more slowly and TCP pushes back on its sender.
    rate_bytes_per_s: float = 8 * 1024 * 1024
    # A frame's JPEG may claim at most this many pixels in its header (refused before it is
    # decoded: 2048x2048; a 4096x4096 progressive JPEG took 220 ms and 150 MB to decode)...
    max_image_pixels: int = 4 * 1024 * 1024
    # ...and a session's JPEGs this many pixels per second (bursts of two of the largest):
    # beyond, its frames are read more slowly, so that no session takes more than its share
    # of the decoding (a 640x480 robot at 10 Hz sends 3 Mpixel/s).
    rate_pixels_per_s: float = 10e6
    # After the n-th wrong token in a row from an address, its next wrong tokens are answered
    # (bad_token) only once auth_backoff_s * 2**(n-1) seconds have passed, at most
    # auth_backoff_max_s (0: at once). Every hello is checked: a right token is welcomed at
    # once, whatever its address did before.
    auth_backoff_s: float = 0.5
    auth_backoff_max_s: float = 60.0
    # Batching, off by default (max_batch 1). Infer requests of different sessions whose
    # navigators share a batch entry point (ports.navigator.batch_entry: the sessions of one
    # hf-qwen-vl model) go through one forward pass: a pass starts once max_batch requests
    # wait, every such session waits, or batch_window_s after the first of them arrived;
    # while a pass runs the next one gathers those that arrive meanwhile. Other navigators
    # never wait for company.
    batch_window_s: float = 0.0  # at most 1 s
    max_batch: int = 1

    def __post_init__(self) -> None:
        require_finite(self, "server")
        positive = {"max_frame_bytes": self.max_frame_bytes, "workers": self.workers,
                    "hello_timeout_s": self.hello_timeout_s, "max_sessions": self.max_sessions,
                    "max_connections": self.max_connections, "rate_per_s": self.rate_per_s,
                    "rate_burst": self.rate_burst, "rate_bytes_per_s": self.rate_bytes_per_s,
                    "max_batch": self.max_batch, "max_rate_violations": self.max_rate_violations,
                    "max_image_pixels": self.max_image_pixels,
                    "rate_pixels_per_s": self.rate_pixels_per_s}
        for name, value in positive.items():
            if not value > 0:
                raise ConfigError(f"server.{name} must be positive, got {value}")
        for name, value in {"max_delay_s": self.max_delay_s,
                            "auth_backoff_s": self.auth_backoff_s}.items():
            if value < 0:
                raise ConfigError(f"server.{name} must be >= 0, got {value}")
        if not 0 <= self.batch_window_s <= 1.0:
            raise ConfigError(f"server.batch_window_s must be in 0..1 s, got "
                              f"{self.batch_window_s}")
        if self.batch_window_s > 0 and self.max_batch == 1:
            raise ConfigError(f"server.batch_window_s ({self.batch_window_s:g} s) needs "
                              "server.max_batch > 1: with 1 there is no batching to wait for")
        if self.time_scale is not None and not self.time_scale > 0:
            raise ConfigError(f"server.time_scale must be positive or None, got "
                              f"{self.time_scale}")
        if self.idle_timeout_s is not None and not self.idle_timeout_s > 0:
            raise ConfigError(f"server.idle_timeout_s must be positive or None, got "
                              f"{self.idle_timeout_s}")
        if self.summary_every_s is not None and self.summary_every_s < 0:
            raise ConfigError(f"server.summary_every_s must be >= 0 or None, got "
                              f"{self.summary_every_s}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"server.port must be in 0..65535, got {self.port}")
        if self.max_frame_bytes < 1024:
            raise ConfigError(f"server.max_frame_bytes must be at least 1024, got "
                              f"{self.max_frame_bytes}")
        if self.max_connections < self.max_sessions:
            raise ConfigError(f"server.max_connections ({self.max_connections}) must be at "
                              f"least server.max_sessions ({self.max_sessions})")
        if self.auth_backoff_max_s < self.auth_backoff_s:
            raise ConfigError(f"server.auth_backoff_max_s ({self.auth_backoff_max_s}) must be "
                              f"at least server.auth_backoff_s ({self.auth_backoff_s})")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("server.tls_cert and server.tls_key go together: give both "
                              "(wss://) or neither (ws://)")

    @property
    def scheme(self) -> str:
        return "ws" if self.tls_cert is None else "wss"
