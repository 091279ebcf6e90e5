"""The wire protocol: every message both ways, arrays as raw bytes, garbage refused clearly."""

from __future__ import annotations

import warnings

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
        # NumPy 2 deprecates the alias: refused, with no warning on the way
        (pack({"x": {"__ndarray__": True, "dtype": "a5", "shape": [1], "data": b"abcde"}}),
         "is refused on the wire"),
    ],
)
def test_garbage_is_a_remote_protocol_error(frame: bytes, message: str) -> None:
    with warnings.catch_warnings(), pytest.raises(RemoteProtocolError) as err:
        warnings.simplefilter("error")
        decode(frame)
    assert message in str(err.value)


def test_units_on_the_wire() -> None:
    units = (ActionUnit(Kind.FORWARD, 3), STOP, FORWARD)
    assert units_from_wire(units_to_wire(units)) == units
    with pytest.raises(RemoteProtocolError):
        units_from_wire([["fly", 1]])
    with pytest.raises(RemoteProtocolError):
        units_from_wire([["forward", 7]])


# ---- bounded decoding and the field table (issue 11) ----------------------------------------


def test_the_schema_checks_every_field_of_every_message() -> None:
    import dataclasses

    from livevln.adapters.transport.protocol import SCHEMA, TYPES

    for cls in TYPES.values():
        assert set(SCHEMA[cls]) == {f.name for f in dataclasses.fields(cls)}, cls.__name__


@pytest.mark.parametrize("message", CASES, ids=lambda m: type(m).__name__)
def test_every_cut_of_a_message_and_trailing_bytes_are_refused(message: object) -> None:
    data = encode(message)
    for cut in range(len(data)):
        with pytest.raises(RemoteProtocolError):
            decode(data[:cut])
    with pytest.raises(RemoteProtocolError, match="1 bytes after the message"):
        decode(data + b"\x00")


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (b"\xdd\xff\xff\xff\xff", "an array of 4294967295 entries exceeds 4096"),
        (b"\xdf\x00\x01\x00\x00", "a map of 65536 entries exceeds 256"),
        (b"\xdb\x7f\xff\xff\xff", "a string of 2147483647 bytes exceeds"),
        (b"\xc6\x7f\xff\xff\xff", "a byte string of 2147483647 bytes exceeds"),
        (b"\xd4\x01\x00", "type byte 0xd4 is refused"),  # an extension type
        (b"\x91" * 40 + b"\x00", "nested deeper than 32"),
        (pack({"type": "infer", "frame": {"x": [{}] * 4000, "y": [{}] * 4000,
                                          "z": [{}] * 4000, "w": [{}] * 4000,
                                          "v": [{}] * 4000}}),
         "infer.frame.v: more than the 16384 objects a frame may hold"),
    ],
)
def test_the_structure_is_bounded_before_anything_is_built(frame: bytes, message: str) -> None:
    from livevln.adapters.transport.codec import measure

    with pytest.raises(RemoteProtocolError) as err:
        measure(frame)
    assert message in str(err.value)


def test_a_field_error_names_the_field_and_never_echoes_a_whole_value() -> None:
    from livevln.adapters.transport.protocol import FieldError, Limits

    with pytest.raises(FieldError) as err:
        decode(pack({"type": "infer", "round": 0, "t": 0.0, "frame": {},
                     "pending": [["forward", 1]] * 7}), Limits(horizon=3))
    assert err.value.where == "infer.pending"
    assert str(err.value) == ("infer.pending: 7 units, more than 6 (twice the navigator's "
                              "horizon of 3)")
    with pytest.raises(FieldError) as err:
        decode(pack({"type": "reset", "instruction": 12345}))
    assert err.value.where == "reset.instruction" and "got int" in str(err.value)
    with pytest.raises(FieldError) as err:
        decode(pack({"type": "reset", "episode\nERROR forged line": 1}))
    assert "\n" not in str(err.value)


def test_accepted_values_are_normalized() -> None:
    message = decode(pack({"type": "infer", "round": 3, "t": 2, "progress": 1,
                           "frame": {"pose": [1, 2, 3]}}))
    assert isinstance(message, Infer)
    assert type(message.t) is float and type(message.progress) is float
    assert message.frame["pose"] == [1.0, 2.0, 3.0]
    assert all(type(v) is float for v in message.frame["pose"])
    assert decode(encode(Error("busy", "later"))) == Error("busy", "later", None)


def test_a_jpeg_claiming_a_huge_image_is_refused_before_it_is_decoded() -> None:
    small = bytearray(jpeg_encode(np.zeros((8, 8, 3), dtype=np.uint8)))
    sof = small.index(b"\xff\xc0")  # baseline frame header: length, precision, height, width
    small[sof + 5:sof + 9] = (5_000).to_bytes(2, "big") * 2  # 25 Mpixel in ~600 bytes
    with pytest.raises(RemoteProtocolError, match="5000x5000 pixels exceeds"):
        jpeg_decode(bytes(small))
