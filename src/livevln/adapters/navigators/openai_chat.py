"""A navigator served by vLLM or any OpenAI-compatible server: frames and instruction as a chat.

``livevln run --server navida+openai://gpu:8000/v1`` (``navida+openai+https://`` for TLS)
sends every request as ``POST {base}/chat/completions``: one user message with the frames as
``image_url`` parts (base64 JPEG data URLs; up to ``history`` evenly spaced earlier frames, first
and last kept, then the current one) and the prompt, a template file filled in per request
(``prompt.py``; ``?template=FILE``, by default NaVIDA's prompt, the Hugging Face backend's);
greedy (temperature 0) with a cap on new tokens unless ``?temperature=``, ``?top_p=``, ``?seed=``
and the other sampling parameters of ``sampling.py`` say otherwise. The committed prefix is
forced as a final assistant message that the server continues (vLLM's
``"continue_final_message": true, "add_generation_prompt": false``: the reply holds only the
continuation); a server without that runs in skip mode (``?prefix=skip``). The reply text is
parsed with the action grammar (``?grammar=NAME``, any of ``GRAMMARS``; NaVIDA's by default).

The model is ``?model=NAME`` or, without it, the one model ``GET {base}/models`` lists. The API
key (``livevln run``'s token) is sent as ``Authorization: Bearer``; it is never logged, never in
an error and never in the config's repr. ``infer`` never raises: HTTP errors, timeouts, refused
connections and garbage text are unreadable replies whose text says what happened.

One deadline, ``timeout_s``, bounds each whole call (connect, send, every byte of the answer,
its decoding), however slowly the server keeps sending; an answer is read up to
``MAX_REPLY_BYTES``. Every reply's text leaves through ``_shown``: the key removed, control
characters escaped.
"""

from __future__ import annotations

import base64
import http.client
import json
import logging
import re
import socket
import ssl
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.grammars import GRAMMARS, grammar
from livevln.adapters.navigators.hf_qwen import after_prefix, evenly_spaced
from livevln.adapters.navigators.prompt import PromptFields, load_template
from livevln.adapters.navigators.remote import ServerError
from livevln.adapters.navigators.sampling import SAMPLING, known_sampling, sampling_params
from livevln.adapters.robots.deadline_http import deadline_response, kept_sending
from livevln.core.errors import ConfigError
from livevln.core.text import printable
from livevln.core.units import ActionUnit
from livevln.core.validation import require_finite
from livevln.drivers.replies import report_number
from livevln.ports.navigator import NavReply, NavRequest, OnUnits

log = logging.getLogger("livevln.openai_chat")

CHAT_SCHEMES = {"navida+openai": "http", "navida+openai+https": "https"}
"""``--server`` schemes of this navigator and the transport each means."""

QUERY_KEYS = ("model", "prefix", "history", "max_tokens", "priority", "grammar", "template",
              *SAMPLING)
"""What the query of a ``navida+openai://`` URL may set."""

PREFIX_FIELDS = ("continue_final_message", "add_generation_prompt")
"""The request fields that force the committed prefix (vLLM's chat API extension)."""

SKIP_HINT = ("run in skip mode: add ?prefix=skip to the --server URL "
             "(ChatConfig.continue_prefix=False)")

MAX_REPLY_BYTES = 1 << 20
"""Largest answer read from the server: a chat reply of a few tokens is a few hundred bytes."""

NEVER_S = 3600.0
"""A request whose reply is never needed (a refresh) is due this far ahead, after any other."""

USAGE_FIELDS = {"prompt_tokens": ("prompt_tokens", 1.0), "completion_tokens": ("new_tokens", 1.0)}
METRICS_FIELDS = {"queue_time_ms": ("queue_s", 0.001), "mean_itl_ms": ("itl_s", 0.001)}
"""What of an answer's ``usage`` (whole numbers) and vLLM's ``metrics`` a reply reports, as
(its timing key, the factor to it)."""

MAX_HISTORY = 32
MAX_TOKENS = 1024


@dataclass(frozen=True, slots=True)
class ChatConfig:
    base_url: str  # http(s)://host:port/v1: what {base}/chat/completions is under
    model: str = ""  # "" for the one model GET {base}/models lists
    api_key: str = field(default="", repr=False)  # sent as a Bearer token, shown nowhere
    grammar: str = "navida"  # a name of GRAMMARS: how the answer is read and the prefix written
    # The prompt template file ($instruction, $history, $round, $pending, $grammar); "": the
    # default, NaVIDA's prompt (prompts/navida.txt).
    template: str = ""
    history: int = 8  # earlier frames sent besides the current one (evenly spaced)
    max_tokens: int = 32
    # Sampling parameters sent as they are (names of sampling.SAMPLING, checked there);
    # without temperature, 0 (greedy).
    sampling: tuple[tuple[str, Any], ...] = ()
    timeout_s: float = 5.0  # one whole HTTP call's deadline: connect, send, every byte, decode
    # Force the committed prefix as a final assistant message the server continues; False:
    # skip mode, for servers without continue_final_message.
    continue_prefix: bool = True
    # Send vLLM's request priority (lower first): when the robot needs the reply, as epoch
    # milliseconds. Only for a vLLM run with --scheduling-policy priority (it refuses a
    # priority otherwise).
    priority: bool = False

    def __post_init__(self) -> None:
        require_finite(self, "chat")
        if not self.base_url.startswith(("http://", "https://")):
            raise ConfigError(f"chat.base_url must be an http:// or https:// URL, "
                              f"got {self.base_url!r}")
        try:
            port = urllib.parse.urlsplit(self.base_url).port
        except ValueError as exc:  # not a number, or out of range
            raise ConfigError(f"chat.base_url {self.base_url!r}: {exc}") from None
        if port == 0:
            raise ConfigError(f"chat.base_url {self.base_url!r}: port 0")
        if not 0 <= self.history <= MAX_HISTORY:
            raise ConfigError(f"chat.history must be in 0..{MAX_HISTORY}, got {self.history}")
        if not 1 <= self.max_tokens <= MAX_TOKENS:
            raise ConfigError(f"chat.max_tokens must be in 1..{MAX_TOKENS}, "
                              f"got {self.max_tokens}")
        if self.timeout_s <= 0:
            raise ConfigError(f"chat.timeout_s must be > 0, got {self.timeout_s}")
        try:
            grammar(self.grammar)
        except KeyError as exc:  # an unknown grammar fails here, with the known ones
            raise ConfigError(f"chat.grammar: {exc.args[0]}") from None
        load_template(self.template)  # a missing or bad template fails here, in one line
        unknown = sorted({name for name, _ in self.sampling} - set(SAMPLING))
        if unknown:
            raise ConfigError(f"chat.sampling: unknown parameter {unknown[0]}; known: "
                              f"{known_sampling()}")


def is_chat_url(server: str) -> bool:
    """Whether ``--server`` names an OpenAI-compatible chat server."""
    return urllib.parse.urlsplit(server).scheme in CHAT_SCHEMES


def chat_config(server: str, api_key: str = "", timeout_s: float = 5.0) -> ChatConfig:
    """The config of a ``navida+openai://host:port/v1?model=NAME`` URL (query keys: model,
    prefix=force|skip, history, max_tokens, priority=deadline, grammar, template and the
    sampling parameters of ``SAMPLING``); ConfigError names what is wrong."""
    parts = urllib.parse.urlsplit(server)
    transport = CHAT_SCHEMES.get(parts.scheme)
    if transport is None:
        raise ConfigError(f"--server {server!r}: expected {' or '.join(CHAT_SCHEMES)}://"
                          "host:port/v1")
    if parts.username is not None or parts.password is not None:
        raise ConfigError("--server: no credentials in the URL (it is written to manifests "
                          "and logs): pass the API key with --token-file or $LIVEVLN_TOKEN")
    if not parts.hostname:
        raise ConfigError(f"--server {server!r}: no host")
    query = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    unknown = sorted(set(query) - set(QUERY_KEYS))
    if unknown:  # named, never echoed with their values; a name that is not a word may be one
        names = ", ".join(k if re.fullmatch(r"[a-z_]{1,20}", k) else "(one not shown)"
                          for k in unknown)
        raise ConfigError(f"--server: unknown option {names} in the URL's query; "
                          "known: model=NAME, prefix=force|skip, history=N, max_tokens=N, "
                          "priority=deadline, grammar=NAME, template=FILE, and the sampling "
                          f"parameters {known_sampling()} "
                          "(an API key goes in --token-file or $LIVEVLN_TOKEN)")
    repeated = sorted(k for k, v in query.items() if len(v) > 1 and k not in SAMPLING)
    if repeated:
        raise ConfigError(f"--server: {', '.join(repeated)} given more than once in the query")
    one = {k: v[0] for k, v in query.items()}
    prefix = one.get("prefix", "force")
    if prefix not in ("force", "skip"):
        raise ConfigError(f"--server: prefix must be force or skip, got {prefix!r}")
    priority = one.get("priority", "none")
    if priority not in ("none", "deadline"):
        raise ConfigError(f"--server: priority must be deadline (vLLM's "
                          f"--scheduling-policy priority) or none, got {priority!r}")
    name = one.get("grammar", "navida")
    if name not in GRAMMARS:
        raise ConfigError(f"--server: unknown grammar {name!r}; known: {', '.join(GRAMMARS)}")
    base = urllib.parse.urlunsplit((transport, parts.netloc, parts.path.rstrip("/"), "", ""))
    max_tokens = _int_option(one, "max_tokens", 32)
    return ChatConfig(base_url=base, model=one.get("model", ""), api_key=api_key,
                      grammar=name, template=one.get("template", ""),
                      history=_int_option(one, "history", 8), max_tokens=max_tokens,
                      sampling=sampling_params(query, max_tokens), timeout_s=timeout_s,
                      continue_prefix=prefix == "force", priority=priority == "deadline")


def _int_option(query: dict[str, str], key: str, default: int) -> int:
    text = query.get(key)
    if text is None:
        return default
    if not text.isdigit():
        raise ConfigError(f"--server: {key} must be a whole number, got {text!r}")
    return int(text)


def open_chat_navigator(server: str, api_key: str = "", timeout_s: float = 5.0
                        ) -> ChatNavigator:
    """The navigator of a ``navida+openai://`` URL, its model resolved (raises ServerError or
    ConfigError when the server cannot be reached, refuses the key or serves no such model)."""
    navigator = ChatNavigator(chat_config(server, api_key, timeout_s))
    navigator.connect()
    return navigator


class ChatNavigator:
    """The Navigator port on an OpenAI-compatible chat-completions server."""

    inputs = ("rgb",)
    concurrent = True  # a connection per request: a hedge need not wait for the one it hedges

    def __init__(self, config: ChatConfig) -> None:
        self.config = config
        self.grammar = grammar(config.grammar)
        self.prompt = load_template(config.template)
        self.model = config.model
        self.history: list[str] = []  # this episode's frames, as base64 JPEG
        self._lock = threading.Lock()  # a hedge's call runs beside its round's (concurrent)
        self.calls = 0
        self.failures: list[str] = []
        parts = urllib.parse.urlsplit(config.base_url)
        self._host = parts.hostname or ""
        https = parts.scheme == "https"
        self._port = parts.port or (443 if https else 80)
        self._path = parts.path
        # Redirects are never followed (they would carry the key elsewhere), nor are proxies
        # of the environment used: deadline_response speaks to the server alone.
        self._tls = ssl.create_default_context() if https else None

    def __repr__(self) -> str:
        return f"ChatNavigator({self.config!r})"

    @property
    def supports_prefix(self) -> bool:
        """False in skip mode (``continue_prefix`` off)."""
        return self.config.continue_prefix

    # ---- HTTP ----------------------------------------------------------------------------

    def _headers(self, body: bytes | None, accept: str) -> dict[str, str]:
        """The request's headers: JSON ``body`` if any, the key as a Bearer token."""
        headers = {"Accept": accept, "Connection": "close", "User-Agent": "livevln"}
        if body is not None:
            headers["Content-Type"] = "application/json"
        if self.config.api_key:
            headers["Authorization"] = f"Bearer {self.config.api_key}"
        return headers

    def _deadline(self) -> float:
        """The deadline of a call that starts now (a ``time.monotonic()`` instant)."""
        return time.monotonic() + self.config.timeout_s

    def _call(self, method: str, path: str, body: dict[str, Any] | None, deadline: float
              ) -> tuple[int, bytes]:
        """One HTTP call, whole by ``deadline``: (status, body). Raises TimeoutError past the
        deadline, OSError when nothing answered, http.client.HTTPException when the answer
        was not HTTP or too large."""
        data = None if body is None else json.dumps(body).encode()
        with deadline_response(self._host, self._port, method, self._path + path, data,
                               self._headers(data, "application/json"), deadline,
                               self._tls) as reply:
            return reply.status, _read(reply)

    def _call_stream(self, body: dict[str, Any], on_text: Callable[[str], None],
                     deadline: float
                     ) -> tuple[int, bytes, tuple[str, dict[str, float]] | None]:
        """POST a streaming chat request, the whole stream by ``deadline``: (status, the
        body of an answer that is not a stream, the streamed text and report or None). Each
        server-sent chunk's text, the whole text so far, goes to ``on_text``. Raises as
        ``_call`` does."""
        data = json.dumps(body).encode()
        with deadline_response(self._host, self._port, "POST",
                               self._path + "/chat/completions", data,
                               self._headers(data, "text/event-stream"), deadline,
                               self._tls) as reply:
            stream = (reply.getheader("Content-Type") or "").startswith("text/event-stream")
            if reply.status != 200 or not stream:
                return reply.status, _read(reply), None
            return reply.status, b"", _event_stream(reply, on_text)

    def _settler(self, request: NavRequest, prefix: str, on_units: OnUnits
                 ) -> Callable[[str], None]:
        """What hands the settled units of the text so far to ``on_units``, once each."""
        told = 0

        def on_text(text: str) -> None:
            nonlocal told
            parsed = self.grammar.parse(prefix + text)
            # Text after the last unit (the next one begun) settles it; else it may grow.
            settled: tuple[ActionUnit, ...] | None = (
                parsed.units if not parsed.complete else parsed.units[:-1])
            if prefix and settled is not None:
                settled = after_prefix(settled, request.pending)
            if settled and len(settled) > told:
                told = len(settled)
                on_units(settled)

        return on_text

    def _scrub(self, text: str) -> str:
        """``text`` (a server's words) without the API key, should the server echo it, as it
        is or JSON-escaped."""
        key = self.config.api_key
        if not key:
            return text
        for form in dict.fromkeys((key, json.dumps(key)[1:-1],
                                   json.dumps(key)[1:-1].replace("/", "\\/"))):
            text = text.replace(form, "***")
        return text

    def _shown(self, reply: NavReply) -> NavReply:
        """The reply as it leaves the navigator: every reply's text, whatever it holds (the
        model's answer, a server's error, an exception's message), goes to the runtime's
        reasons, hence to stderr, the run's JSON and the event log. The key is removed and
        control characters escaped (``printable``) here, once for all of them."""
        text = printable(self._scrub(reply.text))
        if not reply.readable:
            self.failures.append(text)
        return reply if text == reply.text else NavReply(reply.round, reply.units,
                                                         reply.readable, text, reply.timing)

    def _message(self, raw: bytes) -> str:
        """What an error answer says, the key removed before it is cut short, and again
        after decoding (a server may echo it JSON-escaped)."""
        key = self.config.api_key.encode()
        return self._scrub(server_message(raw.replace(key, b"***") if key else raw))

    def _http_error(self, status: int, raw: bytes, path: str) -> str:
        message = self._message(raw)
        said = f"HTTP {status}" + (f": {message}" if message else "")
        if status in (401, 403):
            return (f"the server refused the API key ({said}): pass it with --token-file or "
                    "$LIVEVLN_TOKEN")
        if status == 404:
            return f"{self.config.base_url}{path}: {said} (does the base URL end in /v1?)"
        if 300 <= status < 400:
            return f"{said}: redirects are not followed; point --server at the final URL"
        return f"chat server {said}"

    def _unreachable(self, exc: BaseException) -> str:
        reason: Any = exc
        if isinstance(reason, ConnectionRefusedError):
            return "connection refused (is the server running there, on that port?)"
        if isinstance(reason, socket.gaierror):
            return "unknown host"
        if isinstance(reason, TimeoutError):
            return (f"no whole answer within {self.config.timeout_s:g} s (the deadline of "
                    "one call: connect, send, every byte)")
        if isinstance(reason, ssl.SSLError):
            return (f"TLS failed ({reason.reason or type(reason).__name__}): does the server "
                    "speak https, with a certificate this machine trusts?")
        return self._scrub(getattr(reason, "strerror", None) or
                           f"{type(reason).__name__}: {reason}")

    # ---- the model -----------------------------------------------------------------------

    def connect(self) -> str:
        """Check the server and the key with ``GET {base}/models`` and settle the model: the
        one named, which must be listed, or the only one listed. Raises ServerError or
        ConfigError, in one line that says what to fix."""
        base = self.config.base_url
        try:
            status, raw = self._call("GET", "/models", None, self._deadline())
        except OSError as exc:
            raise ServerError(f"cannot reach {base}: {self._unreachable(exc)}") from None
        except http.client.HTTPException as exc:
            raise ServerError(f"{base}/models: bad answer: {self._scrub(str(exc))}") from None
        if status == 404 and self.config.model:
            return self.model  # a server without a model list: take the name as given
        if status != 200:
            raise ServerError(f"{base}: {self._http_error(status, raw, '/models')}")
        ids = model_ids(raw)
        if ids is None:
            raise ServerError(f"{base}/models did not answer an OpenAI model list")
        if self.config.model:
            if self.config.model not in ids:
                raise ConfigError(f"--server: {base} does not serve model "
                                  f"{self.config.model!r}; it serves: "
                                  f"{', '.join(ids) or 'nothing'}")
            return self.model
        if len(ids) != 1:
            served = f"{len(ids)} models ({', '.join(ids)})" if ids else "no model"
            raise ConfigError(f"--server: {base} serves {served}: name the one to use in "
                              "the URL with ?model=NAME")
        self.model = ids[0]
        log.info("chat server %s serves %s", base, self.model)
        return self.model

    # ---- the Navigator port --------------------------------------------------------------

    def reset(self) -> None:
        self.history = []

    def forced_prefix(self, request: NavRequest) -> str:
        """The committed units in training syntax, ended for the model to continue ("" in
        skip mode or when nothing is committed)."""
        if not self.config.continue_prefix or not request.pending:
            return ""
        return self.grammar.render(tuple(request.pending), trailing=True)

    def prompt_text(self, request: NavRequest, history: int) -> str:
        """The template filled in for ``request``, sent with ``history`` earlier frames."""
        pending = self.grammar.render(tuple(request.pending)) if request.pending else ""
        return self.prompt.render(PromptFields(
            instruction=request.instruction, history=history, round=request.round,
            pending=pending, grammar=self.grammar.description))

    def body(self, request: NavRequest, images: list[str], prefix: str) -> dict[str, Any]:
        """The chat-completions request: frames first (the current one last), then the prompt;
        the prefix, if any, as the final assistant message the server continues; greedy unless
        the sampling parameters say otherwise."""
        content: list[dict[str, Any]] = [
            {"type": "image_url", "image_url": {"url": f"data:image/jpeg;base64,{image}"}}
            for image in images]
        content.append({"type": "text", "text": self.prompt_text(request, len(images) - 1)})
        messages: list[dict[str, Any]] = [{"role": "user", "content": content}]
        body: dict[str, Any] = {"model": self.model, "messages": messages, "temperature": 0,
                                "max_tokens": self.config.max_tokens}
        body.update(self.config.sampling)
        if prefix:
            messages.append({"role": "assistant", "content": prefix})
            body["continue_final_message"] = True
            body["add_generation_prompt"] = False
        if self.config.priority:
            due = NEVER_S if request.need_by_s is None else request.need_by_s
            body["priority"] = round((time.time() + due) * 1000)
        return body

    def infer(self, request: NavRequest) -> NavReply:
        return self._infer(request, None)

    def infer_streaming(self, request: NavRequest, on_units: OnUnits) -> NavReply:
        """``infer`` with ``"stream": true``: the units settled so far go to ``on_units`` as
        the server streams the answer (a unit is settled once text follows it). A server that
        answers whole instead is read as ``infer`` reads it."""
        return self._infer(request, on_units)

    def _infer(self, request: NavRequest, on_units: OnUnits | None) -> NavReply:
        return self._shown(self._answer(request, on_units))

    def _answer(self, request: NavRequest, on_units: OnUnits | None) -> NavReply:
        started = time.perf_counter()
        deadline = self._deadline()
        with self._lock:
            if not self.model:
                try:
                    self.connect()
                except (ServerError, ConfigError) as exc:
                    return self._failed(request, str(exc))
        try:
            current = _jpeg_base64(request.observation.frame)
        except (ValueError, TypeError, OSError) as exc:
            return self._failed(request, f"bad frame: {exc}")
        with self._lock:
            images = [*evenly_spaced(self.history, self.config.history), current]
            self.history.append(current)
        prefix = self.forced_prefix(request)
        body = self.body(request, images, prefix)
        streamed: tuple[str, dict[str, float]] | None = None
        try:
            if on_units is None:
                status, raw = self._call("POST", "/chat/completions", body, deadline)
            else:
                # include_usage: the last chunk carries usage (and vLLM's metrics with it).
                body["stream"], body["stream_options"] = True, {"include_usage": True}
                status, raw, streamed = self._call_stream(
                    body, self._settler(request, prefix, on_units), deadline)
        except OSError as exc:
            if kept_sending(exc):
                return self._failed(request, "chat server kept sending without finishing an "
                                    f"answer: {self._unreachable(exc)}", fatal=True)
            return self._failed(request, f"chat server unreachable: {self._unreachable(exc)}")
        except http.client.HTTPException as exc:
            return self._failed(request, f"bad chat answer: {type(exc).__name__}: "
                                         f"{self._scrub(str(exc))}")
        timing = {"request_s": time.perf_counter() - started}
        if status != 200:
            return self._failed(request, self._refused(status, raw, prefix), timing)
        with self._lock:
            self.calls += 1
        text, usage = streamed if streamed is not None else chat_answer(raw)
        if time.monotonic() > deadline:  # the deadline covers decoding the answer too
            return self._failed(request, f"chat server unreachable: "
                                         f"{self._unreachable(TimeoutError())}", timing)
        if text is None:
            return self._failed(request, "bad chat answer: no choices[0].message.content "
                                         "text", timing)
        timing.update(usage)
        return self._parse(request, prefix, text, timing)

    def _refused(self, status: int, raw: bytes, prefix: str) -> str:
        why = self._http_error(status, raw, "/chat/completions")
        if prefix and status in (400, 422) and any(f in self._message(raw)
                                                   for f in PREFIX_FIELDS):
            return (f"the server does not take continue_final_message ({why}), so it cannot "
                    f"continue the committed prefix: {SKIP_HINT}")
        return why

    def _parse(self, request: NavRequest, prefix: str, text: str, timing: dict[str, float]
               ) -> NavReply:
        parsed = self.grammar.parse(prefix + text)
        units: tuple[ActionUnit, ...] | None = parsed.units
        if prefix:
            units = after_prefix(parsed.units, request.pending)
        shown = repr(self._scrub(text)[:80])  # the key out before it is cut short
        if units is None:
            return self._failed(request, f"answer does not continue the forced prefix: "
                                         f"{shown}", timing)
        if not units:
            where = " after the prefix" if prefix else ""
            return self._failed(request, f"no readable action{where}: {shown}", timing)
        return NavReply(request.round, units, True, text, timing)

    def _failed(self, request: NavRequest, why: str, timing: dict[str, float] | None = None,
                fatal: bool = False) -> NavReply:
        return NavReply(request.round, (), False, why, timing or {}, fatal)


def _event_stream(reply: Any, on_text: Callable[[str], None]) -> tuple[str, dict[str, float]]:
    """The text of a chat-completions event stream (``data: {chunk}`` lines, each with
    ``choices[0].delta.content``, until ``data: [DONE]``), told to ``on_text`` as it grows,
    and what its chunks report (``answer_report``: vLLM sends usage and metrics in the last
    one). Raises http.client.HTTPException on a stream over MAX_REPLY_BYTES, one that ends
    before ``[DONE]``, or a chunk that is not JSON with ``choices``."""
    text, size = "", 0
    report: dict[str, float] = {}
    while True:
        line = reply.readline(MAX_REPLY_BYTES + 1 - size)
        if not line:
            raise http.client.HTTPException("the stream ended before data: [DONE]")
        size += len(line)
        if size > MAX_REPLY_BYTES:
            raise http.client.HTTPException(f"answer larger than {MAX_REPLY_BYTES} bytes")
        line = line.strip()
        if not line.startswith(b"data:"):
            continue  # blank lines between events, comments, other fields
        data = line[5:].strip()
        if data == b"[DONE]":
            return text, report
        try:
            chunk = json.loads(data)
            choices = chunk["choices"]
        except (ValueError, KeyError, TypeError, RecursionError):
            raise http.client.HTTPException(f"unreadable stream chunk: {data[:80]!r}") from None
        report.update(answer_report(chunk))
        # A chunk without choices (usage, content filters) or without text carries none.
        delta = choices[0].get("delta") if choices and isinstance(choices[0], dict) else None
        content = delta.get("content") if isinstance(delta, dict) else None
        if isinstance(content, str) and content:
            text += content
            on_text(text)


def _read(reply: Any) -> bytes:
    raw = bytes(reply.read(MAX_REPLY_BYTES + 1))
    if len(raw) > MAX_REPLY_BYTES:
        raise http.client.HTTPException(f"answer larger than {MAX_REPLY_BYTES} bytes")
    return raw


def _jpeg_base64(frame: Any) -> str:
    """The frame's RGB image as base64 JPEG (a JPEG the robot sent is passed on as it is)."""
    from livevln.adapters.transport.codec import jpeg_encode

    if isinstance(frame, dict):
        if isinstance(frame.get("rgb_jpeg"), bytes):
            data = frame["rgb_jpeg"]
        elif frame.get("rgb") is not None:
            data = jpeg_encode(frame["rgb"])
        else:
            raise ValueError("the frame has no RGB image")
    else:
        data = jpeg_encode(frame)
    return base64.b64encode(data).decode("ascii")


def server_message(raw: bytes) -> str:
    """What an error answer says, in one short line: OpenAI's and vLLM's ``{"error":
    {"message"}}``, older vLLM's ``{"message"}``, FastAPI's ``{"detail"}``, or the text."""
    try:
        doc = json.loads(raw)
    except (ValueError, RecursionError):
        return " ".join(raw[:300].decode("utf-8", "replace").split())
    found: Any = doc
    if isinstance(doc, dict):
        error = doc.get("error")
        if isinstance(error, dict) and "message" in error:
            found = error["message"]
        elif error is not None:
            found = error
        elif "message" in doc:
            found = doc["message"]
        elif "detail" in doc:
            found = doc["detail"]
    text = found if isinstance(found, str) else json.dumps(found)
    return " ".join(text.split())[:300]


def model_ids(raw: bytes) -> list[str] | None:
    """The ids of an OpenAI model list ``{"object": "list", "data": [{"id": ...}]}``."""
    try:
        data = json.loads(raw)["data"]
        ids = [str(entry["id"]) for entry in data]
    except (ValueError, KeyError, TypeError, RecursionError):
        return None
    return ids


def chat_answer(raw: bytes) -> tuple[str | None, dict[str, float]]:
    """The text of ``choices[0].message.content`` (None when there is none) and what the
    answer reports (``answer_report``)."""
    try:
        doc = json.loads(raw)
        content = doc["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError, RecursionError):
        return None, {}
    return (content if isinstance(content, str) else None), answer_report(doc)


def answer_report(doc: Any) -> dict[str, float]:
    """The token counts of an answer's (or a stream chunk's) ``usage``, and from vLLM's
    per-request ``metrics`` (``--enable-per-request-metrics``) ``queue_s``, the request's wait
    before the server began it (``queue_time_ms``), and ``itl_s``, its decode's mean time
    between tokens (``mean_itl_ms``). What is missing or not a number is left out."""
    out: dict[str, float] = {}
    if not isinstance(doc, dict):
        return out
    for part, fields in (("usage", USAGE_FIELDS), ("metrics", METRICS_FIELDS)):
        found = doc.get(part)
        if not isinstance(found, dict):
            continue
        for key, (name, scale) in fields.items():
            value = found.get(key)
            if part == "usage" and type(value) is not int:
                continue  # token counts are whole numbers
            number = report_number(value)
            if number is not None:
                out[name] = number * scale
    return out
