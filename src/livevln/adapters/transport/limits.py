"""The server's limits as pure bookkeeping: a token bucket per session, failed authentications
per address with exponential backoff, the open connections (the oldest unauthenticated one is
the first to drop) and a log throttle.

Nothing here reads a clock or does I/O: the server passes ``now`` (monotonic seconds) in, so
every rule is tested by feeding times.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(slots=True)
class TokenBucket:
    """``rate_per_s`` tokens a second on average, ``burst`` at once (messages, or bytes)."""

    rate_per_s: float
    burst: float
    tokens: float = float("nan")  # nan: full at the first call
    stamp: float = 0.0

    def _refill(self, now: float) -> None:
        if math.isnan(self.tokens):
            self.tokens, self.stamp = self.burst, now
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate_per_s)
        self.stamp = now

    def allow(self, now: float) -> bool:
        """Take one token if there is one."""
        self._refill(now)
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False

    def take(self, amount: float, now: float) -> float:
        """Take ``amount`` tokens, into debt if need be; the seconds until the debt is paid."""
        self._refill(now)
        self.tokens -= amount
        return 0.0 if self.tokens >= 0 else -self.tokens / self.rate_per_s


@dataclass(slots=True)
class _Strikes:
    failures: int = 0
    until: float = 0.0  # refused without a check until then


class AuthBackoff:
    """Failed authentications per address: after the n-th failure in a row the address is
    refused for ``base_s * 2**(n-1)`` seconds, at most ``max_s``. A success clears the address;
    so does a quiet period of ``max_s`` after its block ends. At most ``capacity`` addresses are
    remembered (the least recently failed are forgotten first). ``base_s = 0`` turns it off."""

    def __init__(self, base_s: float, max_s: float, capacity: int = 4_096) -> None:
        self.base_s = base_s
        self.max_s = max_s
        self.capacity = capacity
        self._strikes: OrderedDict[str, _Strikes] = OrderedDict()

    def wait_s(self, address: str, now: float) -> float:
        """Seconds this address must still wait (0: it may try)."""
        strikes = self._strikes.get(address)
        if strikes is None:
            return 0.0
        if now >= strikes.until + self.max_s:
            del self._strikes[address]
            return 0.0
        return max(0.0, strikes.until - now)

    def failed(self, address: str, now: float) -> float:
        """Count a failure; the seconds the address is now refused for."""
        if self.base_s <= 0:
            return 0.0
        self.wait_s(address, now)  # forgets an expired record
        strikes = self._strikes.pop(address, None) or _Strikes()
        strikes.failures += 1
        delay = min(self.max_s, self.base_s * 2.0 ** min(strikes.failures - 1, 64))
        strikes.until = now + delay
        self._strikes[address] = strikes  # the most recent last
        while len(self._strikes) > self.capacity:
            self._strikes.popitem(last=False)
        return delay

    def succeeded(self, address: str) -> None:
        self._strikes.pop(address, None)

    def __len__(self) -> int:
        return len(self._strikes)


class Connections(Generic[T]):
    """The open connections, and which of them have not authenticated yet (oldest first)."""

    def __init__(self) -> None:
        self._open: set[T] = set()
        self._unauthenticated: dict[T, float] = {}  # insertion order: the oldest first
        self.churn = 0  # connections opened and closed since the owner last reset it

    def opened(self, conn: T, now: float) -> None:
        self._open.add(conn)
        self._unauthenticated[conn] = now
        self.churn += 1

    def authenticated(self, conn: T) -> None:
        self._unauthenticated.pop(conn, None)

    def replace(self, old: T, new: T) -> None:
        """``new`` stands for ``old`` from now on (a TCP connection whose TLS handshake is
        done): counted once, opened when ``old`` was, in its place among the oldest."""
        if old not in self._open:
            return
        self._open.discard(old)
        self._open.add(new)
        if old in self._unauthenticated:
            self._unauthenticated = {(new if k is old else k): v
                                     for k, v in self._unauthenticated.items()}

    def is_authenticated(self, conn: T) -> bool:
        return conn in self._open and conn not in self._unauthenticated

    def closed(self, conn: T) -> None:
        if conn in self._open:
            self.churn += 1
        self._open.discard(conn)
        self._unauthenticated.pop(conn, None)

    @property
    def count(self) -> int:
        return len(self._open)

    @property
    def unauthenticated(self) -> int:
        return len(self._unauthenticated)

    def oldest_unauthenticated(self, n: int, opened_before: float | None = None) -> list[T]:
        """Up to ``n`` unauthenticated connections, the oldest first (only those opened before
        ``opened_before`` when given)."""
        out: list[T] = []
        for conn, opened in self._unauthenticated.items():
            if len(out) >= n or (opened_before is not None and opened >= opened_before):
                break
            out.append(conn)
        return out


class LogThrottle:
    """At most one log line per key every ``every_s``; the lines held back are counted and
    reported with the next one."""

    def __init__(self, every_s: float = 1.0, capacity: int = 1_024) -> None:
        self.every_s = every_s
        self.capacity = capacity
        self._last: OrderedDict[str, tuple[float, int]] = OrderedDict()

    def allow(self, key: str, now: float, every_s: float | None = None) -> int | None:
        """None: hold this line back; else log it, with this many held back since the last
        (``every_s`` overrides the throttle's period for this key)."""
        last = self._last.get(key)
        if last is not None and now - last[0] < (self.every_s if every_s is None else every_s):
            self._last[key] = (last[0], last[1] + 1)
            return None
        held = 0 if last is None else last[1]
        self._last.pop(key, None)
        self._last[key] = (now, 0)
        while len(self._last) > self.capacity:
            self._last.popitem(last=False)
        return held
