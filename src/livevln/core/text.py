"""Text from outside (a server's answer, a file) made safe to print: control characters escaped."""

from __future__ import annotations

import re

_UNSAFE = re.compile("[\x00-\x1f\x7f-\x9f\u00ad\u061c\u180e\u200b-\u200f\u2028-\u202e"
                     "\u2060-\u206f\ufeff\ufff9-\ufffb]")
"""What a terminal acts on instead of showing, or what hides or reorders the text around it:
C0 and C1 controls and DEL (ESC starts ANSI sequences: colours, cursor moves, window titles,
OSC 8 links; CR rewrites a line), line and paragraph separators, bidirectional overrides and
isolates, zero-width and other invisible formatting characters."""


def _escaped(match: re.Match[str]) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code <= 0xFF else f"\\u{code:04x}"


def printable(text: str) -> str:
    """``text`` with each unsafe character (``_UNSAFE``: ESC, CR, newline, tab, BEL, bidi
    overrides, ...) written as its escape (``\\x1b``, ``\\u202e``), so that what came from a
    peer or a file cannot move the cursor, recolour or clear the terminal, retitle the window
    or forge a line of output. Everything else is kept (other scripts, accents, emoji; the
    zero-width joiner of an emoji sequence is escaped, as every invisible character is)."""
    return _UNSAFE.sub(_escaped, text)
