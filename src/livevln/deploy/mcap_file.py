"""An MCAP file in JSON-encoded channels whose schemas Foxglove renders without configuration
(``foxglove.PoseInFrame``, ``foxglove.FrameTransform``, ``foxglove.CompressedImage``,
``foxglove.Log``, ``foxglove.PosesInFrame``) and livevln's own JSON-schema channels (rounds,
units, velocities). Needs the ``mcap`` package (the ``[mcap]`` extra), imported when a file is
opened."""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from livevln.core.errors import ConfigError

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera"

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
_VECTOR3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUATERNION = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VECTOR3, "orientation": _QUATERNION}}


def _object(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": properties}


def _numbers(*names: str) -> dict[str, Any]:
    return {name: {"type": "number"} for name in names}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": _object(
        "foxglove.PoseInFrame", "A timestamped pose in a named frame",
        {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}),
    "foxglove.PosesInFrame": _object(
        "foxglove.PosesInFrame", "An array of timestamped poses in a named frame",
        {"timestamp": _TIME, "frame_id": {"type": "string"},
         "poses": {"type": "array", "items": _POSE}}),
    "foxglove.FrameTransform": _object(
        "foxglove.FrameTransform", "A transform between two reference frames",
        {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
         "child_frame_id": {"type": "string"}, "translation": _VECTOR3,
         "rotation": _QUATERNION}),
    "foxglove.CompressedImage": _object(
        "foxglove.CompressedImage", "A compressed image",
        {"timestamp": _TIME, "frame_id": {"type": "string"},
         "data": {"type": "string", "contentEncoding": "base64"},
         "format": {"type": "string"}}),
    "foxglove.Log": _object(
        "foxglove.Log", "A log message",
        {"timestamp": _TIME,
         "level": {"type": "integer", "minimum": 0, "maximum": 5,
                   "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
         "message": {"type": "string"}, "name": {"type": "string"},
         "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
    "livevln.Round": _object(
        "livevln.Round", "One inference round of the runtime, final (docs/metrics.md): "
        "its five client timestamps (profile seconds from the episode start), derived "
        "latencies and how its reply was applied",
        {"timestamp": _TIME, "round": {"type": "integer"}, "pending": {"type": "integer"},
         "n_units": {"type": "integer"}, "guard": {"type": "integer"},
         "tail": {"type": "integer"},
         **_numbers("t_sense", "t_send", "t_recv", "t_empty", "t_issue", "t_done", "psi",
                    "l_infer", "l_gap", "l_exec", "l_total")}),
    "livevln.Unit": _object(
        "livevln.Unit", "One issued action unit: what it was, its role (guard, tail, "
        "backup), the round it came from, when it ran",
        {"timestamp": _TIME, "seq": {"type": "integer"}, "unit": {"type": "string"},
         "kind": {"type": "string"}, "steps": {"type": "integer"},
         "role": {"type": "string"}, "source_round": {"type": "integer"},
         **_numbers("t_issue", "t_done", "t_obs", "duration_s")}),
    "livevln.Velocity": _object(
        "livevln.Velocity", "A planar velocity: v forward (m/s), omega counter-clockwise "
        "(rad/s)", {"timestamp": _TIME, **_numbers("v", "omega")}),
}
"""Every schema a livevln recording uses, by name (JSON Schema, the ``jsonschema`` encoding)."""

LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}
"""foxglove.Log's levels by name."""


def stamp(t_s: float) -> dict[str, int]:
    """A foxglove time ({sec, nsec}) from seconds since 1970 (0 and above)."""
    ns = to_ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def to_ns(t_s: float) -> int:
    if not math.isfinite(t_s):
        raise ConfigError(f"a recording time must be finite, got {t_s}")
    return max(0, round(t_s * 1e9))


def quaternion(yaw: float) -> dict[str, float]:
    """The rotation by ``yaw`` (radians) about z, as foxglove's x, y, z, w."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _pose(x: float, y: float, yaw: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": quaternion(yaw)}


def _file_mode() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


class McapFile:
    """An MCAP file being written: ``message`` appends to a topic (its channel and schema
    registered on first use); the file appears at ``path`` (``destination``) only when it is
    closed without an error (written beside it and renamed): a run killed half-way leaves no
    half file.
    Times are seconds since 1970: a recording of virtual time starts at 0."""

    def __init__(self, path: Path) -> None:
        try:
            from mcap.writer import CompressionType, Writer
        except ModuleNotFoundError as exc:
            from livevln.adapters.extras import missing_extra

            raise missing_extra(exc.name or "mcap", "an MCAP recording") from None
        if path.is_dir():
            raise ConfigError(f"{path} is a folder: give the MCAP file's name (e.g. "
                              "episode.mcap)")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.destination = path
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
        os.fchmod(fd, _file_mode())  # what open() would have made (mkstemp makes 0600)
        self._tmp = Path(tmp)
        self._fh: IO[bytes] = os.fdopen(fd, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="livevln")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}  # messages written per topic

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()

    def message(self, topic: str, schema: str, t_s: float, payload: dict[str, Any]) -> None:
        """``payload`` on ``topic`` at ``t_s``, stamped with its time (``timestamp``)."""
        channel = self._channel(topic, schema)
        ns = to_ns(t_s)
        data = json.dumps({"timestamp": stamp(t_s),
                           **{k: _finite(v) for k, v in payload.items()}},
                          separators=(",", ":")).encode()
        sequence = self._sequence.get(topic, 0)
        self._writer.add_message(channel, log_time=ns, data=data, publish_time=ns,
                                 sequence=sequence)
        self._sequence[topic] = sequence + 1
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def pose(self, topic: str, t_s: float, x: float, y: float, yaw: float) -> None:
        """The robot's pose in the world frame (``foxglove.PoseInFrame``)."""
        self.message(topic, "foxglove.PoseInFrame", t_s,
                     {"frame_id": WORLD_FRAME, "pose": _pose(x, y, yaw)})

    def transform(self, topic: str, t_s: float, x: float, y: float, yaw: float) -> None:
        """world -> base_link (``foxglove.FrameTransform``): the 3D panel follows the robot."""
        self.message(topic, "foxglove.FrameTransform", t_s,
                     {"parent_frame_id": WORLD_FRAME, "child_frame_id": BASE_FRAME,
                      "translation": {"x": x, "y": y, "z": 0.0}, "rotation": quaternion(yaw)})

    def path(self, topic: str, t_s: float, points: list[tuple[float, float, float]]) -> None:
        """A whole path of (x, y, yaw) points (``foxglove.PosesInFrame``)."""
        self.message(topic, "foxglove.PosesInFrame", t_s,
                     {"frame_id": WORLD_FRAME, "poses": [_pose(*p) for p in points]})

    def image(self, topic: str, t_s: float, jpeg: bytes) -> None:
        """A camera frame (``foxglove.CompressedImage``, JPEG)."""
        self.message(topic, "foxglove.CompressedImage", t_s,
                     {"frame_id": CAMERA_FRAME, "format": "jpeg",
                      "data": base64.b64encode(jpeg).decode("ascii")})

    def log(self, topic: str, t_s: float, level: str, text: str, name: str = "livevln"
            ) -> None:
        """A line of the timeline (``foxglove.Log``; ``level`` one of ``LEVELS``)."""
        self.message(topic, "foxglove.Log", t_s,
                     {"level": LEVELS[level], "message": text, "name": name, "file": "",
                      "line": 0})

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record: string values (others as JSON)."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v)
                                         for k, v in values.items()})

    def close(self) -> None:
        """Finish the file and move it to its destination."""
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._fh.close()
        os.replace(self._tmp, self.destination)

    def discard(self) -> None:
        """Drop what was written: no file at the destination."""
        with contextlib.suppress(OSError):
            self._fh.close()
        with contextlib.suppress(OSError):
            self._tmp.unlink()

    def _channel(self, topic: str, schema: str) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if schema not in self._schemas:
            self._schemas[schema] = self._writer.register_schema(
                name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode())
        channel = self._writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=self._schemas[schema])
        self._channels[topic] = channel
        return channel
