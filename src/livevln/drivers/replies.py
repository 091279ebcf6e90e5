"""How a navigator's reply becomes a core event; the same rule in both drivers."""

from __future__ import annotations

from livevln.core.events import ReplyFailed, ReplyReceived
from livevln.ports.navigator import NavReply


def reply_event(reply: NavReply) -> ReplyReceived | ReplyFailed:
    """A usable reply is received; an unreadable or empty one is a failed round (a miss)."""
    if reply.readable and reply.units:
        return ReplyReceived(reply.round, reply.units)
    why = "unreadable answer" if not reply.readable else "empty answer"
    return ReplyFailed(reply.round, f"{why}: {reply.text}" if reply.text else why)
