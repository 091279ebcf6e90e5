"""The OpenAI-compatible chat navigator, against a small server that implements vLLM's
chat-completions contract and checks every request against it."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import re
import stat
import threading
import time
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("PIL")

from PIL import Image

from livevln.adapters.navigators.openai_chat import (
    ChatNavigator,
    chat_answer,
    chat_config,
    open_chat_navigator,
    server_message,
)
from livevln.adapters.navigators.remote import ServerError
from livevln.adapters.robots.route import RouteRobot
from livevln.adapters.robots.timed import TimedRobot
from livevln.adapters.timemodel import load_profile
from livevln.core import ReplyReceived, Runtime, make_config
from livevln.core.errors import ConfigError
from livevln.core.units import STOP, ActionUnit, Kind
from livevln.drivers.realtime import RealtimeDriver
from livevln.drivers.replies import reply_event
from livevln.ports.navigator import NavRequest, Observation, supports_prefix

KEY = "sk-test-0123456789abcdef"
FRAME = {"rgb": [[[10, 20, 30]] * 8] * 8}
INSTRUCTION = "walk past the sofa and stop at the kitchen door"
# What the OpenAI API itself takes; a strict server refuses anything else, as OpenAI does.
OPENAI_FIELDS = {"model", "messages", "temperature", "max_tokens", "max_completion_tokens",
                 "n", "stop", "stream", "stream_options", "top_p", "seed", "user"}


USAGE = {"prompt_tokens": 40, "completion_tokens": 5, "total_tokens": 45}


def request(round_: int = 1, pending: tuple[ActionUnit, ...] = ()) -> NavRequest:
    return NavRequest(round_, Observation(round_, 0.0, FRAME), pending,
                      instruction=INSTRUCTION)


def error(status: int, message: str) -> tuple[int, dict[str, Any]]:
    return status, {"error": {"message": message, "type": "BadRequestError", "param": None,
                              "code": status}}


class ChatServer:
    """``GET /v1/models`` and ``POST /v1/chat/completions`` as vLLM answers them. ``answer``
    maps (the forced prefix or None, the number of images) to the model's text; with a
    prefix it is the continuation alone, as vLLM returns it. ``strict`` refuses fields the
    OpenAI API does not know, with OpenAI's 400."""

    def __init__(self, answer: Callable[[str | None, int], str], models: tuple[str, ...] =
                 ("navida-7b",), key: str = "", strict: bool = False, status: int = 200,
                 delay_s: float = 0.0, instruction: str = INSTRUCTION,
                 chunk_delay_s: float = 0.0, cut_stream: bool = False,
                 queue_time_ms: float | None = None) -> None:
        self.answer, self.models, self.key, self.strict = answer, models, key, strict
        self.status, self.delay_s, self.instruction = status, delay_s, instruction
        self.chunk_delay_s = chunk_delay_s  # between the chunks of a streamed answer
        self.cut_stream = cut_stream  # the connection drops before the stream's end
        # vLLM's --enable-per-request-metrics: every answer's metrics carry this queue time.
        self.queue_time_ms = queue_time_ms
        self.seen: list[dict[str, Any]] = []  # per valid chat request: model, prefix, images
        self.violations: list[str] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_GET(self) -> None:
                self._send(*server.models_answer(self))

            def do_POST(self) -> None:
                self._send(*server.chat_answer(self))

            def _send(self, status: int, doc: dict[str, Any]) -> None:
                if "stream" in doc:
                    self._stream(doc["stream"], doc["usage_chunk"])
                    return
                data = json.dumps(doc).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _stream(self, text: str, usage_chunk: bool) -> None:
                """vLLM's event stream: a role chunk, a chunk per few characters, one with
                the finish reason, the usage chunk when asked for (stream_options), then
                [DONE]; the connection closes at its end."""
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream; charset=utf-8")
                self.end_headers()
                deltas = [{"role": "assistant", "content": ""}]
                deltas += [{"content": text[i:i + 4]} for i in range(0, len(text), 4)]
                for delta in deltas:
                    self._event({"index": 0, "delta": delta, "finish_reason": None})
                    time.sleep(server.chunk_delay_s)
                if server.cut_stream:
                    return
                self._event({"index": 0, "delta": {}, "finish_reason": "stop"})
                if usage_chunk:  # no choices; vLLM's metrics come with it
                    self._event(None, {"usage": USAGE, **server.metrics()})
                self.wfile.write(b"data: [DONE]\n\n")

            def _event(self, choice: dict[str, Any] | None,
                       extra: dict[str, Any] | None = None) -> None:
                chunk = {"id": "chatcmpl-1", "object": "chat.completion.chunk", "created": 0,
                         "model": server.models[0], "choices": [choice] if choice else [],
                         **(extra or {})}
                self.wfile.write(b"data: " + json.dumps(chunk).encode() + b"\n\n")
                self.wfile.flush()

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.http.server_address[1]
        threading.Thread(target=self.http.serve_forever, args=(0.05,), daemon=True).start()

    def url(self, query: str = "", scheme: str = "navida+openai") -> str:
        return f"{scheme}://127.0.0.1:{self.port}/v1" + (f"?{query}" if query else "")

    def close(self) -> None:
        self.http.shutdown()
        self.http.server_close()

    def _authorized(self, handler: BaseHTTPRequestHandler) -> bool:
        return not self.key or handler.headers.get("Authorization") == f"Bearer {self.key}"

    def models_answer(self, handler: BaseHTTPRequestHandler) -> tuple[int, dict[str, Any]]:
        if not self._authorized(handler):
            return 401, {"error": "Unauthorized"}  # vLLM's --api-key answer
        if handler.path != "/v1/models":
            return error(404, f"no route {handler.path}")
        return 200, {"object": "list", "data": [{"id": m, "object": "model", "created": 0,
                                                 "owned_by": "vllm"} for m in self.models]}

    def chat_answer(self, handler: BaseHTTPRequestHandler) -> tuple[int, dict[str, Any]]:
        raw = handler.rfile.read(int(handler.headers["Content-Length"]))
        if not self._authorized(handler):
            return 401, {"error": "Unauthorized"}
        if handler.path != "/v1/chat/completions":
            return error(404, f"no route {handler.path}")
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.status != 200:  # a server fault that echoes the request's header back
            return error(self.status, f"engine died ({handler.headers.get('Authorization')})")
        try:
            body = json.loads(raw)
            if handler.headers.get("Content-Type") != "application/json":
                raise ValueError("Content-Type must be application/json")
            if self.strict and set(body) - OPENAI_FIELDS:
                field = sorted(set(body) - OPENAI_FIELDS)[0]
                return 400, {"error": {"message": f"Unrecognized request argument supplied: "
                                                  f"{field}", "type": "invalid_request_error",
                                       "param": None, "code": None}}
            if body.get("continue_final_message") and body.get("add_generation_prompt", True):
                return error(400, "Cannot set both `continue_final_message` and "
                                  "`add_generation_prompt` to True.")
            if body.get("model") not in self.models:
                return error(404, f"The model `{body.get('model')}` does not exist.")
            seen = self._check(body)
        except (ValueError, KeyError, TypeError, AssertionError, OSError) as exc:
            self.violations.append(f"{type(exc).__name__}: {exc}")
            return error(400, f"bad request: {exc}")
        self.seen.append(seen)
        text = self.answer(seen["prefix"], seen["images"])
        if body.get("stream") is True:
            options = body.get("stream_options") or {}
            return 200, {"stream": text, "usage_chunk": options.get("include_usage") is True}
        return 200, {"id": "chatcmpl-1", "object": "chat.completion", "created": 0,
                     "model": body["model"],
                     "choices": [{"index": 0, "finish_reason": "stop",
                                  "message": {"role": "assistant", "content": text}}],
                     "usage": USAGE, **self.metrics()}

    def metrics(self) -> dict[str, Any]:
        """vLLM's per-request metrics object, when the server was started to send it."""
        if self.queue_time_ms is None:
            return {}
        return {"metrics": {"time_to_first_token_ms": 80.0, "generation_time_ms": 40.0,
                            "queue_time_ms": self.queue_time_ms, "mean_itl_ms": 9.0,
                            "tokens_per_second": 100.0}}

    def _check(self, body: dict[str, Any]) -> dict[str, Any]:
        """The request as the contract wants it: one user message of image_url parts (base64
        JPEG data URLs that decode to images) and one text part, then at most one assistant
        message that is continued, with a temperature vLLM takes and a bounded max_tokens."""
        assert 0 <= body["temperature"] <= 2 and 1 <= body["max_tokens"] <= 1024
        messages = body["messages"]
        assert 1 <= len(messages) <= 2 and messages[0]["role"] == "user"
        images, texts = 0, []
        for part in messages[0]["content"]:
            if part["type"] == "image_url":
                head, _, data = part["image_url"]["url"].partition(",")
                assert head == "data:image/jpeg;base64", head
                with Image.open(io.BytesIO(base64.b64decode(data, validate=True))) as image:
                    image.load()
                    assert image.format == "JPEG" and min(image.size) >= 1
                images += 1
            else:
                assert part["type"] == "text"
                texts.append(part["text"])
        assert images >= 1 and len(texts) == 1 and self.instruction in texts[0]
        assert messages[0]["content"][-1]["type"] == "text"  # frames first
        prefix = None
        if len(messages) == 2:
            assert messages[1]["role"] == "assistant" and isinstance(messages[1]["content"], str)
            assert body["continue_final_message"] is True
            assert body["add_generation_prompt"] is False
            prefix = messages[1]["content"]
        else:
            assert not body.get("continue_final_message")
        priority = body.get("priority", 0)  # vLLM's: an integer, lower first
        assert type(priority) is int
        return {"model": body["model"], "prefix": prefix, "images": images,
                "stream": body.get("stream") is True, "priority": priority, "text": texts[0],
                "body": {k: v for k, v in body.items() if k != "messages"}}


Serve = Callable[..., ChatServer]


@pytest.fixture()
def serve() -> Iterator[Serve]:
    servers: list[ChatServer] = []

    def start(answer: Callable[[str | None, int], str] = lambda p, n: "forward 25 cm",
              **options: Any) -> ChatServer:
        servers.append(ChatServer(answer, **options))
        return servers[-1]

    yield start
    for server in servers:
        server.close()
        assert not server.violations, server.violations


def continuing(prefix: str | None, images: int) -> str:
    """A model that answers "turn left 30 degree" and, after a prefix, one turn right."""
    return "turn left 30 degree" if prefix is None else " turn right 15 degree, stop"


def turning(prefix: str | None, images: int) -> str:
    """The same without the STOP, so that an episode runs to its step limit."""
    return "turn left 30 degree" if prefix is None else " turn right 15 degree"


def test_the_prefix_is_a_final_assistant_message_and_the_continuation_follows_it(
        serve: Serve) -> None:
    server = serve(continuing)
    nav = open_chat_navigator(server.url(), KEY)
    assert supports_prefix(nav) and nav.model == "navida-7b"  # the one model listed
    first = nav.infer(request(1))
    assert first.readable and first.units == (ActionUnit(Kind.TURN_LEFT, 2),)
    second = nav.infer(request(2, pending=(ActionUnit(Kind.FORWARD, 2),)))
    assert second.readable and second.units == (ActionUnit(Kind.TURN_RIGHT, 1), STOP)
    assert second.text == " turn right 15 degree, stop" and second.timing["new_tokens"] == 5
    assert [s["prefix"] for s in server.seen] == [None, "forward 50 cm,"]
    assert [s["images"] for s in server.seen] == [1, 2]  # the history grows
    nav.reset()
    nav.infer(request(3))
    assert server.seen[-1]["images"] == 1


def test_a_streamed_answer_settles_each_unit_once_text_follows_it(serve: Serve) -> None:
    three = "forward 50 cm, turn left 30 degree, forward 25 cm"
    server = serve(lambda prefix, n: " turn right 15 degree, stop" if prefix else three)
    nav = open_chat_navigator(server.url())
    told: list[tuple[ActionUnit, ...]] = []
    reply = nav.infer_streaming(request(1), told.append)
    fwd2, left2 = ActionUnit(Kind.FORWARD, 2), ActionUnit(Kind.TURN_LEFT, 2)
    assert told == [(fwd2,), (fwd2, left2)]  # the last unit comes with the reply
    assert reply.readable and reply.units == (fwd2, left2, ActionUnit(Kind.FORWARD))
    assert reply == dataclasses.replace(nav.infer(request(1)), timing=reply.timing)
    told.clear()
    after = nav.infer_streaming(request(2, pending=(ActionUnit(Kind.FORWARD, 2),)), told.append)
    assert told == [(ActionUnit(Kind.TURN_RIGHT, 1),)]  # the prefix is not streamed back
    assert after.units == (ActionUnit(Kind.TURN_RIGHT, 1), STOP)
    assert [s["stream"] for s in server.seen] == [True, False, True]


def test_a_streamed_answer_is_bounded_and_a_broken_stream_is_a_miss(serve: Serve) -> None:
    server = serve(lambda prefix, n: "forward 25 cm, " * 100_000)  # 1.5 MB of text
    reply = open_chat_navigator(server.url()).infer_streaming(request(1), lambda units: None)
    assert not reply.readable and "larger than" in reply.text
    cut = serve(lambda prefix, n: "forward 25 cm, turn left 15 degree", cut_stream=True)
    told: list[tuple[ActionUnit, ...]] = []
    reply = open_chat_navigator(cut.url()).infer_streaming(request(1), told.append)
    assert not reply.readable and "ended before data: [DONE]" in reply.text
    assert told == [(ActionUnit(Kind.FORWARD),)]  # what was settled stays settled


def test_vllms_per_request_queue_time_is_the_replys_queue_s_whole_or_streamed(
        serve: Serve) -> None:
    """vLLM started with --enable-per-request-metrics puts metrics (queue_time_ms, mean_itl_ms)
    in the answer, or in the usage chunk of a stream that asked for it: the reply reports them
    as queue_s and itl_s, the load the load-aware runtime goes by. A server without the flag
    reports neither."""
    server = serve(continuing, queue_time_ms=250.0)
    nav = open_chat_navigator(server.url())
    whole = nav.infer(request(1))
    streamed = nav.infer_streaming(request(2), lambda units: None)
    assert whole.timing["queue_s"] == streamed.timing["queue_s"] == pytest.approx(0.25)
    assert streamed.timing["new_tokens"] == 5  # the usage chunk was read
    assert whole.timing["itl_s"] == streamed.timing["itl_s"] == pytest.approx(0.009)
    event = reply_event(whole)
    assert isinstance(event, ReplyReceived) and event.queue_s == pytest.approx(0.25)
    assert event.itl_s == pytest.approx(0.009)
    plain = serve(continuing)
    assert "queue_s" not in open_chat_navigator(plain.url()).infer(request(1)).timing
    for bad in (None, -1.0, "12", True, float("nan"), 10**400):
        doc = {"choices": [{"message": {"content": "stop"}}], "metrics": {"queue_time_ms": bad},
               "usage": {"completion_tokens": bad}}
        assert chat_answer(json.dumps(doc).encode()) == ("stop", {})


def test_with_priority_deadline_each_request_says_when_its_reply_is_needed(
        serve: Serve) -> None:
    """vLLM's priority (with --scheduling-policy priority) orders by the lowest value: the
    adapter sends when the robot needs the reply, in epoch milliseconds, so that requests of
    different robots compare; a refresh, needed never, goes after all of them. Without the
    option no priority is sent (vLLM refuses one under its default fcfs policy)."""
    server = serve(continuing)
    nav = open_chat_navigator(server.url("priority=deadline"))
    for need_by_s in (0.0, 1.5, None):
        before = time.time()
        nav.infer(dataclasses.replace(request(1), need_by_s=need_by_s))
        due = before + (3600.0 if need_by_s is None else need_by_s)
        assert server.seen[-1]["priority"] == pytest.approx(due * 1000, abs=250)
    open_chat_navigator(server.url()).infer(dataclasses.replace(request(1), need_by_s=0.0))
    assert server.seen[-1]["priority"] == 0
    with pytest.raises(ConfigError, match="priority must be deadline"):
        chat_config(server.url("priority=high"))


def test_an_answer_that_restarts_instead_of_continuing_is_unreadable(serve: Serve) -> None:
    server = serve(lambda prefix, n: "" if prefix else "forward 25 cm")
    nav = open_chat_navigator(server.url())
    reply = nav.infer(request(1, pending=(ActionUnit(Kind.FORWARD),)))
    assert not reply.readable and "no readable action after the prefix" in reply.text


def test_skip_mode_sends_no_prefix(serve: Serve) -> None:
    server = serve(continuing, strict=True)  # an OpenAI-like server: it has no continuation
    nav = open_chat_navigator(server.url("prefix=skip"))
    assert not supports_prefix(nav)
    reply = nav.infer(request(1, pending=(ActionUnit(Kind.FORWARD),)))
    assert reply.readable and reply.units == (ActionUnit(Kind.TURN_LEFT, 2),)
    assert server.seen[0]["prefix"] is None


def test_a_server_without_continue_final_message_names_the_switch(serve: Serve) -> None:
    server = serve(continuing, strict=True)
    nav = open_chat_navigator(server.url())
    assert nav.infer(request(1)).readable  # nothing committed yet: nothing to continue
    reply = nav.infer(request(2, pending=(ActionUnit(Kind.FORWARD),)))
    assert not reply.readable
    assert "does not take continue_final_message" in reply.text
    assert "Unrecognized request argument supplied" in reply.text
    assert "?prefix=skip" in reply.text


@pytest.mark.parametrize("text", ["I cannot see a sofa here.", "forward fast", "", "{}"])
def test_garbage_text_is_an_unreadable_reply(serve: Serve, text: str) -> None:
    nav = open_chat_navigator(serve(lambda p, n: text).url())
    reply = nav.infer(request(1))
    assert not reply.readable and reply.units == ()
    assert "no readable action" in reply.text and repr(text[:80]) in reply.text


@pytest.mark.parametrize(("status", "words"), [
    (500, "chat server HTTP 500: engine died"),
    (503, "chat server HTTP 503"),
    (400, "chat server HTTP 400"),
])
def test_http_errors_are_clear_misses_without_the_key(serve: Serve, status: int, words: str
                                                      ) -> None:
    server = serve(status=status, key=KEY)
    nav = open_chat_navigator(server.url(), KEY)
    reply = nav.infer(request(1))
    assert not reply.readable and words in reply.text
    assert KEY not in reply.text and "Bearer ***" in reply.text  # the echoed header, scrubbed


def test_a_slow_server_is_a_timeout_miss(serve: Serve) -> None:
    server = serve(delay_s=1.0)
    nav = open_chat_navigator(server.url(), timeout_s=0.2)
    reply = nav.infer(request(1))
    assert not reply.readable and reply.text == (
        "chat server unreachable: no whole answer within 0.2 s (the deadline of one call: "
        "connect, send, every byte)")


def test_a_refused_connection_is_a_clear_error_then_a_miss(serve: Serve) -> None:
    server = serve()
    url = server.url("model=navida-7b")
    server.close()
    refused = r"cannot reach http://127\.0\.0\.1:\d+/v1: connection refused"
    with pytest.raises(ServerError, match=refused):
        open_chat_navigator(url)
    nav = ChatNavigator(chat_config(url))  # started while the server was up
    reply = nav.infer(request(1))
    assert not reply.readable and "unreachable: connection refused" in reply.text


def test_the_key_is_sent_as_bearer_and_a_wrong_one_is_refused(serve: Serve) -> None:
    server = serve(key=KEY)
    assert open_chat_navigator(server.url(), KEY).infer(request(1)).readable
    with pytest.raises(ServerError, match=re.escape("refused the API key (HTTP 401: "
                                                    "Unauthorized): pass it with --token-file"
                                                    )) as caught:
        open_chat_navigator(server.url(), "sk-wrong")
    assert "sk-wrong" not in str(caught.value)
    config = chat_config(server.url(), KEY)
    assert KEY not in repr(config) and KEY not in repr(ChatNavigator(config))


def test_the_model_comes_from_the_url_or_the_only_one_listed(serve: Serve) -> None:
    server = serve(models=("navida-7b", "navida-2b"))
    with pytest.raises(ConfigError, match=r"serves 2 models \(navida-7b, navida-2b\): name "
                                          r"the one to use in the URL with \?model=NAME"):
        open_chat_navigator(server.url())
    with pytest.raises(ConfigError, match="does not serve model 'other'; it serves: navida-7b"):
        open_chat_navigator(server.url("model=other"))
    nav = open_chat_navigator(server.url("model=navida-2b"))
    assert nav.infer(request(1)).readable and server.seen[0]["model"] == "navida-2b"
    with pytest.raises(ConfigError, match="serves no model"):
        open_chat_navigator(serve(models=()).url())


def test_the_url_and_its_query() -> None:
    config = chat_config("navida+openai+https://gpu.lan:8000/v1/?model=Qwen/NaVIDA&history=4"
                         "&max_tokens=16&prefix=skip", "k")
    assert (config.base_url, config.model, config.history, config.max_tokens) == (
        "https://gpu.lan:8000/v1", "Qwen/NaVIDA", 4, 16)
    assert not config.continue_prefix and config.api_key == "k"
    assert chat_config("navida+openai://gpu:8000/v1").base_url == "http://gpu:8000/v1"
    with pytest.raises(ConfigError, match="unknown option api_key") as caught:
        chat_config("navida+openai://gpu:8000/v1?api_key=sk-secret")
    assert "sk-secret" not in str(caught.value)
    with pytest.raises(ConfigError, match="no credentials in the URL"):
        chat_config("navida+openai://user:sk-secret@gpu:8000/v1")
    for bad, words in [("prefix=maybe", "prefix must be force or skip"),
                       ("history=-1", "history must be a whole number"),
                       ("history=99", "history must be in 0..32"),
                       ("model=a&model=b", "model given more than once")]:
        with pytest.raises(ConfigError, match=words):
            chat_config(f"navida+openai://gpu:8000/v1?{bad}")


def test_answers_that_are_not_chat_completions_and_error_bodies() -> None:
    assert chat_answer(b"<html>502 Bad Gateway</html>") == (None, {})
    assert chat_answer(b'{"choices": []}') == (None, {})
    assert chat_answer(b'{"choices": [{"message": {"content": null}}]}') == (None, {})
    assert chat_answer(b'{"choices": [{"message": {"content": "stop"}}], '
                       b'"usage": {"completion_tokens": 2}}') == ("stop", {"new_tokens": 2.0})
    assert server_message(b'{"error": {"message": "The model `x` does not exist."}}') == (
        "The model `x` does not exist.")
    assert server_message(b'{"object": "error", "message": "old vLLM"}') == "old vLLM"
    assert server_message(b'{"error": "Unauthorized"}') == "Unauthorized"
    assert server_message(b"<html>\n  502 Bad Gateway\n</html>") == "<html> 502 Bad Gateway </html>"


def test_run_rejects_a_bad_chat_url_before_anything_starts(
        capsys: pytest.CaptureFixture[str]) -> None:
    from livevln.cli.main import main

    with pytest.raises(SystemExit) as caught:
        main(["run", "--server", "navida+openai://gpu:8000/v1?token=sk-secret"])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert "unknown option token" in err and "sk-secret" not in err


def test_livevln_run_drives_the_simulated_robot_through_the_chat_server(
        serve: Serve, tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from livevln.cli.main import main
    from livevln.world.episodes import load_episodes

    server = serve(turning, key=KEY, instruction=load_episodes("val_unseen")[0].instruction)
    token = tmp_path / "key"
    token.write_text(KEY + "\n")
    token.chmod(stat.S_IRUSR | stat.S_IWUSR)
    out = tmp_path / "run"
    code = main(["run", "--server", server.url(), "--token-file", str(token), "--robot", "sim",
                 "--runtimes", "livevln", "--episodes", "1", "--step-limit", "6",
                 "--time-scale", "0.02", "--quiet", "--format", "json", "--out", str(out)])
    assert code == 0
    doc = json.loads((out / "navida-g1.json").read_text())
    episode = doc["runtimes"]["livevln"]["episodes"][0]
    assert episode["outcome"] == "step_limit" and episode["prefix_mode"] == "force"
    # Every unit the robot ran is one the server chose: left turns, and the right turns it
    # continued committed prefixes with.
    kinds = {row[3] for row in episode["units"]}
    assert kinds == {"turn_left", "turn_right"}
    assert any(s["prefix"] for s in server.seen)
    assert episode["metrics"]["n_steps"] >= 6
    for path in out.rglob("*"):  # the key is in no file of the run folder
        assert not path.is_file() or KEY.encode() not in path.read_bytes(), path


class CameraRobot(RouteRobot):
    """A route robot with a camera: its frames carry a small RGB image."""

    def sense(self, in_progress: Any = None) -> dict[str, Any]:
        return {"rgb": FRAME["rgb"], "position": super().sense(in_progress)}


@pytest.mark.parametrize("name", ["livevln", "livevln-fleet"])
def test_a_waiting_robot_moves_on_the_streamed_first_unit_only_with_a_runtime_that_uses_it(
        serve: Serve, name: str) -> None:
    """In real time, over a real event stream: the bootstrap's first unit starts before the
    whole reply has come for the runtime that uses streamed units, after it for the paper's."""
    server = serve(lambda prefix, n: ("forward 25 cm, turn left 15 degree, forward 25 cm"
                                      if prefix is None else " stop"), chunk_delay_s=0.04)
    nav = open_chat_navigator(server.url("priority=deadline"))
    profile = load_profile("navida-g1")
    runtime = Runtime(make_config(name, "navida", profile.duration_prior(), step_limit=6))
    scale = 0.1  # units of ~1 s take ~0.1 s; the stream's 13 chunks take ~0.5 s of wall time
    robot = TimedRobot(CameraRobot(), profile.for_episode(0, 1), scale)
    started = time.time()
    record = RealtimeDriver(runtime, nav, robot, instruction=INSTRUCTION, time_scale=scale).run()
    # The bootstrap's robot stands still: its reply is needed at once.
    assert server.seen[0]["priority"] == pytest.approx(started * 1000, abs=300)
    first, boot = record.units[0], record.rounds[0]
    assert boot.t_recv is not None and first.source_round == 0
    if name == "livevln-fleet":
        assert first.t_issue < boot.t_recv and boot.agreed is True and boot.dropped_steps >= 1
    else:
        assert first.t_issue >= boot.t_recv and boot.dropped_steps == 0
    assert all(s["stream"] == (name == "livevln-fleet") for s in server.seen)


def test_a_key_echoed_json_escaped_or_as_a_query_name_is_not_shown() -> None:
    key = "sk-a/b+c"
    nav = ChatNavigator(chat_config("navida+openai://127.0.0.1:9/v1?model=m", key))
    escaped = json.dumps({"error": {"message": f"bad key {key}"}}).replace("/", "\\/")
    assert key not in nav._message(escaped.encode())
    with pytest.raises(ConfigError) as refused:
        chat_config(f"navida+openai://gpu:8000/v1?model=m&{KEY}")
    assert KEY not in str(refused.value) and "one not shown" in str(refused.value)
    with pytest.raises(ConfigError, match="unknown option temprature") as typo:
        chat_config("navida+openai://gpu:8000/v1?temprature=1")
    assert "temperature, top_p, seed, stop" in str(typo.value)


# ---- the prompt template, the grammar by name, the sampling parameters ----------------------


def test_the_default_prompt_puts_the_instruction_on_its_own_line(serve: Serve) -> None:
    server = serve(continuing)
    nav = open_chat_navigator(server.url())
    nav.infer(NavRequest(0, Observation(0, 0.0, FRAME), instruction=f"  {INSTRUCTION}  "))
    text = server.seen[0]["text"]
    lines = text.splitlines()
    assert f"Instruction: {INSTRUCTION}" in lines  # nothing runs into it, before or after
    assert lines[-1] == "What are your next actions?" and lines[0].startswith("You are")


def test_a_template_file_gets_every_field_filled_in(serve: Serve, tmp_path: Path) -> None:
    template = tmp_path / "prompt.txt"
    template.write_text("Task: ${instruction}.\nRound $round, $history earlier frames.\n"
                        "Committed: [$pending]\nAnswer as $grammar. Costs $$0.\n")
    server = serve(continuing)
    nav = open_chat_navigator(server.url(f"template={template}&history=2"))
    nav.infer(request(0))
    nav.infer(request(1, pending=(ActionUnit(Kind.FORWARD, 2),)))
    nav.infer(request(2))
    nav.infer(request(3))
    from livevln.adapters.grammars import grammar

    described = grammar("navida").description
    texts = [s["text"] for s in server.seen]
    assert texts[0] == (f"Task: {INSTRUCTION}.\nRound 0, 0 earlier frames.\nCommitted: []\n"
                        f"Answer as {described}. Costs $0.")
    assert texts[1].splitlines()[1:3] == ["Round 1, 1 earlier frames.",
                                          "Committed: [forward 50 cm]"]
    # history=2 caps the earlier frames: the template says what was sent.
    assert [s["images"] - 1 for s in server.seen] == [0, 1, 2, 2]
    assert [t.splitlines()[1] for t in texts[2:]] == ["Round 2, 2 earlier frames.",
                                                      "Round 3, 2 earlier frames."]


@pytest.mark.parametrize("text, words", [
    ("Go: $instruction in $rooms", "unknown field \\$rooms; known fields: \\$instruction, "
                                   "\\$history, \\$round, \\$pending, \\$grammar"),
    ("What are your next actions?", "no \\$instruction"),
    ("$instruction costs $5", "a \\$ that starts no field \\(write \\$\\$"),
    ("  \n", "empty"),
])
def test_a_bad_template_is_refused_in_one_line_when_the_navigator_is_configured(
        tmp_path: Path, text: str, words: str) -> None:
    template = tmp_path / "prompt.txt"
    template.write_text(text)
    with pytest.raises(ConfigError, match=words) as caught:
        chat_config(f"navida+openai://gpu:8000/v1?template={template}")
    assert "\n" not in str(caught.value) and str(template) in str(caught.value)


def test_a_missing_or_binary_template_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read it"):
        chat_config(f"navida+openai://gpu:8000/v1?template={tmp_path / 'none.txt'}")
    binary = tmp_path / "image.jpg"
    binary.write_bytes(b"\xff\xd8\xff\xe0$instruction")
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        chat_config(f"navida+openai://gpu:8000/v1?template={binary}")


def test_run_refuses_a_bad_template_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from livevln.cli.main import main

    template = tmp_path / "prompt.txt"
    template.write_text("Go to $place")
    with pytest.raises(SystemExit) as caught:
        main(["run", "--server", f"navida+openai://gpu:8000/v1?template={template}"])
    assert caught.value.code == 2
    assert "unknown field $place" in capsys.readouterr().err


def all_grammars() -> list[str]:
    from livevln.adapters.grammars import GRAMMARS

    return list(GRAMMARS)


@pytest.mark.parametrize("name", all_grammars())
def test_every_grammar_is_chosen_by_name_reads_the_answer_and_forces_the_prefix(
        serve: Serve, name: str) -> None:
    from livevln.adapters.grammars import grammar

    g = grammar(name)
    left = ActionUnit(Kind.TURN_LEFT, 1)
    answered = g.render((left,))
    server = serve(lambda prefix, n: answered, instruction=INSTRUCTION)
    nav = open_chat_navigator(server.url(f"grammar={name}"))
    first = nav.infer(request(0))
    assert first.readable and first.units == (left,), (name, first.text)
    nav.infer(request(1, pending=(ActionUnit(Kind.FORWARD, 1),)))
    assert server.seen[1]["prefix"] == g.render((ActionUnit(Kind.FORWARD, 1),), trailing=True)


def test_an_unknown_grammar_is_refused_with_every_known_one() -> None:
    with pytest.raises(ConfigError) as caught:
        chat_config("navida+openai://gpu:8000/v1?grammar=rt2")
    for name in all_grammars():
        assert name in str(caught.value)


def test_sampling_parameters_are_sent_as_given_and_greedy_is_the_default(serve: Serve) -> None:
    server = serve(continuing)
    open_chat_navigator(server.url()).infer(request(0))
    sampled = open_chat_navigator(server.url(
        "temperature=0.2&top_p=0.9&seed=7&stop=stop&stop=halt&top_k=20&min_p=0.05"
        "&repetition_penalty=1.1&presence_penalty=-0.5&frequency_penalty=0.5&min_tokens=2"))
    assert sampled.infer(request(0)).readable
    greedy, chosen = server.seen[0]["body"], server.seen[1]["body"]
    assert greedy == {"model": "navida-7b", "temperature": 0, "max_tokens": 32}
    assert chosen == {"model": "navida-7b", "temperature": 0.2, "max_tokens": 32,
                      "top_p": 0.9, "seed": 7, "stop": ["stop", "halt"], "top_k": 20,
                      "min_p": 0.05, "repetition_penalty": 1.1, "presence_penalty": -0.5,
                      "frequency_penalty": 0.5, "min_tokens": 2}
    assert type(chosen["seed"]) is int and type(chosen["top_p"]) is float


def test_openais_own_sampling_parameters_pass_a_strict_openai_server(serve: Serve) -> None:
    server = serve(continuing, strict=True)
    nav = open_chat_navigator(server.url("prefix=skip&temperature=0.7&top_p=0.5&seed=1"))
    assert nav.infer(request(0)).readable
    refused = open_chat_navigator(server.url("prefix=skip&top_k=5")).infer(request(0))
    assert not refused.readable and "Unrecognized request argument supplied: top_k" in (
        refused.text)


@pytest.mark.parametrize("query, words", [
    ("temperature=3", "temperature must be 0 to 2"),
    ("temperature=nan", "temperature must be 0 to 2"),
    ("temperature=warm", "temperature must be 0 to 2 \\(0: greedy, the default\\), got 'warm'"),
    ("top_p=0", "top_p must be above 0, at most 1"),
    ("seed=1.5", "seed must be a whole number"),
    ("stop=", "stop must be a non-empty text"),
    ("top_k=-2", "top_k must be -1 or 0"),
    ("min_tokens=40", "min_tokens \\(40\\) is above max_tokens \\(32\\)"),
    ("seed=1&seed=2", "seed given more than once"),
])
def test_a_bad_sampling_value_is_refused_with_the_values_it_takes(query: str, words: str
                                                                   ) -> None:
    with pytest.raises(ConfigError, match=words):
        chat_config(f"navida+openai://gpu:8000/v1?{query}")
