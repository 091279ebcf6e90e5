"""Wire messages of the livevln protocol (version 1) and the table that encodes and decodes them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.transport.codec import pack, unpack
from livevln.core.errors import RemoteProtocolError
from livevln.core.units import ActionUnit, Kind

PROTOCOL_VERSION = 1
MAX_FRAME_BYTES = 4 * 1024 * 1024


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


@dataclass(frozen=True, slots=True)
class Error:
    """A typed error for this client only; never a traceback."""

    code: str  # bad_token | version | malformed | frame_too_large | no_episode | internal
    message: str
    round: int | None = None


Message = Hello | Reset | Infer | Welcome | Ready | Reply | Error

TYPES: dict[str, type] = {
    "hello": Hello, "reset": Reset, "infer": Infer,
    "welcome": Welcome, "ready": Ready, "reply": Reply, "error": Error,
}
NAMES = {cls: name for name, cls in TYPES.items()}


def encode(message: Any) -> bytes:
    name = NAMES.get(type(message))
    if name is None:
        raise TypeError(f"not a protocol message: {type(message).__name__}")
    return pack({"type": name, **dataclasses.asdict(message)})


def decode(data: bytes) -> Any:
    """One frame to its message; a frame that breaks the contract is a RemoteProtocolError."""
    raw = unpack(data)
    name = raw.pop("type", None)
    cls = TYPES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise RemoteProtocolError(f"unknown message type {name!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(raw) - set(fields)
    if unknown:
        raise RemoteProtocolError(f"{name}: unknown field(s) {', '.join(sorted(unknown))}")
    missing = [n for n, f in fields.items()
               if n not in raw and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise RemoteProtocolError(f"{name}: missing field(s) {', '.join(missing)}")
    try:
        return cls(**raw)
    except TypeError as exc:
        raise RemoteProtocolError(f"{name}: {exc}") from None
