"""Authentication of a hello: the token compared in constant time, and whether a refusal was for
the token (the failures counted per address by ``limits.AuthBackoff``)."""

from __future__ import annotations

import hashlib
import hmac

from livevln.adapters.transport.protocol import FieldError
from livevln.core.errors import RemoteProtocolError


def token_matches(given: object, expected: str) -> bool:
    """Compare a client's token in constant time, whatever its type or length."""
    if not isinstance(given, str):
        return False
    digest = [hashlib.sha256(s.encode("utf-8", "surrogatepass")).digest()
              for s in (given, expected)]
    return hmac.compare_digest(digest[0], digest[1])


def about_token(exc: RemoteProtocolError) -> bool:
    """Whether a hello was refused for its token (not a string, too long, too big)."""
    if not isinstance(exc, FieldError):
        return False
    return exc.where.removeprefix("hello.").split("[")[0].split(".")[0] == "token"
