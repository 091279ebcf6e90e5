"""Wire messages of the livevln protocol (version 2) and the table that encodes and decodes them.

Every field of every message is checked when a frame is decoded (:data:`SCHEMA`): its type, its
range and its length, sized from the frame limit and the navigator's horizon (:class:`Limits`).
A frame that breaks the contract is a :class:`FieldError` naming the field (``infer.pending``,
``reset.seed``) before any of its values reaches a navigator, a profile or an allocation.

Versions: a decoder refuses unknown fields, so a field is added only with a new version
(:data:`ADDED_IN`), and a peer sends it only to a peer of that version or later. The client
says its version in its hello; the server speaks every version in :data:`SUPPORTED_VERSIONS`
and answers each client in the client's own (``encode(message, version)`` leaves out the
fields the client's version does not know). Version 2 added ``welcome.time_scale`` and
``reply.fatal``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.transport.codec import MAX_PIXELS, Bounds, jpeg_size, pack, printable, unpack
from livevln.adapters.transport.codec import FieldError as FieldError  # re-exported
from livevln.core.errors import RemoteProtocolError
from livevln.core.units import MAX_STEPS, ActionUnit, Kind

PROTOCOL_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)  # what a server answers; a client speaks PROTOCOL_VERSION
MAX_FRAME_BYTES = 4 * 1024 * 1024
HELLO_FRAME_BYTES = 64 * 1024  # the first frame's limit: a hello is a few dozen bytes

MAX_TOKEN_CHARS = 1_024
MAX_NAME_CHARS = 256  # a client's or navigator's name, a session id, an error code
MAX_TEXT_CHARS = 8_192  # an instruction, an error message
MAX_REPLY_TEXT_CHARS = 65_536  # a model's raw answer
MAX_T_S = 1e7  # |t|: seconds since the episode started (115 days)
MAX_STEPS_SINCE_LAST = 1_000_000
MAX_FRAME_KEYS = 32
MAX_TIMING_KEYS = 64
MAX_COORDINATE = 1e9  # |x|, |y|, |yaw| of a pose
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


@dataclass(frozen=True, slots=True)
class Limits:
    """What a decoder accepts: the frame limit, the navigator's horizon (a request's pending
    prefix and a reply's units hold at most ``2 * horizon`` units), the objects one frame
    may hold in all, and the pixels a frame's JPEG may claim in its header (refused before
    anything decodes it)."""

    max_frame_bytes: int = MAX_FRAME_BYTES
    horizon: int = 64
    max_objects: int = 16_384
    max_image_pixels: int = MAX_PIXELS

    @property
    def max_units(self) -> int:
        return 2 * self.horizon

    def bounds(self) -> Bounds:
        return Bounds(max_objects=self.max_objects, max_depth=32,
                      max_str_len=min(self.max_frame_bytes, 4 * MAX_REPLY_TEXT_CHARS),
                      max_bin_len=self.max_frame_bytes,
                      max_array_len=min(4_096, self.max_objects), max_map_len=256)


DEFAULT_LIMITS = Limits()
HELLO_LIMITS = Limits(max_frame_bytes=HELLO_FRAME_BYTES, horizon=1, max_objects=64)


def units_to_wire(units: tuple[ActionUnit, ...]) -> list[list[Any]]:
    return [[u.kind.value, u.steps] for u in units]


def units_from_wire(value: Any) -> tuple[ActionUnit, ...]:
    try:
        return tuple(ActionUnit(Kind(kind), int(steps)) for kind, steps in value)
    except (TypeError, ValueError) as exc:
        raise RemoteProtocolError(f"malformed units: {exc}") from None


# ---- client -> server ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Hello:
    protocol_version: int = PROTOCOL_VERSION
    token: str = ""
    client: str = "livevln"


@dataclass(frozen=True, slots=True)
class Reset:
    """Start an episode: a navigator that needs the task (the oracle) gets it here."""

    instruction: str = ""
    episode: dict[str, Any] = field(default_factory=dict)  # a VLN-CE episode entry, or {}
    seed: int = 0  # the run's seed
    index: int = 0  # the episode's index in the run: (seed, index) seeds every noise stream


@dataclass(frozen=True, slots=True)
class Infer:
    round: int
    t: float  # seconds since the episode started, on the client's clock
    frame: dict[str, Any]  # e.g. {"pose": [x, y, yaw], "bumped": False, "rgb_jpeg": b"..."}
    pending: list[list[Any]] = field(default_factory=list)
    progress: float = 0.0
    steps_since_last: int = 0
    instruction: str = ""


# ---- server -> client ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Welcome:
    protocol_version: int
    session: str
    navigator: str
    grammar: str
    horizon: int
    max_frame_bytes: int
    supports_prefix: bool = True
    inputs: list[str] = field(default_factory=lambda: ["pose"])  # what a frame must carry
    # Version 2: the wall seconds per profile second of the server's simulated model time
    # (serve --profile --time-scale); None (left out) when it simulates none.
    time_scale: float | None = None


@dataclass(frozen=True, slots=True)
class Ready:
    """The session's navigator is built for the episode of the last reset."""

    session: str


@dataclass(frozen=True, slots=True)
class Reply:
    round: int
    units: list[list[Any]]
    readable: bool = True
    text: str = ""
    timing: dict[str, float] = field(default_factory=dict)
    fatal: bool = False  # the navigator will not answer this episode (NavReply.fatal)


@dataclass(frozen=True, slots=True)
class Error:
    """A typed error for this client only; never a traceback (codes: docs/deployment.md)."""

    code: str
    message: str
    round: int | None = None


Message = Hello | Reset | Infer | Welcome | Ready | Reply | Error

TYPES: dict[str, type] = {
    "hello": Hello, "reset": Reset, "infer": Infer,
    "welcome": Welcome, "ready": Ready, "reply": Reply, "error": Error,
}
NAMES = {cls: name for name, cls in TYPES.items()}

ADDED_IN: dict[tuple[type, str], int] = {(Welcome, "time_scale"): 2, (Reply, "fatal"): 2}
"""Fields added after version 1, and the version that added them: left out for a peer of an
older version, and left out when None (a decoder of their version takes them as None)."""


# ---- field checks --------------------------------------------------------------------------

Check = Callable[[Any, str, Limits], Any]
"""(value, where, limits) -> the value to use (numbers normalized), or a FieldError."""


def _short(value: Any) -> str:
    """A peer's value in an error message: its repr, cut short (never a whole frame)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _kind(value: Any) -> str:
    return type(value).__name__


def _int(lo: int, hi: int) -> Check:
    def check(value: Any, where: str, limits: Limits) -> int:
        if type(value) is not int:  # bool is an int to Python, never to the protocol
            raise FieldError(where, f"must be an integer, got {_kind(value)}")
        if not lo <= value <= hi:
            raise FieldError(where, f"must be in {lo}..{hi}, got {_short(value)}")
        return value

    return check


def _number(value: Any, where: str, lo: float, hi: float) -> float:
    if type(value) not in (int, float):
        raise FieldError(where, f"must be a number, got {_kind(value)}")
    if type(value) is int and not -2**63 <= value < 2**63:
        raise FieldError(where, f"must be in {lo:g}..{hi:g}, got {_short(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise FieldError(where, f"must be a finite number, got {number}")
    if not lo <= number <= hi:
        raise FieldError(where, f"must be in {lo:g}..{hi:g}, got {number:g}")
    return number


def _float(lo: float, hi: float) -> Check:
    def check(value: Any, where: str, limits: Limits) -> float:
        return _number(value, where, lo, hi)

    return check


def _bool(value: Any, where: str, limits: Limits) -> bool:
    if type(value) is not bool:
        raise FieldError(where, f"must be true or false, got {_kind(value)}")
    return value


def _str(max_chars: int) -> Check:
    def check(value: Any, where: str, limits: Limits) -> str:
        if type(value) is not str:
            raise FieldError(where, f"must be a string, got {_kind(value)}")
        if len(value) > max_chars:
            raise FieldError(where, f"{len(value)} characters, more than {max_chars}")
        return value

    return check


def _optional(inner: Check) -> Check:
    def check(value: Any, where: str, limits: Limits) -> Any:
        return None if value is None else inner(value, where, limits)

    return check


def _units(value: Any, where: str, limits: Limits) -> list[list[Any]]:
    if type(value) is not list:
        raise FieldError(where, f"must be an array of [kind, steps], got {_kind(value)}")
    if len(value) > limits.max_units:
        raise FieldError(where, f"{len(value)} units, more than {limits.max_units} "
                                f"(twice the navigator's horizon of {limits.horizon})")
    for i, unit in enumerate(value):
        if (type(unit) is not list or len(unit) != 2 or type(unit[0]) is not str
                or type(unit[1]) is not int):
            raise FieldError(f"{where}[{i}]", f"must be [kind, steps], got {_short(unit)}")
        kind, steps = unit
        if kind not in _KINDS:
            raise FieldError(f"{where}[{i}]", f"unknown kind {_short(kind)}; "
                                              f"expected one of {', '.join(_KINDS)}")
        if not 0 <= steps <= MAX_STEPS:
            raise FieldError(f"{where}[{i}]", f"steps must be in 0..{MAX_STEPS}, got "
                                              f"{_short(steps)}")
        if steps == 0 and kind != Kind.STOP.value:
            raise FieldError(f"{where}[{i}]", f"a {kind} unit needs 1..{MAX_STEPS} steps")
    return value


_KINDS = tuple(k.value for k in Kind)


def _keys(value: dict[Any, Any], where: str, max_keys: int) -> None:
    if len(value) > max_keys:
        raise FieldError(where, f"{len(value)} keys, more than {max_keys}")
    for key in value:
        if type(key) is not str or len(key) > MAX_NAME_CHARS:
            raise FieldError(where, f"keys must be strings of up to {MAX_NAME_CHARS} "
                                    f"characters, got {_short(key)}")


def _map(value: Any, where: str, limits: Limits) -> dict[str, Any]:
    """A map of string keys whose content its user checks (a VLN-CE episode entry)."""
    if type(value) is not dict:
        raise FieldError(where, f"must be a map, got {_kind(value)}")
    _keys(value, where, 256)
    return value


def _frame(value: Any, where: str, limits: Limits) -> dict[str, Any]:
    if type(value) is not dict:
        raise FieldError(where, f"must be a map, got {_kind(value)}")
    _keys(value, where, MAX_FRAME_KEYS)
    out = dict(value)
    if "pose" in out:
        pose = out["pose"]
        if type(pose) is not list or len(pose) != 3:
            raise FieldError(f"{where}.pose", f"must be [x, y, yaw], got {_short(pose)}")
        out["pose"] = [_number(v, f"{where}.pose[{i}]", -MAX_COORDINATE, MAX_COORDINATE)
                       for i, v in enumerate(pose)]
    if "rgb_jpeg" in out:
        jpeg = out["rgb_jpeg"]
        if type(jpeg) is not bytes:
            raise FieldError(f"{where}.rgb_jpeg", f"must be bytes, got {_kind(jpeg)}")
        if len(jpeg) > limits.max_frame_bytes:
            raise FieldError(f"{where}.rgb_jpeg", f"{len(jpeg)} bytes, more than "
                                                  f"{limits.max_frame_bytes}")
        try:
            width, height = jpeg_size(jpeg)
        except RemoteProtocolError as exc:
            raise FieldError(f"{where}.rgb_jpeg", str(exc)) from None
        if width * height > limits.max_image_pixels:
            raise FieldError(f"{where}.rgb_jpeg", f"a JPEG image of {width}x{height} pixels "
                                                  f"exceeds {limits.max_image_pixels}")
    if "bumped" in out:
        _bool(out["bumped"], f"{where}.bumped", limits)
    return out


def _timing(value: Any, where: str, limits: Limits) -> dict[str, float]:
    if type(value) is not dict:
        raise FieldError(where, f"must be a map, got {_kind(value)}")
    _keys(value, where, MAX_TIMING_KEYS)
    return {k: _number(v, f"{where}.{k}", -1e9, 1e9) for k, v in value.items()}


def _names(value: Any, where: str, limits: Limits) -> list[str]:
    if type(value) is not list or len(value) > 16:
        raise FieldError(where, f"must be an array of up to 16 names, got {_short(value)}")
    return [_str(MAX_NAME_CHARS)(v, f"{where}[{i}]", limits) for i, v in enumerate(value)]


_NAME = _str(MAX_NAME_CHARS)
_VERSION = _int(0, 2**31 - 1)
_ROUND = _int(0, INT64_MAX)

SCHEMA: dict[type, dict[str, Check]] = {
    Hello: {"protocol_version": _VERSION, "token": _str(MAX_TOKEN_CHARS), "client": _NAME},
    Reset: {"instruction": _str(MAX_TEXT_CHARS), "episode": _map,
            "seed": _int(INT64_MIN, INT64_MAX), "index": _int(0, 2**32 - 1)},
    Infer: {"round": _ROUND, "t": _float(-MAX_T_S, MAX_T_S), "frame": _frame,
            "pending": _units, "progress": _float(0.0, 1.0),
            "steps_since_last": _int(0, MAX_STEPS_SINCE_LAST),
            "instruction": _str(MAX_TEXT_CHARS)},
    Welcome: {"protocol_version": _VERSION, "session": _NAME, "navigator": _NAME,
              "grammar": _NAME, "horizon": _int(1, 1_024),
              "max_frame_bytes": _int(1, 2**31 - 1), "supports_prefix": _bool,
              "inputs": _names, "time_scale": _optional(_float(1e-9, 1e9))},
    Ready: {"session": _NAME},
    Reply: {"round": _ROUND, "units": _units, "readable": _bool,
            "text": _str(MAX_REPLY_TEXT_CHARS), "timing": _timing, "fatal": _bool},
    Error: {"code": _NAME, "message": _str(MAX_TEXT_CHARS), "round": _optional(_ROUND)},
}
"""Every field of every message and its check: one table for the whole protocol."""


def _names_of(keys: set[Any]) -> str:
    """Up to five of a peer's field names, each cut short (keys may be bytes too)."""
    shown = sorted(keys, key=repr)[:5]
    more = len(keys) - len(shown)
    text = ", ".join(printable(k, 40) if isinstance(k, str) else _short(k) for k in shown)
    return text + (f" and {more} more" if more > 0 else "")


# ---- encoding and decoding -----------------------------------------------------------------


def encode(message: Any, version: int = PROTOCOL_VERSION) -> bytes:
    """One message as a frame for a peer of protocol ``version`` (fields added later, or
    None, left out: ADDED_IN)."""
    cls = type(message)
    name = NAMES.get(cls)
    if name is None:
        raise TypeError(f"not a protocol message: {cls.__name__}")
    fields = dataclasses.asdict(message)
    for (owner, key), added in ADDED_IN.items():
        if owner is cls and (version < added or fields[key] is None):
            del fields[key]
    return pack({"type": name, **fields})


def decode(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Any:
    """One frame to its message; a frame that breaks the contract is a RemoteProtocolError
    (a FieldError naming the field when a field is to blame)."""
    raw = unpack(data, limits.bounds())
    name = raw.pop("type", None)
    cls = TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise RemoteProtocolError(f"unknown message type {_short(name)}")
    checks = SCHEMA[cls]
    unknown = set(raw) - set(checks)
    if unknown:
        raise FieldError(name, f"unknown field(s) {_names_of(unknown)}")
    fields = dataclasses.fields(cls)
    missing = [f.name for f in fields
               if f.name not in raw and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise FieldError(name, f"missing field(s) {', '.join(missing)}")
    try:
        values = {key: checks[key](value, f"{name}.{key}", limits) for key, value in raw.items()}
    except FieldError as exc:  # an error about a request names its round when it can
        round_ = raw.get("round")
        if type(round_) is int and 0 <= round_ <= INT64_MAX:
            exc.round = round_
        raise
    return cls(**values)
