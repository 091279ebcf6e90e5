"""Navigator ports in front of existing servers: StreamVLN's /eval_vln, the LiveVLN demo server.

Neither server knows about committed prefixes, so both run in skip mode (``supports_prefix`` is
False): the runtime aligns each reply with what ran since its frame was captured.

Each call has one deadline (``ProxyConfig.timeout_s``) for the whole of it: connect, send,
every byte of the answer and its decoding, however slowly the server keeps sending; an answer
is read up to ``MAX_REPLY_BYTES`` and no further. Reply texts are made printable (control
characters escaped) before they leave.
"""

from __future__ import annotations

import contextlib
import http.client
import io
import json
import secrets
import ssl
import time
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from livevln.adapters.grammars import grammar
from livevln.adapters.robots.deadline_http import deadline_request, kept_sending
from livevln.core.errors import ConfigError
from livevln.core.text import printable
from livevln.core.units import STOP, ActionUnit, Kind
from livevln.core.validation import require_finite
from livevln.ports.navigator import NavReply, NavRequest

STREAMVLN_IDS = {0: STOP, 1: ActionUnit(Kind.FORWARD), 2: ActionUnit(Kind.TURN_LEFT),
                 3: ActionUnit(Kind.TURN_RIGHT)}

MAX_REPLY_BYTES = 1 << 20
"""Largest answer read from either server: StreamVLN's is a few dozen bytes (four action ids),
the demo's a few hundred (its actions and the model's text)."""


def multipart(fields: Sequence[tuple[str, str]], files: Sequence[tuple[str, str, bytes, str]]
              ) -> tuple[bytes, str]:
    """A multipart/form-data body: (name, value) fields and (name, filename, data, type) files."""
    boundary = f"livevln-{secrets.token_hex(12)}"
    out = io.BytesIO()
    for name, value in fields:
        out.write(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'
                  .encode())
        out.write(value.encode() + b"\r\n")
    for name, filename, data, ctype in files:
        out.write(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; '
                  f'filename="{filename}"\r\nContent-Type: {ctype}\r\n\r\n'.encode())
        out.write(data + b"\r\n")
    out.write(f"--{boundary}--\r\n".encode())
    return out.getvalue(), f"multipart/form-data; boundary={boundary}"


def _encode(rgb: Any, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format=fmt)
    return buf.getvalue()


def _address(url: str) -> tuple[str, int, str, bool]:
    """(host, port, base path, https) of a server's base URL; ConfigError when it is not an
    http:// or https:// URL with a host and no credentials."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ConfigError(f"proxy.url must be an http:// or https:// URL with a host, "
                          f"got {url!r}")
    if parts.username is not None or parts.password is not None:
        raise ConfigError("proxy.url: no credentials in the URL (it is written to manifests "
                          "and logs)")
    https = parts.scheme == "https"
    try:
        port = parts.port or (443 if https else 80)
    except ValueError as exc:
        raise ConfigError(f"proxy.url {url!r}: {exc}") from None
    return parts.hostname, port, parts.path.rstrip("/"), https


class ReplyTooLarge(http.client.HTTPException):
    """An answer over ``MAX_REPLY_BYTES``: refused unread past the limit."""


def _post(config: ProxyConfig, path: str, body: bytes, ctype: str, deadline: float
          ) -> tuple[int, bytes]:
    """POST ``body`` to the server's ``path``, the whole call (connect, send, every byte of
    the answer) by ``deadline`` (a ``time.monotonic()`` instant): (status, body). Raises
    TimeoutError past it, ReplyTooLarge over ``MAX_REPLY_BYTES``, OSError or
    http.client.HTTPException when the call fails."""
    host, port, base, https = _address(config.url)
    tls = ssl.create_default_context() if https else None
    headers = {"Content-Type": ctype, "Connection": "close", "User-Agent": "livevln"}
    status, raw = deadline_request(host, port, "POST", base + path, body, headers, deadline,
                                   MAX_REPLY_BYTES + 1, tls)
    if len(raw) > MAX_REPLY_BYTES:
        raise ReplyTooLarge(f"answer larger than {MAX_REPLY_BYTES >> 20} MiB "
                            "(proxies.MAX_REPLY_BYTES), refused unread past it")
    return status, raw


def _frame_rgb(request: NavRequest) -> Any:
    frame = request.observation.frame
    return frame.get("rgb") if isinstance(frame, dict) else None


def _late(config: ProxyConfig, who: str, sending: bool = False) -> str:
    said = "it kept sending without finishing an answer" if sending else "unreachable"
    return (f"{who} server {said}: no whole answer within {config.timeout_s:g} s (the "
            "deadline of one call: connect, send, every byte)")


def _ask(config: ProxyConfig, path: str, body: bytes, ctype: str, who: str, deadline: float,
         round_: int) -> bytes | NavReply:
    """POST to an upstream server: the body on 200, else the failed reply (a miss; fatal when
    the server kept sending past the deadline without finishing its answer)."""
    try:
        status, raw = _post(config, path, body, ctype, deadline)
    except TimeoutError as exc:
        sending = kept_sending(exc)
        return _reply(round_, (), False, _late(config, who, sending), fatal=sending)
    except ReplyTooLarge as exc:
        return _reply(round_, (), False, f"bad {who} answer: {exc}")
    except (OSError, http.client.HTTPException) as exc:
        return _reply(round_, (), False, f"{who} server unreachable: {type(exc).__name__}: {exc}")
    if status != 200:
        return _reply(round_, (), False, f"{who} server HTTP {status}")
    return raw


def _json(raw: bytes) -> Any:
    """The answer's JSON; ValueError when it is none (too deep a nesting included)."""
    try:
        return json.loads(raw)
    except RecursionError:
        raise ValueError("JSON nested too deep") from None


def _reply(round_: int, units: tuple[ActionUnit, ...], readable: bool, text: str,
           fatal: bool = False) -> NavReply:
    """A proxy's reply, its text printable (a server's words, shown in reasons and logs)."""
    return NavReply(round_, units, readable, printable(text), fatal=fatal)


@dataclass(frozen=True, slots=True)
class ProxyConfig:
    url: str  # the server's base URL, e.g. http://gpu:5801
    timeout_s: float = 5.0  # one whole call's deadline: connect, send, every byte, decode

    def __post_init__(self) -> None:
        require_finite(self, "proxy")
        _address(self.url)
        if self.timeout_s <= 0:
            raise ConfigError(f"proxy.timeout_s must be > 0, got {self.timeout_s}")


class StreamVLNProxy:
    """StreamVLN's real-world server: ``POST /eval_vln``, multipart with file ``image`` (JPEG)
    and form field ``json`` = {"reset": bool}; answers {"action": [a0, a1, a2, a3]} with ids
    0 STOP, 1 forward, 2 left, 3 right (or [0] after STOP). One global session on the server.
    """

    supports_prefix = False

    def __init__(self, config: ProxyConfig) -> None:
        self.config = config
        self._first = True
        self.calls = 0

    def reset(self) -> None:
        self._first = True

    def infer(self, request: NavRequest) -> NavReply:
        deadline = time.monotonic() + self.config.timeout_s  # the whole call's, decoding too
        rgb = _frame_rgb(request)
        if rgb is None:
            return NavReply(request.round, (), False, "no RGB frame to send")
        body, ctype = multipart([("json", json.dumps({"reset": self._first}))],
                                [("image", "frame.jpg", _encode(rgb, "JPEG"), "image/jpeg")])
        raw = _ask(self.config, "/eval_vln", body, ctype, "streamvln", deadline, request.round)
        if isinstance(raw, NavReply):
            return raw
        self.calls += 1
        self._first = False
        try:
            actions = _json(raw)["action"]
            units = tuple(STREAMVLN_IDS[int(a)] for a in actions)
        except (ValueError, KeyError, TypeError, OverflowError) as exc:
            return _reply(request.round, (), False,
                          f"bad streamvln answer: {type(exc).__name__}: {str(exc)[:200]}")
        if time.monotonic() > deadline:
            return _reply(request.round, (), False, _late(self.config, "streamvln"))
        if not units:
            return NavReply(request.round, (), False, "streamvln answered no action")
        stop = next((i for i, u in enumerate(units) if u.is_stop), None)
        return NavReply(request.round, units if stop is None else units[: stop + 1],
                        text=json.dumps(actions))


class LiveVLNDemoProxy:
    """The LiveVLN authors' demo server: ``POST /reset`` clears it; ``POST /get_action``
    multipart with ``goal`` (the instruction as a JSON string), ``history_000_image``, ...
    (PNG frames since the last request) and ``image`` (the current frame) answers
    {"action_e", "guard_g", "action": [action_e, guard_g], "actions", "llm_output"}.

    The whole predicted continuation is in ``actions`` (ids as StreamVLN's, or sub-action
    text); ``llm_output`` is parsed with the NaVIDA grammar when ``actions`` is missing.
    History: the frames this proxy sent since its previous request are the frames the robot
    gave it; a robot that senses only at requests gives one frame per request.
    """

    supports_prefix = False

    def __init__(self, config: ProxyConfig, history_limit: int = 8) -> None:
        self.config = config
        self.history_limit = history_limit
        self._history: list[bytes] = []
        self.calls = 0

    def reset(self) -> None:
        self._history = []
        # If the server is down, the next get_action reports it as unreachable.
        with contextlib.suppress(OSError, http.client.HTTPException):
            _post(self.config, "/reset", b"{}", "application/json",
                  time.monotonic() + self.config.timeout_s)

    def infer(self, request: NavRequest) -> NavReply:
        deadline = time.monotonic() + self.config.timeout_s  # the whole call's, decoding too
        rgb = _frame_rgb(request)
        if rgb is None:
            return NavReply(request.round, (), False, "no RGB frame to send")
        png = _encode(rgb, "PNG")
        files = [(f"history_{i:03d}_image", f"history_{i:03d}.png", data, "image/png")
                 for i, data in enumerate(self._history[-self.history_limit:])]
        files.append(("image", "image.png", png, "image/png"))
        body, ctype = multipart([("goal", json.dumps(request.instruction))], files)
        raw = _ask(self.config, "/get_action", body, ctype, "livevln", deadline, request.round)
        if isinstance(raw, NavReply):
            return raw
        self.calls += 1
        self._history = [png]
        try:
            answer = _json(raw)
        except ValueError:
            return NavReply(request.round, (), False, "livevln server answered non-JSON")
        units = self._units(answer)
        if time.monotonic() > deadline:
            return _reply(request.round, (), False, _late(self.config, "livevln"))
        if not units:
            return NavReply(request.round, (), False, "livevln server answered no action")
        return _reply(request.round, units, True, str(answer.get("llm_output", "")))

    @staticmethod
    def _units(answer: Any) -> tuple[ActionUnit, ...]:
        if not isinstance(answer, dict):
            return ()
        actions = answer.get("actions")
        units: list[ActionUnit] = []
        if isinstance(actions, list) and actions:
            for a in actions:
                if isinstance(a, int) and a in STREAMVLN_IDS:
                    units.append(STREAMVLN_IDS[a])
                elif isinstance(a, str):
                    parsed = grammar("navida").parse(a)
                    if not parsed.readable:
                        break
                    units.extend(parsed.units)
                else:
                    break
        elif isinstance(answer.get("llm_output"), str):
            parsed = grammar("navida").parse(answer["llm_output"])
            units = list(parsed.units) if parsed.readable else []
        stop = next((i for i, u in enumerate(units) if u.is_stop), None)
        return tuple(units if stop is None else units[: stop + 1])
