"""msgpack encoding of messages: numpy arrays as raw bytes with dtype and shape, never pickle."""

from __future__ import annotations

import io
from typing import Any

import msgpack
import numpy as np

from livevln.core.errors import RemoteProtocolError

_ND = "__ndarray__"
_JPEG = "__jpeg__"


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
            dtype = np.dtype(obj["dtype"])
            if dtype.kind == "O":
                raise RemoteProtocolError("object arrays are refused on the wire")
            return np.frombuffer(obj["data"], dtype=dtype).reshape(obj["shape"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RemoteProtocolError(f"malformed array: {exc}") from None
    return obj


def pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)  # type: ignore[no-any-return]


def unpack(data: bytes) -> dict[str, Any]:
    """Decode one frame; anything but a msgpack map is a RemoteProtocolError."""
    if not isinstance(data, bytes | bytearray):
        raise RemoteProtocolError("expected a binary frame")
    try:
        out = msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=True)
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


def jpeg_decode(data: bytes) -> np.ndarray:
    from PIL import Image

    try:
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except Exception as exc:
        raise RemoteProtocolError(f"not a JPEG image: {type(exc).__name__}") from None
