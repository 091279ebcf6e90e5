"""One episode as a recording: its rounds and units as timeline events, the robot's poses,
speeds and commanded velocities, and its camera frames, written to an ``McapFile``."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from livevln.adapters.robots.recorder import Recording
from livevln.core.units import ActionUnit, Kind
from livevln.deploy.mcap_file import McapFile
from livevln.drivers.eventlog import LogContents

PAUSE_S = 0.5
"""A handoff gap longer than this is a pause (N_pause's threshold, docs/metrics.md)."""

TOPICS = {
    "rounds": "/livevln/rounds", "units": "/livevln/units", "log": "/livevln/log",
    "pose": "/livevln/pose", "tf": "/tf", "path": "/livevln/path",
    "speed": "/livevln/speed", "cmd_vel": "/livevln/cmd_vel", "camera": "/livevln/camera",
}
"""Where each part of an episode goes: rounds and units (livevln.Round, livevln.Unit, one
message each), the timeline's lines (foxglove.Log), the pose (foxglove.PoseInFrame and the
world -> base_link foxglove.FrameTransform on /tf), the path driven (foxglove.PosesInFrame,
one message), measured and commanded velocity (livevln.Velocity) and the camera
(foxglove.CompressedImage)."""

Sample = tuple[float, float, float]  # (t, v, omega)


@dataclass(slots=True)
class Tape:
    """What one episode's recording holds; times are the episode's (profile seconds from its
    start, as in its event log and bench entry)."""

    label: str  # "livevln ep 1", the timeline's name for the episode
    rounds: list[dict[str, Any]] = field(default_factory=list)  # the final round records
    units: list[dict[str, Any]] = field(default_factory=list)  # UnitRecord.to_dict()'s keys
    notes: list[tuple[float, str, str]] = field(default_factory=list)  # (t, level, text)
    poses: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, x, y, yaw
    speeds: list[Sample] = field(default_factory=list)  # measured
    commands: list[Sample] = field(default_factory=list)  # commanded
    frames: list[tuple[float, bytes]] = field(default_factory=list)  # (t, JPEG)
    path: list[tuple[float, float, float]] = field(default_factory=list)  # x, y, yaw
    meta: dict[str, Any] = field(default_factory=dict)  # the metadata record

    @property
    def t_end(self) -> float:
        """The last time anything in the tape happened."""
        times = [0.0, *(t for t, _, _ in self.notes), *(p[0] for p in self.poses),
                 *(s[0] for s in self.speeds), *(s[0] for s in self.commands),
                 *(t for t, _ in self.frames),
                 *(u["t_done"] for u in self.units if u.get("t_done") is not None)]
        return max(times)


def tape_from_log(contents: LogContents, label: str) -> Tape:
    """The tape of an event log: its rounds, units, halts and end (no poses: a log has none)."""
    tape = Tape(label, rounds=sorted(contents.rounds, key=lambda r: int(r["round"])),
                units=sorted(contents.units, key=lambda u: int(u["seq"])),
                meta=dict(contents.meta))
    for line in contents.events:
        command = line.get("command")
        if command == "Halt":
            tape.notes.append((float(line["t"]), "warning", f"halt: {line.get('reason', '')}"))
        elif command == "End":
            outcome = line.get("outcome", "")
            tape.notes.append((float(line["t"]), "error" if outcome == "error" else "info",
                               f"episode ended: {outcome} ({line.get('reason', '')})"))
    if contents.summary is not None:
        tape.meta.update({k: v for k, v in contents.summary.items() if k != "metrics"})
        tape.meta["metrics"] = contents.summary.get("metrics", {})
    if contents.truncated:
        tape.notes.append((tape.t_end, "error", "the event log ends in a cut line"))
    return tape


def units_from_rows(rows: Iterable[list[Any]]) -> list[dict[str, Any]]:
    """A bench entry's compact unit rows [t_issue, t_done, role, kind, steps] as unit records
    (no source round or observation time: the rows do not keep them)."""
    units = []
    for seq, (t_issue, t_done, role, kind, steps) in enumerate(rows):
        unit = ActionUnit(Kind(kind), int(steps))
        units.append({"seq": seq, "unit": str(unit), "kind": kind, "steps": int(steps),
                      "role": role, "source_round": None, "t_issue": t_issue, "t_obs": None,
                      "t_done": t_done})
    return units


def timed_points(units: list[dict[str, Any]], points: list[Any]) -> list[tuple[float, int]]:
    """When the robot reached each point of a trajectory kept one point a primitive step
    (the start, then one after each step of each unit in order; a STOP moves nothing and
    adds none): (time, index) pairs, the steps of a unit spread evenly over its execution.
    Empty when the counts disagree."""
    times: list[tuple[float, int]] = [(0.0, 0)]
    for u in units:
        n = 0 if u["kind"] == Kind.STOP.value else int(u["steps"])
        t0 = float(u["t_issue"])
        t1 = float(u["t_done"]) if u.get("t_done") is not None else t0
        for i in range(n):
            times.append((t0 + (t1 - t0) * (i + 1) / n, len(times)))
    return times if len(times) == len(points) else []


def write_tape(out: McapFile, tape: Tape, t0: float = 0.0, scale: float = 1.0) -> None:
    """Every part of ``tape`` into ``out``: an episode time t is logged at ``t0 + t *
    scale``, ``t0`` the episode's start in seconds since 1970 (0 for virtual time) and
    ``scale`` a real-time run's time scale (wall seconds per profile second), so that a
    recording is on the wall clock; the messages' own fields keep the episode's times."""
    def at(t: float) -> float:
        return t0 + t * scale

    _rounds(out, tape, at)
    _units(out, tape, at)
    for t, level, text in tape.notes:
        out.log(TOPICS["log"], at(t), level, text, tape.label)
    for t, x, y, yaw in tape.poses:
        out.pose(TOPICS["pose"], at(t), x, y, yaw)
        out.transform(TOPICS["tf"], at(t), x, y, yaw)
    if tape.path:
        out.path(TOPICS["path"], at(tape.t_end), tape.path)
    for topic, samples in (("speed", tape.speeds), ("cmd_vel", tape.commands)):
        for t, v, omega in samples:
            out.message(TOPICS[topic], "livevln.Velocity", at(t), {"v": v, "omega": omega})
    for t, jpeg in tape.frames:
        out.image(TOPICS["camera"], at(t), jpeg)
    if tape.meta:
        out.metadata(f"episode {tape.label}", {"t0": t0, "scale": scale, **tape.meta})


def _rounds(out: McapFile, tape: Tape, at: Callable[[float], float]) -> None:
    """A round's record at its reply (at its request if none came), and its lines: sensed,
    answered, handed off (a warning when the gap was a pause)."""
    for r in tape.rounds:
        n = r["round"]
        times = [r[k] for k in ("t_recv", "t_send", "t_sense", "t_empty")
                 if r.get(k) is not None]
        out.message(TOPICS["rounds"], "livevln.Round", at(float(times[0]) if times else 0.0),
                    r)
        if r.get("t_sense") is not None:
            out.log(TOPICS["log"], at(r["t_sense"]), "debug",
                    f"round {n}: sensed, {r.get('pending', 0)} unit(s) pending", tape.label)
        if r.get("t_recv") is not None and r.get("applied", True):
            out.log(TOPICS["log"], at(r["t_recv"]), "info",
                    f"round {n}: reply after {r.get('l_infer') or 0.0:.2f} s: "
                    f"{r.get('n_units', 0)} unit(s), guard {r.get('guard', 0)}, "
                    f"tail {r.get('tail', 0)}", tape.label)
        elif r.get("t_send") is not None:
            why = "failed" if r.get("failed") else "not applied"
            out.log(TOPICS["log"], at(r.get("t_recv") or r["t_send"]), "warning",
                    f"round {n}: reply {why}", tape.label)
        if r.get("t_issue") is not None and r.get("l_gap") is not None:
            gap = float(r["l_gap"])
            out.log(TOPICS["log"], at(r["t_issue"]), "warning" if gap > PAUSE_S else "info",
                    f"round {n}: handoff after a {gap:.2f} s gap"
                    + (" (a pause)" if gap > PAUSE_S else ""), tape.label)


def _units(out: McapFile, tape: Tape, at: Callable[[float], float]) -> None:
    for u in tape.units:
        t_issue, t_done = u["t_issue"], u.get("t_done")
        duration = None if t_done is None else t_done - t_issue
        out.message(TOPICS["units"], "livevln.Unit", at(t_issue),
                    {**u, "duration_s": duration})
        source = "" if u.get("source_round") is None else f" of round {u['source_round']}"
        out.log(TOPICS["log"], at(t_issue), "warning" if u["role"] == "backup" else "info",
                f"unit {u['seq']}: {u['unit']} ({u['role']}{source})", tape.label)


def add_recording(tape: Tape, recording: Recording, t0: float, time_scale: float) -> None:
    """What the recording wrappers saw (monotonic clock, ``t0`` the driver's time 0) into
    ``tape``, in the episode's profile seconds; camera frames JPEG-encoded."""
    def at(t: float) -> float:
        return (t - t0) / time_scale

    with recording.lock:
        poses = sorted(recording.poses)
        frames = list(recording.frames)
        speeds, commands = list(recording.speeds), list(recording.commands)
    tape.poses = [(at(t), x, y, yaw) for t, x, y, yaw in poses]
    tape.path = [(x, y, yaw) for _, x, y, yaw in tape.poses]
    tape.speeds = [(at(t), v, w) for t, v, w in speeds]
    tape.commands = [(at(t), v, w) for t, v, w in commands]
    if frames:
        from livevln.adapters.transport.codec import jpeg_encode

        tape.frames = [(at(t), jpeg_encode(rgb)) for t, rgb in frames]
