"""The wire protocol: every message both ways, arrays as raw bytes, garbage refused clearly."""

from __future__ import annotations

import numpy as np
import pytest

from livevln.adapters.transport.codec import jpeg_decode, jpeg_encode, pack, unpack
from livevln.adapters.transport.protocol import (
    Error,
    Hello,
    Infer,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
    units_from_wire,
    units_to_wire,
)
from livevln.core.errors import RemoteProtocolError
from livevln.core.units import FORWARD, STOP, ActionUnit, Kind

CASES = [
    Hello(token="s3cret"),
    Reset(instruction="go to the sofa", episode={"episode_id": "e1"}, seed=3, index=2),
    Infer(round=4, t=1.5, frame={"pose": [1.0, 2.0, 0.5], "bumped": False},
          pending=[["forward", 2]], progress=0.25, steps_since_last=3, instruction="x"),
    Welcome(1, "ab12", "oracle", "navida", 3, 1024, True),
    Ready("ab12"),
    Reply(4, [["turn_left", 1], ["stop", 0]], True, "", {"server_s": 0.01}),
    Error("bad_token", "nope", None),
]


@pytest.mark.parametrize("message", CASES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message: object) -> None:
    data = encode(message)
    assert isinstance(data, bytes)
    assert decode(data) == message


def test_arrays_travel_as_raw_bytes_with_dtype_and_shape() -> None:
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    back = unpack(pack({"depth": depth}))["depth"]
    assert back.dtype == np.float32 and back.shape == (3, 4) and np.array_equal(back, depth)
    with pytest.raises(TypeError, match="object arrays are refused"):
        pack({"x": np.array([object()], dtype=object)})


def test_jpeg_round_trip_is_close() -> None:
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.stack([xx * 3, yy * 4, (xx + yy) * 2], axis=-1).astype(np.uint8)  # smooth
    back = jpeg_decode(jpeg_encode(rgb, quality=95))
    assert back.shape == rgb.shape and np.abs(back.astype(int) - rgb.astype(int)).mean() < 4


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (b"\xc1\xc1garbage", "not a msgpack frame"),
        (pack([1, 2, 3]), "must be a msgpack map"),
        (pack({"type": "launch_missiles"}), "unknown message type 'launch_missiles'"),
        (pack({"type": "infer", "round": 1}), "missing field(s) t, frame"),
        (pack({"type": "hello", "evil": 1}), "unknown field(s) evil"),
        (pack({"x": {"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"x"}}),
         "object arrays are refused"),
        (pack({"x": {"__ndarray__": True, "dtype": "<f4", "shape": [9], "data": b"x"}}),
         "malformed array"),
    ],
)
def test_garbage_is_a_remote_protocol_error(frame: bytes, message: str) -> None:
    with pytest.raises(RemoteProtocolError) as err:
        decode(frame)
    assert message in str(err.value)


def test_units_on_the_wire() -> None:
    units = (ActionUnit(Kind.FORWARD, 3), STOP, FORWARD)
    assert units_from_wire(units_to_wire(units)) == units
    with pytest.raises(RemoteProtocolError):
        units_from_wire([["fly", 1]])
    with pytest.raises(RemoteProtocolError):
        units_from_wire([["forward", 7]])
