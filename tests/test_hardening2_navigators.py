"""Hardening of the navigator adapters and the episode readers against hostile peers and files:
one deadline for a whole navigator call, bounded reads, no secret or escape sequence shown."""

from __future__ import annotations

import contextlib
import gzip
import json
import threading
import time
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("PIL")

from livevln.adapters.navigators.openai_chat import ChatNavigator, chat_config
from livevln.adapters.navigators.proxies import LiveVLNDemoProxy, ProxyConfig, StreamVLNProxy
from livevln.adapters.robots.route import RouteRobot
from livevln.core import Runtime, make_config
from livevln.core.errors import ConfigError, EpisodeError
from livevln.core.events import Outcome
from livevln.drivers.realtime import RealtimeDriver
from livevln.ports.navigator import NavReply, NavRequest, Observation

KEY = "sk-hardening-0123456789"
RGB = [[[10, 20, 30]] * 8] * 8
GAP_S = 0.1  # between two trickled pieces: well under the client's per-read timeouts
DEADLINE_S = 0.5  # the call's deadline in these tests
ANSWER = {"id": "chatcmpl-1", "object": "chat.completion", "created": 0, "model": "m",
          "choices": [{"index": 0, "finish_reason": "stop",
                       "message": {"role": "assistant", "content": "forward 25 cm"}}]}


class Hostile:
    """An HTTP server that answers ``GET /v1/models`` as vLLM does (one model, ``m``) and every
    POST (``/v1/chat/completions``, StreamVLN's ``/eval_vln``, the demo's ``/get_action``) in
    the way ``mode`` says, until the client goes or the test ends:

    - ``trickle``: a valid answer (``answer``), one byte every ``GAP_S``, status line included;
    - ``chunked``: ``Transfer-Encoding: chunked``, a one-byte chunk every ``GAP_S``, never the
      last one;
    - ``keepalive``: an event stream (``text/event-stream``) of SSE comments only;
    - ``silent``: nothing at all (a stalled server);
    - ``huge``: a ``Content-Length`` of ``size`` bytes (the start of an answer, then
      spaces), sent as fast as the client reads;
    - ``text``: a whole chat answer whose content is ``answer`` (a string);
    - ``raw``: ``answer`` (bytes) as the whole body.
    """

    def __init__(self, mode: str, answer: Any = None, size: int = 0) -> None:
        self.mode, self.answer, self.size = mode, answer, size
        self.stop = threading.Event()
        self.first_byte: float | None = None  # when the first POST answer byte went out
        self.sent = 0  # body bytes of the POST answers sent
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:
                body = json.dumps({"object": "list", "data": [{"id": "m"}]}).encode()
                self._whole(body)

            def do_POST(self) -> None:
                self.rfile.read(int(self.headers.get("Content-Length", "0")))
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                    server.attack(self)  # until the client gives up: what the tests want

            def _whole(self, body: bytes, ctype: str = "application/json") -> None:
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.handler = Handler
        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.http.daemon_threads = True
        self.port = self.http.server_address[1]
        threading.Thread(target=self.http.serve_forever, args=(0.05,), daemon=True).start()

    def url(self, scheme: str = "http") -> str:
        return f"{scheme}://127.0.0.1:{self.port}"

    def _write(self, handler: BaseHTTPRequestHandler, data: bytes) -> None:
        if self.first_byte is None:
            self.first_byte = time.monotonic()
        handler.wfile.write(data)
        handler.wfile.flush()

    def attack(self, handler: BaseHTTPRequestHandler) -> None:
        if self.mode == "silent":
            self.stop.wait()
            return
        if self.mode == "trickle":
            body = json.dumps(self.answer).encode()
            whole = (f"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                     f"Content-Length: {len(body)}\r\n\r\n").encode() + body
            for i in range(len(whole)):
                if self.stop.wait(GAP_S if i else 0):
                    return
                self._write(handler, whole[i:i + 1])
            return
        if self.mode == "text":
            doc = json.loads(json.dumps(ANSWER))
            doc["choices"][0]["message"]["content"] = self.answer
            self._write(handler, b"")
            handler._whole(json.dumps(doc).encode())  # type: ignore[attr-defined]
            return
        if self.mode == "raw":
            self._write(handler, b"")
            handler._whole(self.answer)  # type: ignore[attr-defined]
            return
        if self.mode == "huge":
            handler.send_response(200)
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Content-Length", str(self.size))
            handler.end_headers()
            block = b" " * (1 << 16)
            while self.sent < self.size and not self.stop.is_set():
                piece = (b'{"action": [' if not self.sent else block)[: self.size - self.sent]
                self._write(handler, piece)
                self.sent += len(piece)
            return
        handler.send_response(200)
        if self.mode == "chunked":
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Transfer-Encoding", "chunked")
            piece = b"1\r\n \r\n"
        else:  # keepalive
            handler.send_header("Content-Type", "text/event-stream")
            piece = b": keep-alive\n\n"
        handler.end_headers()
        while not self.stop.wait(GAP_S):
            self._write(handler, piece)

    def close(self) -> None:
        self.stop.set()
        self.http.shutdown()
        self.http.server_close()


@pytest.fixture()
def hostile() -> Iterator[Callable[..., Hostile]]:
    servers: list[Hostile] = []

    def start(mode: str, answer: Any = None, size: int = 0) -> Hostile:
        servers.append(Hostile(mode, answer, size))
        return servers[-1]

    yield start
    for server in servers:
        server.close()


def request(round_: int = 0) -> NavRequest:
    return NavRequest(round_, Observation(round_, 0.0, {"rgb": RGB}),
                      instruction="go to the kitchen")


def bounded(call: Callable[[], NavReply], within_s: float) -> tuple[NavReply, float]:
    """``call()`` on a thread: its reply and how long it took; fails if it is still running
    after ``within_s`` (the old clients never returned against these servers)."""
    out: list[NavReply | BaseException] = []

    def run() -> None:
        try:
            out.append(call())
        except BaseException as exc:  # the port must not raise: reported below
            out.append(exc)

    started = time.monotonic()
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(within_s)
    assert not thread.is_alive(), f"the call was still running after {within_s} s"
    reply = out[0]
    assert isinstance(reply, NavReply), f"the call raised {reply!r:.200}"
    return reply, time.monotonic() - started


def chat(server: Hostile, timeout_s: float = DEADLINE_S) -> ChatNavigator:
    return ChatNavigator(chat_config(f"navida+openai://127.0.0.1:{server.port}/v1?model=m",
                                     KEY, timeout_s))


# ---- 2. one deadline for the whole call -------------------------------------------------

@pytest.mark.parametrize("mode", ["trickle", "chunked", "keepalive"])
def test_a_chat_call_ends_at_its_deadline_however_the_server_keeps_sending(
        hostile: Callable[..., Hostile], mode: str) -> None:
    """A server answering a byte at a time, an endless chunked body, or an event stream of
    keep-alives only: each read comes well within the per-read timeout, so only a deadline
    on the whole call ends the round."""
    server = hostile(mode, ANSWER)
    nav = chat(server)
    call = (lambda: nav.infer_streaming(request(), lambda units: None)) if mode == "keepalive" \
        else (lambda: nav.infer(request()))
    reply, took = bounded(call, within_s=10 * DEADLINE_S)
    assert server.first_byte is not None  # the server was sending
    assert not reply.readable and f"no whole answer within {DEADLINE_S:g} s" in reply.text
    assert took >= DEADLINE_S  # the deadline, not something sooner, ended it
    assert reply.fatal and "kept sending" in reply.text  # asking again would fare no better


@pytest.mark.parametrize("adapter", ["chat", "streamvln", "livevln-demo"])
def test_a_server_that_sends_nothing_by_the_deadline_is_a_miss_not_fatal(
        hostile: Callable[..., Hostile], adapter: str) -> None:
    """A stall (a model busy, a network blip) may pass: its round is asked again."""
    server = hostile("silent")
    nav = {"chat": lambda: chat(server),
           "streamvln": lambda: StreamVLNProxy(ProxyConfig(server.url(), DEADLINE_S)),
           "livevln-demo": lambda: LiveVLNDemoProxy(ProxyConfig(server.url(), DEADLINE_S))
           }[adapter]()
    reply, took = bounded(lambda: nav.infer(request()), within_s=10 * DEADLINE_S)
    assert not reply.readable and f"no whole answer within {DEADLINE_S:g} s" in reply.text
    assert took >= DEADLINE_S and not reply.fatal and "kept sending" not in reply.text


@pytest.mark.parametrize("mode", ["trickle", "chunked"])
@pytest.mark.parametrize("proxy", ["streamvln", "livevln-demo"])
def test_a_proxy_call_ends_at_its_deadline(hostile: Callable[..., Hostile], mode: str,
                                           proxy: str) -> None:
    server = hostile(mode, {"action": [1, 1, 2, 0]})
    config = ProxyConfig(server.url(), DEADLINE_S)
    nav = StreamVLNProxy(config) if proxy == "streamvln" else LiveVLNDemoProxy(config)
    reply, took = bounded(lambda: nav.infer(request()), within_s=10 * DEADLINE_S)
    assert not reply.readable and f"no whole answer within {DEADLINE_S:g} s" in reply.text
    assert took >= DEADLINE_S and reply.fatal


class CameraRobot(RouteRobot):
    def sense(self, in_progress: Any = None) -> dict[str, Any]:
        return {"rgb": RGB, "position": super().sense(in_progress)}


def _episode(nav: Any) -> tuple[Any, float]:
    runtime = Runtime(make_config("livevln", "navida", time_limit_s=15.0))
    driver = RealtimeDriver(runtime, nav, CameraRobot(), join_timeout_s=1.0)
    started = time.monotonic()
    record = driver.run()
    return record, time.monotonic() - started


@pytest.mark.parametrize("adapter", ["chat", "streamvln"])
def test_an_episode_whose_navigator_stops_answering_ends_in_error_after_one_deadline(
        hostile: Callable[..., Hostile], adapter: str) -> None:
    server = hostile("trickle", ANSWER if adapter == "chat" else {"action": [1, 1, 1, 1]})
    nav = chat(server, 0.3) if adapter == "chat" else StreamVLNProxy(
        ProxyConfig(server.url(), 0.3))
    record, took = _episode(nav)
    assert record.outcome is Outcome.ERROR, (record.outcome, record.reason)
    assert record.reason.startswith("the navigator stopped answering: ")
    assert "no whole answer" in record.reason and "kept sending" in record.reason
    assert len(record.rounds) == 1 and record.units == []  # asked once; the robot never moved
    assert took < 0.3 + 5.0  # one deadline, then the episode's end (a loaded machine's)


def test_an_episode_whose_navigator_stalls_asks_again_before_it_ends(
        hostile: Callable[..., Hostile]) -> None:
    record, _ = _episode(chat(hostile("silent"), 0.3))
    assert record.outcome is Outcome.ERROR, (record.outcome, record.reason)
    assert record.reason.startswith("3 rounds in a row failed: ")
    assert "chat server unreachable: no whole answer" in record.reason
    assert len(record.rounds) == 3 and record.units == []


def test_a_fatal_reply_reaches_the_robot_through_the_server(
        hostile: Callable[..., Hostile]) -> None:
    """``serve`` over a chat navigator whose server trickles: the client's reply is fatal too
    (protocol 2's ``reply.fatal``), so the robot's episode ends after one round as well."""
    from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
    from livevln.adapters.transport.protocol import Reset
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
    from livevln.core.variants import PRESETS

    server = hostile("trickle", ANSWER)
    config = ServerConfig("chat", PRESETS["navida"], lambda reset: chat(server, 0.3), port=0,
                          inputs=("rgb",))
    with ServerThread(NavigatorServer(config)) as running:
        remote = RemoteNavigator(RemoteConfig(running.url, request_timeout_s=5.0))
        try:
            remote.connect()
            remote.start_episode(Reset(instruction="go to the kitchen"))
            reply, took = bounded(lambda: remote.infer(request()), within_s=5.0)
        finally:
            remote.close()
    assert not reply.readable and reply.fatal and "kept sending" in reply.text
    assert took < 5.0  # the server's deadline (0.3 s) ended it, not the client's


# ---- 5. bounded reads ---------------------------------------------------------------------

@pytest.mark.parametrize("proxy", ["streamvln", "livevln-demo"])
def test_a_huge_proxy_answer_is_refused_at_the_limit_without_reading_it(
        hostile: Callable[..., Hostile], proxy: str) -> None:
    size = 64 << 20
    server = hostile("huge", size=size)
    config = ProxyConfig(server.url(), 20.0)
    nav = StreamVLNProxy(config) if proxy == "streamvln" else LiveVLNDemoProxy(config)
    reply, _ = bounded(lambda: nav.infer(request()), within_s=20.0)
    assert not reply.readable
    assert "larger than 1 MiB" in reply.text and "MAX_REPLY_BYTES" in reply.text
    deadline = time.monotonic() + 5.0
    while server.sent < size and not server.stop.is_set() and time.monotonic() < deadline:
        time.sleep(0.05)  # the server writes on until the closed socket stops it
    assert server.sent < size  # the client hung up instead of reading it all


@pytest.mark.parametrize("adapter", ["chat", "streamvln", "livevln-demo"])
def test_an_answer_nested_too_deep_is_a_miss_not_a_crash(hostile: Callable[..., Hostile],
                                                         adapter: str) -> None:
    server = hostile("raw", b"[" * 200_000)  # json.loads recurses once per bracket
    navs = {"chat": lambda: chat(server, 5.0),
            "streamvln": lambda: StreamVLNProxy(ProxyConfig(server.url(), 5.0)),
            "livevln-demo": lambda: LiveVLNDemoProxy(ProxyConfig(server.url(), 5.0))}
    nav = navs[adapter]()
    reply, _ = bounded(lambda: nav.infer(request()), within_s=20.0)
    assert not reply.readable and reply.units == ()


def _bomb(path: Path, size: int) -> Path:
    """A gzip file that decompresses to ``size`` bytes of spaces (a few KiB on disk)."""
    block = b" " * (1 << 20)
    with gzip.open(path, "wb", compresslevel=9) as out:
        for start in range(0, size, len(block)):
            out.write(block[: size - start])
    return path


LIMIT = 64 << 20  # livevln.files.bounded.DEFAULT_MAX_FILE_BYTES


def test_an_episode_or_instruction_gzip_bomb_is_refused_at_the_limit(tmp_path: Path) -> None:
    from livevln.deploy.field import load_instructions
    from livevln.world.episodes import load_episodes

    bomb = _bomb(tmp_path / "bomb.json.gz", LIMIT + 1)
    assert bomb.stat().st_size < 1 << 20
    with pytest.raises(EpisodeError, match="more than 64 MiB") as episodes:
        load_episodes(bomb)
    with pytest.raises(ConfigError, match="more than 64 MiB") as instructions:
        load_instructions(bomb)
    for caught in (episodes, instructions):
        assert "LIVEVLN_MAX_FILE_BYTES" in str(caught.value)  # how to raise it
    from livevln.files.bounded import DEFAULT_MAX_FILE_BYTES

    assert DEFAULT_MAX_FILE_BYTES == LIMIT


def test_the_file_limit_is_raised_by_its_variable(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from livevln.deploy.field import load_instructions
    from livevln.world.episodes import load_episodes

    monkeypatch.setenv("LIVEVLN_MAX_FILE_BYTES", str(1 << 20))
    lines = tmp_path / "instructions.txt"
    lines.write_bytes(b"go to the kitchen\n" * ((1 << 20) // 18 + 1))
    with pytest.raises(ConfigError, match="more than 1 MiB"):
        load_instructions(lines)
    bomb = _bomb(tmp_path / "bomb.json.gz", 2 << 20)
    with pytest.raises(EpisodeError, match="more than 1 MiB"):
        load_episodes(bomb)
    monkeypatch.setenv("LIVEVLN_MAX_FILE_BYTES", str(4 << 20))
    assert len(load_instructions(lines)) == (1 << 20) // 18 + 1
    with pytest.raises(EpisodeError, match="not a VLN-CE episode file") as parsed:
        load_episodes(bomb)  # spaces are no JSON: the next check, once the size passes
    assert "LIVEVLN_MAX_FILE_BYTES" not in str(parsed.value)
    monkeypatch.setenv("LIVEVLN_MAX_FILE_BYTES", "lots")
    with pytest.raises(ConfigError, match="LIVEVLN_MAX_FILE_BYTES must be a whole number"):
        load_instructions(lines)


# ---- 6. no secret, no escape sequence -----------------------------------------------------

ESCAPES = "\x1b]0;owned\x07\x1b[2J\x1b[31m"


@pytest.mark.parametrize("stream", [False, True])
def test_an_answer_echoing_the_key_or_escapes_shows_neither(
        hostile: Callable[..., Hostile], stream: bool) -> None:
    server = hostile("text", f"{ESCAPES}your key is {KEY}, and {json.dumps(KEY)[1:-1]}")
    nav = chat(server, 5.0)
    reply = (nav.infer_streaming(request(), lambda units: None) if stream
             else nav.infer(request()))
    assert not reply.readable and "no readable action" in reply.text
    assert KEY not in reply.text and "***" in reply.text
    assert "\x1b" not in reply.text and "\x07" not in reply.text and "\\x1b" in reply.text
    assert all(KEY not in why and "\x1b" not in why for why in nav.failures)


def test_livevln_run_and_report_show_no_echoed_key_and_no_raw_escapes(
        hostile: Callable[..., Hostile], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("mujoco")
    from livevln.cli.main import main

    server = hostile("text", f"{ESCAPES}I will not move; my key is {KEY}")
    token = tmp_path / "key"
    token.write_text(KEY + "\n")
    token.chmod(0o600)
    out = tmp_path / "run"
    code = main(["run", "--server", f"navida+openai://127.0.0.1:{server.port}/v1",
                 "--token-file", str(token), "--robot", "sim", "--runtimes", "livevln",
                 "--episodes", "1", "--time-scale", "0.05", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "rounds in a row failed" in err  # the server never gave an action
    assert KEY not in err and "\x1b" not in err
    files = [p for p in out.rglob("*") if p.is_file()]
    assert any(p.suffix == ".jsonl" for p in files) and (out / "navida-g1.json").is_file()
    for path in files:
        data = path.read_bytes()
        assert KEY.encode() not in data and b"\x1b" not in data, path
    # A run folder from elsewhere: its manifest's notes are printed, never their escapes.
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["notes"] = [f"{ESCAPES}look"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert main(["report", str(out)]) == 0
    err = capsys.readouterr().err
    assert "look" in err and "\x1b" not in err and "\x07" not in err and "\\x1b" in err


def test_the_live_status_lines_escape_what_came_from_outside() -> None:
    import io

    from livevln.cli.live import LiveStatus

    stream = io.StringIO()
    LiveStatus(stream, live=False).connection("lost", f"closed: {ESCAPES}gone\rforged line")
    shown = stream.getvalue()
    assert "server lost" in shown and "gone" in shown and shown.endswith("\n")
    assert "\x1b" not in shown and "\x07" not in shown and "\r" not in shown
    assert "\\x1b]0;owned\\x07" in shown and "\\x0dforged" in shown


def test_a_reason_from_the_server_is_printed_as_text_not_as_markup(
        hostile: Callable[..., Hostile], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """rich would turn a server's [link=...] into a clickable link and [bold] into style."""
    pytest.importorskip("mujoco")
    from livevln.cli.main import main

    markup = "[bold red]BIG[/bold red] [link=https://evil.example]click[/link]"
    server = hostile("text", markup)
    code = main(["run", "--server", f"navida+openai://127.0.0.1:{server.port}/v1",
                 "--robot", "sim", "--runtimes", "livevln", "--episodes", "1",
                 "--time-scale", "0.05", "--quiet", "--out", str(tmp_path / "run")])
    out = capsys.readouterr().out
    assert code == 1
    ended = [line for line in out.splitlines() if "ended in error" in line]
    assert len(ended) == 1 and markup in ended[0], out[-2000:]
