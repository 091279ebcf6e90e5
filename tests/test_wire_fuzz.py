"""A bounded wire fuzz: random msgpack values and mutations of valid messages, decoded the way
the server decodes them and sent to a live server.

The only invariants: a frame decodes to a protocol message (which encodes and decodes again)
or raises RemoteProtocolError, never anything else; the server answers every frame with a
well-formed message (an ``error`` of a documented code other than ``internal``, or ``ready``
or ``reply``), logs no ERROR, and serves a legitimate client afterwards.
``benchmarks/fuzz_wire.py`` runs the same checks for minutes (with atheris when installed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import struct
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.served import NullNavigator, null_factory
from livevln.adapters.transport.codec import jpeg_encode
from livevln.adapters.transport.protocol import (
    HELLO_LIMITS,
    NAMES,
    Error,
    Hello,
    Infer,
    Limits,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
)
from livevln.adapters.transport.server import (
    NavigatorServer,
    ServerConfig,
    ServerThread,
    request_from_wire,
)
from livevln.core.errors import RemoteProtocolError
from livevln.core.variants import PRESETS

PRESET = PRESETS["navida"]
SERVER_LIMITS = Limits(max_frame_bytes=64 * 1024, horizon=PRESET.horizon)
CODES = {"bad_token", "version", "malformed", "frame_too_large", "no_episode", "bad_episode",
         "busy", "rate_limited", "backoff"}  # "internal" would be a bug of ours
TINY_JPEG = jpeg_encode(np.zeros((4, 4, 3), dtype=np.uint8))

# ---- strategies ------------------------------------------------------------------------------

scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
           | st.binary(max_size=12)
           | st.sampled_from(["forward", "stop", "turn_left", "pose", "type", "infer"]))
keys = st.text(max_size=8) | st.binary(max_size=4) | st.integers(-5, 5) | st.sampled_from(
    ["type", "round", "t", "frame", "pending", "pose", "seed", "token", "__ndarray__"])
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5)
                      | st.dictionaries(keys, inner, max_size=5), max_leaves=24)
arrays = st.fixed_dictionaries({
    "__ndarray__": st.just(True),
    "dtype": st.sampled_from(["<f4", "|u1", "<i8", "|O", "V8", "<U4", "i4,i4", "(2,)f8", "?"])
    | st.text(max_size=6),
    "shape": st.lists(st.integers(-2, 10**12), max_size=3) | values,
    "data": st.binary(max_size=32) | values,
})

VALID: list[Any] = [
    Hello(token="t"),
    Reset(instruction="go", episode={"episode_id": "e"}, seed=3, index=1),
    Infer(round=1, t=0.5, frame={"pose": [0.0, 1.0, 0.5], "bumped": False},
          pending=[["forward", 2], ["turn_left", 1]], progress=0.3, steps_since_last=2),
    Infer(round=2, t=1.0, frame={"rgb_jpeg": TINY_JPEG}),
    Welcome(1, "ab12", "null", "navida", 3, 1024, True, ["pose"]),
    Ready("ab12"),
    Reply(4, [["forward", 1], ["stop", 0]], True, "", {"server_s": 0.01}),
    Error("malformed", "x", None),
]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid message with one field replaced, dropped or added, its type changed, or its
    bytes flipped, cut or extended."""
    message = draw(st.sampled_from(VALID))
    raw: dict[Any, Any] = {"type": NAMES[type(message)], **dataclasses.asdict(message)}
    how = draw(st.sampled_from(["replace", "drop", "add", "type", "array", "bytes"]))
    names = [k for k in raw if k != "type"]
    if how == "replace":
        raw[draw(st.sampled_from(names))] = draw(values)
    elif how == "drop":
        raw.pop(draw(st.sampled_from(names)))
    elif how == "add":
        raw[draw(keys)] = draw(values)
    elif how == "type":
        raw["type"] = draw(st.sampled_from([*NAMES.values(), "", "launch"]) | values)
    elif how == "array":
        target = raw["frame"] if isinstance(raw.get("frame"), dict) else raw
        target[draw(st.sampled_from(["depth", "pose", "rgb_jpeg", "x"]))] = draw(arrays)
    try:
        data: bytes = msgpack.packb(raw, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        data = encode(message)
    if how == "bytes":
        data = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            at = draw(st.integers(0, len(data) - 1))
            data[at] = draw(st.integers(0, 255))
        cut = draw(st.integers(0, len(data)))
        data = bytes(data[:cut]) + draw(st.binary(max_size=8))
    return bytes(data)


@st.composite
def random_values(draw: st.DrawFn) -> bytes:
    value = draw(values | st.dictionaries(keys, values, max_size=6) | arrays)
    try:
        return msgpack.packb(value, use_bin_type=True)  # type: ignore[no-any-return]
    except (OverflowError, TypeError, ValueError):
        return b"\xc1"


headers = st.builds(lambda b, n, tail: bytes([b]) + struct.pack(">I", n) + tail,
                    st.sampled_from([0xdc, 0xdd, 0xde, 0xdf, 0xc5, 0xc6, 0xdb, 0xc9]),
                    st.integers(0, 2**32 - 1), st.binary(max_size=16))
frames = mutated() | random_values() | headers | st.binary(max_size=64)


def check_decoded(data: bytes, limits: Limits) -> Any:
    """The decoder's invariant: a message that encodes and decodes again, or a
    RemoteProtocolError; an Infer makes a navigator request without raising."""
    try:
        message = decode(data, limits)
    except RemoteProtocolError:
        return None
    assert type(message) in NAMES
    again = decode(encode(message), limits)
    assert type(again) is type(message)
    if isinstance(message, Infer):
        request = request_from_wire(message)
        # rgb_jpeg that is no JPEG is a RemoteProtocolError: the server answers "malformed".
        with contextlib.suppress(RemoteProtocolError):
            NullNavigator(PRESET.horizon).infer(request)
    return message


# ---- the decode path -------------------------------------------------------------------------


@settings(max_examples=1_500, deadline=None, suppress_health_check=list(HealthCheck))
@given(frames)
def test_decoding_any_frame_gives_a_message_or_a_protocol_error(data: bytes) -> None:
    for limits in (SERVER_LIMITS, HELLO_LIMITS, Limits()):
        check_decoded(data, limits)


# ---- the live server -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server() -> Iterator[ServerThread]:
    config = ServerConfig("null", PRESET, null_factory(PRESET, {}), port=0, token="fz",
                          max_frame_bytes=64 * 1024, rate_per_s=1e6, rate_burst=10**6,
                          auth_backoff_s=0.0)
    with ServerThread(NavigatorServer(config)) as running:
        yield running


def _open(url: str) -> ClientConnection:
    ws = connect(url, open_timeout=10, max_size=None, compression=None).__enter__()
    ws.send(encode(Hello(token="fz")))
    assert isinstance(decode(ws.recv(timeout=10)), Welcome)
    return ws


class _Link:
    ws: ClientConnection | None = None


@settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=frames)
def test_the_server_answers_every_frame_with_a_well_formed_message(
        server: ServerThread, caplog: pytest.LogCaptureFixture, data: bytes) -> None:
    if _Link.ws is None:
        _Link.ws = _open(server.url)
    ws = _Link.ws
    ws.send(data)
    answer = decode(ws.recv(timeout=10))
    if isinstance(answer, Error):
        assert answer.code in CODES, answer
        assert "Traceback" not in answer.message
    else:
        assert isinstance(answer, Ready | Reply), answer
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not bad, [r.getMessage() for r in bad]


def test_after_the_fuzz_no_error_was_logged_and_a_client_is_served(
        server: ServerThread, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, "livevln.server")
    for data in (b"\xc1", msgpack.packb({"type": "infer", "round": [1] * 5})):
        assert isinstance(decode(_raw_answer(server, data)), Error)
    ws = _open(server.url)
    ws.send(encode(Reset()))
    assert isinstance(decode(ws.recv(timeout=10)), Ready)
    ws.send(encode(Infer(0, 0.0, {"pose": [0.0, 0.0, 0.0]})))
    reply = decode(ws.recv(timeout=10))
    assert isinstance(reply, Reply) and len(reply.units) == PRESET.horizon
    ws.close()
    assert server.server.stats.errors.get("internal", 0) == 0
    assert server.server.stats.sessions_active <= 2
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not bad, [r.getMessage() for r in bad]


def _raw_answer(server: ServerThread, data: bytes) -> bytes:
    if _Link.ws is None:
        _Link.ws = _open(server.url)
    _Link.ws.send(data)
    answer = _Link.ws.recv(timeout=10)
    assert isinstance(answer, bytes)
    return answer


@pytest.fixture(autouse=True, scope="module")
def _close_link() -> Iterator[None]:
    yield
    if _Link.ws is not None:
        _Link.ws.close()
        _Link.ws = None
