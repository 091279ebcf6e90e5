"""How a navigator's reply becomes a core event, and the order of simultaneous events; the
same rules in both drivers."""

from __future__ import annotations

import math

from livevln.core.events import ReplyFailed, ReplyReceived
from livevln.ports.navigator import NavReply

# At equal times a request is sent before its reply arrives, and a reply is applied before a
# unit boundary is judged: the paper's seamless-handoff rule is l_SI <= T_guard, so a reply
# that arrives exactly as the guard ends is not a miss.
RANK_SENT, RANK_REPLY, RANK_DONE = 0, 1, 2

TIE_S = 1e-9
"""Events are ordered on a grid of this step: times that round to the same nanosecond are equal
(sums of the same durations in another order differ by far less)."""


def reply_event(reply: NavReply, time_scale: float = 1.0) -> ReplyReceived | ReplyFailed:
    """A usable reply is received; an unreadable or empty one is a failed round (a miss),
    fatal when the navigator said so.
    The server's ``queue_s`` and ``itl_s`` are in wall seconds: divided by ``time_scale``,
    profile seconds, the core's."""
    if reply.readable and reply.units:
        queue_s = report_number(reply.timing.get("queue_s"))
        itl_s = report_number(reply.timing.get("itl_s"))
        return ReplyReceived(reply.round, reply.units,
                             None if queue_s is None else queue_s / time_scale,
                             None if itl_s is None else itl_s / time_scale)
    why = "unreadable answer" if not reply.readable else "empty answer"
    return ReplyFailed(reply.round, f"{why}: {reply.text}" if reply.text else why,
                       fatal=reply.fatal)


def report_number(value: object) -> float | None:
    """A server's report of a count or a time, if it is a usable one: a finite number >= 0
    (not a bool, nor an integer too large for a float)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) and number >= 0 else None


def wall_need_by(need_by: float | None, now: float, time_scale: float = 1.0) -> float | None:
    """``Runtime.need_by`` (profile seconds of the episode) as the request's ``need_by_s``:
    wall seconds from ``now``; None for never."""
    if need_by is None or not math.isfinite(need_by):
        return None
    return max(0.0, need_by - now) * time_scale


def order_key(t: float, rank: int) -> tuple[float, int]:
    """Sort key of an event at time ``t`` of a kind of ``rank``: by time to within TIE_S,
    then by rank."""
    return (round(t / TIE_S) * TIE_S, rank)
