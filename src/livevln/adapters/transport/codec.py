"""msgpack encoding of messages: numpy arrays as raw bytes with dtype and shape, never pickle.

Decoding is bounded before anything is built: :func:`measure` walks a frame's msgpack structure
without creating an object and refuses a frame with more objects or deeper nesting than its
:class:`Bounds` allow, so a small frame cannot make the decoder allocate without limit (a 16 MiB
frame of empty maps was 16 million dicts and 1.1 GB). Only then does the C decoder run, with its
own per-container limits as a second fence.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from livevln.core.errors import RemoteProtocolError

_ND = "__ndarray__"
_JPEG = "__jpeg__"


def printable(text: str, limit: int = 64) -> str:
    """A peer's string for a message or a log line: cut at ``limit`` characters, with control
    characters (a newline that would forge a log line) escaped."""
    text = text if len(text) <= limit else text[:limit - 3] + "..."
    return text if text.isprintable() else repr(text)[1:-1]


class FieldError(RemoteProtocolError):
    """A frame's field breaks the contract; ``where`` names it: ``infer.pending``,
    ``hello.token``, ``infer.frame.pose[1]`` (without the message type when the frame's
    ``type`` was not seen first)."""

    def __init__(self, where: str, problem: str) -> None:
        super().__init__(f"{where}: {problem}" if where else problem)
        self.where = where
        self.round: int | None = None  # the message's round, when it was readable


@dataclass(frozen=True, slots=True)
class Bounds:
    """What one frame may hold: objects in all (containers, scalars, keys), nesting depth,
    and the length of one string, byte string, array or map."""

    max_objects: int = 16_384
    max_depth: int = 32
    max_str_len: int = 64 * 1024
    max_bin_len: int = 4 * 1024 * 1024
    max_array_len: int = 4_096
    max_map_len: int = 256


DEFAULT_BOUNDS = Bounds()

# Bytes that follow a scalar's type byte (0xc0..0xdf without the str/bin/ext/containers).
_FIXED = {0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8,
          0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8}
# str and bin with a length prefix of 1, 2 or 4 bytes: (prefix bytes, is str)
_SIZED = {0xd9: (1, True), 0xda: (2, True), 0xdb: (4, True),
          0xc4: (1, False), 0xc5: (2, False), 0xc6: (4, False)}
# arrays and maps with a length prefix: (prefix bytes, objects per entry)
_CONTAINERS = {0xdc: (2, 1), 0xdd: (4, 1), 0xde: (2, 2), 0xdf: (4, 2)}


def measure(data: bytes, bounds: Bounds = DEFAULT_BOUNDS) -> int:
    """Walk one msgpack object in ``data`` without building it; its object count.

    Refuses (RemoteProtocolError, naming the field: ``pending: an array of 380000 entries
    exceeds 4096``) more than ``bounds.max_objects`` objects, nesting deeper than
    ``bounds.max_depth``, a string, byte string, array or map longer than its bound, extension
    types, truncated data and trailing bytes. The work is bounded by ``max_objects``: a
    container's declared length is charged before its items are read.
    """
    view = memoryview(data)
    end = len(view)
    pos = 0
    objects = 0
    declared = 1  # objects announced so far (by the containers' headers), walked or not
    # One entry per open container, innermost last (the first is a virtual one around the
    # whole frame): items still to walk, items in all, whether it is a map, its current key.
    left = [1]
    sizes = [1]
    maps = [False]
    keys: list[str] = [""]
    kind = ""  # the frame's "type", once seen

    def refuse(problem: str) -> FieldError:
        path = kind
        for i in range(1, len(left)):
            path += f".{keys[i]}" if maps[i] else f"[{sizes[i] - left[i] - 1}]"
        return FieldError(path.lstrip(".") if len(left) > 1 else "", problem)

    while left:
        if left[-1] == 0:
            left.pop()
            sizes.pop()
            maps.pop()
            keys.pop()
            continue
        is_key = maps[-1] and left[-1] % 2 == 0
        left[-1] -= 1
        if pos >= end:
            raise refuse("not a msgpack frame: truncated")
        b = view[pos]
        pos += 1
        objects += 1
        if is_key:
            keys[-1] = "?"
        if b <= 0x7f or b >= 0xe0:  # fixint
            continue
        size = -1
        per = 0
        if b <= 0x8f:
            size, per = b & 0x0f, 2
        elif b <= 0x9f:
            size, per = b & 0x0f, 1
        elif b <= 0xbf or b in _SIZED:
            if b <= 0xbf:
                width, is_str, n = 0, True, b & 0x1f
            else:
                width, is_str = _SIZED[b]
                n = int.from_bytes(view[pos:pos + width], "big")
            limit = bounds.max_str_len if is_str else bounds.max_bin_len
            if n > limit:
                raise refuse(f"a {'string' if is_str else 'byte string'} of {n} bytes "
                             f"exceeds {limit}")
            pos += width
            if is_str and (is_key or (len(left) == 2 and keys[-1] == "type" and not kind)):
                text = printable(bytes(view[pos:pos + min(n, 64)]).decode("utf-8", "replace"))
                if is_key:
                    keys[-1] = text
                else:
                    kind = text
            pos += n
            continue
        elif b in _FIXED:
            pos += _FIXED[b]
            continue
        elif b in _CONTAINERS:
            width, per = _CONTAINERS[b]
            size = int.from_bytes(view[pos:pos + width], "big")
            pos += width
        else:  # 0xc1 (never used) and the extension types
            raise refuse(f"not a msgpack frame: type byte 0x{b:02x} is refused")
        limit = bounds.max_map_len if per == 2 else bounds.max_array_len
        if size > limit:
            raise refuse(f"{'a map' if per == 2 else 'an array'} of {size} entries exceeds "
                         f"{limit}")
        declared += size * per
        if declared > bounds.max_objects:
            raise refuse(f"more than the {bounds.max_objects} objects a frame may hold")
        if size:
            if len(left) > bounds.max_depth:
                raise refuse(f"nested deeper than {bounds.max_depth}")
            left.append(size * per)
            sizes.append(size * per)
            maps.append(per == 2)
            keys.append("")
    if pos > end:
        raise RemoteProtocolError("not a msgpack frame: truncated")
    if pos < end:
        raise RemoteProtocolError(f"not a msgpack frame: {end - pos} bytes after the message")
    return objects


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "O":
            raise TypeError("object arrays are refused on the wire (no pickle)")
        return {_ND: True, "dtype": obj.dtype.str, "shape": list(obj.shape),
                "data": np.ascontiguousarray(obj).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def _hook(obj: dict[str, Any]) -> Any:
    if obj.get(_ND) is True:
        try:
            with warnings.catch_warnings():  # a peer's deprecated alias ('a') is refused below
                warnings.simplefilter("ignore", DeprecationWarning)
                dtype = np.dtype(obj["dtype"])
            if dtype.kind == "O":
                raise RemoteProtocolError("object arrays are refused on the wire")
            if dtype.kind not in "biufc" or dtype.shape or dtype.fields:
                raise RemoteProtocolError(f"array dtype {dtype.str!r} is refused on the wire")
            return np.frombuffer(obj["data"], dtype=dtype).reshape(obj["shape"])
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise RemoteProtocolError(f"malformed array: {exc}") from None
    return obj


def pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(data: bytes, bounds: Bounds = DEFAULT_BOUNDS) -> dict[str, Any]:
    """Decode one frame within ``bounds``; anything but a msgpack map is a RemoteProtocolError."""
    if not isinstance(data, bytes | bytearray):
        raise RemoteProtocolError("expected a binary frame")
    measure(data, bounds)
    try:
        out = msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=True,
                              max_str_len=bounds.max_str_len, max_bin_len=bounds.max_bin_len,
                              max_array_len=bounds.max_array_len,
                              max_map_len=bounds.max_map_len, max_ext_len=0)
    except RemoteProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types for garbage
        raise RemoteProtocolError(f"not a msgpack frame: {type(exc).__name__}") from None
    if not isinstance(out, dict):
        raise RemoteProtocolError("a frame must be a msgpack map")
    return out


def jpeg_encode(rgb: np.ndarray, quality: int = 85) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


MAX_PIXELS = 4096 * 4096
"""Largest image :func:`jpeg_decode` decodes: a few hundred bytes of JPEG header can claim a
gigapixel image, and decoding it would allocate gigabytes."""

MAX_JPEG_SEGMENTS = 128
"""Marker segments :func:`jpeg_size` reads before the frame header (a camera's JPEG has a
dozen: APP0/APP1, quantization and Huffman tables)."""

# Start-of-frame markers (baseline, extended, progressive, lossless; Huffman or arithmetic):
# every 0xC0..0xCF but DHT (C4), JPG (C8) and DAC (CC).
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int]:
    """A JPEG's (width, height) from its frame header, read without decoding anything (a few
    dozen bytes of marker segments, at most MAX_JPEG_SEGMENTS of them); anything that is not
    a JPEG with a frame header before its first scan is a RemoteProtocolError "not a JPEG
    image: ..."."""
    view = memoryview(data)
    end = len(view)
    if bytes(view[:2]) != b"\xff\xd8":
        raise RemoteProtocolError("not a JPEG image: no start-of-image marker")
    pos, segments = 2, 0
    while pos + 4 <= end:
        if view[pos] != 0xFF:
            raise RemoteProtocolError(f"not a JPEG image: no marker at byte {pos}")
        marker = view[pos + 1]
        if marker == 0xFF:  # a fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
            continue
        if marker in (0xD9, 0xDA):
            raise RemoteProtocolError("not a JPEG image: no frame header before the scan")
        segments += 1
        if segments > MAX_JPEG_SEGMENTS:
            raise RemoteProtocolError(f"not a JPEG image: more than {MAX_JPEG_SEGMENTS} "
                                      "segments before the frame header")
        length = int.from_bytes(view[pos + 2:pos + 4], "big")
        if length < 2:
            raise RemoteProtocolError("not a JPEG image: a segment shorter than its length")
        if marker in _SOF:
            if pos + 9 > end or length < 7:
                break
            height = int.from_bytes(view[pos + 5:pos + 7], "big")
            width = int.from_bytes(view[pos + 7:pos + 9], "big")
            if not width or not height:
                raise RemoteProtocolError(f"not a JPEG image: a frame of {width}x{height}")
            return width, height
        pos += 2 + length
    raise RemoteProtocolError("not a JPEG image: truncated before its frame header")


def jpeg_decode(data: bytes, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    from PIL import Image

    try:
        image = Image.open(io.BytesIO(data))
        width, height = image.size
        if width * height > max_pixels:
            raise RemoteProtocolError(f"a JPEG image of {width}x{height} pixels exceeds "
                                      f"{max_pixels}")
        return np.asarray(image.convert("RGB"))
    except RemoteProtocolError:
        raise
    except Exception as exc:
        raise RemoteProtocolError(f"not a JPEG image: {type(exc).__name__}") from None
