"""MCAP recordings (`export --mcap`, `run --record-mcap`) read back with the mcap reader: every
channel, its schema, its message count and the file's time range, from a world episode and a
real-time run."""

from __future__ import annotations

import base64
import io
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mcap")

from helpers import null_server, poll
from mcap.reader import make_reader
from PIL import Image
from test_field import SCALE as FIELD_SCALE
from test_field import _calls, _motion_api

from livevln.cli.deploy import start_server_process
from livevln.cli.main import main
from livevln.deploy.mcap_file import McapFile
from livevln.drivers.eventlog import read_log

SCHEMAS = {
    "/livevln/rounds": "livevln.Round", "/livevln/units": "livevln.Unit",
    "/livevln/log": "foxglove.Log", "/livevln/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform", "/livevln/path": "foxglove.PosesInFrame",
    "/livevln/speed": "livevln.Velocity", "/livevln/cmd_vel": "livevln.Velocity",
    "/livevln/camera": "foxglove.CompressedImage",
}
SCALE = 0.1


def read_mcap(path: Path) -> dict[str, Any]:
    """What a reader sees: schema and count per topic, the time range (ns), the messages
    decoded (in log-time order) and the metadata records."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        channels = {ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding,
                               stats.channel_message_counts[cid])
                    for cid, ch in summary.channels.items()}
        messages: dict[str, list[tuple[int, dict[str, Any]]]] = {t: [] for t in channels}
        last = 0
        for _, channel, message in reader.iter_messages(log_time_order=True):
            assert message.log_time >= last
            last = message.log_time
            messages[channel.topic].append((message.log_time, json.loads(message.data)))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return {"channels": channels, "start": stats.message_start_time,
            "end": stats.message_end_time, "messages": messages, "metadata": metadata}


def counts(recording: dict[str, Any]) -> dict[str, int]:
    return {topic: n for topic, (_, _, n) in recording["channels"].items()}


def check_schemas(recording: dict[str, Any]) -> None:
    for topic, (schema, encoding, _) in recording["channels"].items():
        assert (schema, encoding) == (SCHEMAS[topic], "json"), topic


def lines(recording: dict[str, Any], start: str) -> list[str]:
    return [m["message"] for _, m in recording["messages"]["/livevln/log"]
            if m["message"].startswith(start)]


def test_a_world_episode_exports_with_every_channel(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]
                                                    ) -> None:
    out, file = tmp_path / "bench", tmp_path / "ep.mcap"
    assert main(["bench", "--runtimes", "blocking,livevln", "--profiles", "navida-g1",
                 "--episodes", "2", "--out", str(out)]) == 0
    assert main(["export", str(out), "--mcap", str(file), "--runtime", "livevln",
                 "--episode", "1"]) == 0
    said = capsys.readouterr().out
    doc = json.loads((out / "navida-g1.json").read_text())
    entry = doc["runtimes"]["livevln"]["episodes"][1]
    rec = read_mcap(file)
    check_schemas(rec)
    rounds, units, points = entry["rounds"], entry["units"], entry["trajectory"]
    assert counts(rec) == {
        "/livevln/rounds": len(rounds), "/livevln/units": len(units),
        "/livevln/pose": len(points), "/tf": len(points), "/livevln/path": 1,
        "/livevln/speed": len(entry["speeds"]),
        "/livevln/camera": sum(r["t_sense"] is not None for r in rounds),
        "/livevln/log": counts(rec)["/livevln/log"]}
    assert f"{sum(counts(rec).values())} messages" in said
    # Virtual time from 0 to the episode's end.
    assert rec["start"] == 0
    assert rec["end"] == pytest.approx(entry["metrics"]["t_episode"] * 1e9, abs=1e3)
    # The replayed poses are the trajectory the bench kept, timed: the last one at the last
    # moving unit's end.
    poses = rec["messages"]["/livevln/pose"]
    for (_, pose), (x, y) in zip(poses, points, strict=True):
        assert pose["pose"]["position"]["x"] == pytest.approx(x, abs=2e-3)
        assert pose["pose"]["position"]["y"] == pytest.approx(y, abs=2e-3)
    moving = [u for u in units if u[3] != "stop"]
    assert poses[-1][0] == pytest.approx(moving[-1][1] * 1e9, abs=1e3)
    assert [m["round"] for _, m in rec["messages"]["/livevln/rounds"]] == [
        r["round"] for r in rounds]
    assert [m["l_gap"] for _, m in rec["messages"]["/livevln/rounds"]] == [
        r["l_gap"] for r in rounds]
    assert len(lines(rec, "unit ")) == len(units)
    assert lines(rec, "episode ended: ") == [f"episode ended: {entry['outcome']} "
                                             f"({entry['reason']})"]
    _, frame = rec["messages"]["/livevln/camera"][0]
    image = Image.open(io.BytesIO(base64.b64decode(frame["data"])))
    assert (frame["format"], image.size) == ("jpeg", (doc["config"]["world"]["width"],
                                                      doc["config"]["world"]["height"]))
    assert json.loads(rec["metadata"]["episode livevln ep 2"]["metrics"]) == entry["metrics"]


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    proc, port = start_server_process("navida-g1", SCALE)
    try:
        yield f"ws://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_real_time_run_records_and_its_log_exports_on_the_wall_clock(
        tmp_path: Path, server: str) -> None:
    out, recorded, exported = tmp_path / "run", tmp_path / "run.mcap", tmp_path / "log.mcap"
    assert main(["run", "--server", server, "--episodes", "1", "--time-scale", str(SCALE),
                 "--out", str(out), "--quiet", "--record-mcap", str(recorded)]) == 0
    log = out / "logs" / "navida-g1_livevln_ep0.jsonl"
    assert main(["export", str(log), "--mcap", str(exported)]) == 0
    contents = read_log(log)
    assert contents.summary is not None
    t0, t_end = contents.summary["t0_unix"], contents.summary["t_end"]
    entry = json.loads((out / "navida-g1.json").read_text())["runtimes"]["livevln"][
        "episodes"][0]
    senses = sum(e.get("command") == "Sense" for e in contents.events)
    for path in (recorded, exported):
        rec = read_mcap(path)
        check_schemas(rec)
        n = counts(rec)
        assert {k: n[k] for k in ("/livevln/rounds", "/livevln/units", "/livevln/path")} == {
            "/livevln/rounds": len(contents.rounds), "/livevln/units": len(contents.units),
            "/livevln/path": 1}, path.name
        # The sim robot's units replay in its world: a pose at every primitive step.
        assert n["/livevln/pose"] == n["/tf"] == len(entry["trajectory"]), path.name
        assert n["/livevln/camera"] == senses, path.name
        # On the wall clock: from the episode's start, profile seconds times the time scale
        # (to the millisecond: 1e18 ns are not exact in a float).
        assert rec["start"] == pytest.approx(t0 * 1e9, abs=1e6), path.name
        assert rec["end"] == pytest.approx((t0 + t_end * SCALE) * 1e9, abs=1e6), path.name
        assert lines(rec, "episode ended: stopped"), path.name


def test_a_velocity_robots_recording_has_its_commands_and_ends_at_rest(
        tmp_path: Path, server: str) -> None:
    out, recorded = tmp_path / "run", tmp_path / "run.mcap"
    assert main(["run", "--server", server, "--episodes", "1", "--time-scale", str(SCALE),
                 "--motion", "continuous", "--out", str(out), "--quiet",
                 "--record-mcap", str(recorded)]) == 0
    rec = read_mcap(recorded)
    check_schemas(rec)
    assert set(rec["channels"]) == set(SCHEMAS)  # every channel there is
    commands = rec["messages"]["/livevln/cmd_vel"]
    speeds = rec["messages"]["/livevln/speed"]
    assert max(m["v"] for _, m in commands) > 0 and max(m["v"] for _, m in speeds) > 0
    assert (commands[-1][1]["v"], commands[-1][1]["omega"]) == (0.0, 0.0)  # left at rest
    # Odometry poses and sensed poses both: more poses than frames.
    assert counts(rec)["/livevln/pose"] > counts(rec)["/livevln/camera"] > 0


def test_a_run_interrupted_mid_episode_keeps_a_whole_recording(tmp_path: Path,
                                                                server: str) -> None:
    """Ctrl-C in the first of two episodes: the robot halted, the file is complete and holds
    that episode up to the interrupt, as its event log does."""
    out, recorded = tmp_path / "run", tmp_path / "run.mcap"
    log = out / "logs" / "navida-g1_livevln_ep0.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "livevln.cli.main", "run", "--server", server,
                             "--episodes", "2", "--time-scale", str(SCALE), "--out", str(out),
                             "--quiet", "--record-mcap", str(recorded)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        poll(lambda: log.read_text().count('"line": "round"') if log.exists() else 0,
             lambda n: n >= 3, 60, "three rounds in the first episode's log")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    contents = read_log(log)
    rec = read_mcap(recorded)
    check_schemas(rec)
    assert counts(rec)["/livevln/rounds"] == len(contents.rounds) >= 3
    assert counts(rec)["/livevln/units"] == len(contents.units)
    assert lines(rec, "episode ended: error (interrupted by the operator (SIGINT))")
    assert list(rec["metadata"]) == ["episode livevln ep 1/2"]  # the second never started
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".part")] == []


@pytest.fixture(scope="module")
def null_navigator() -> Iterator[str]:
    yield from null_server(FIELD_SCALE)


def test_a_real_robots_run_records_its_frames_and_its_log_exports_without_poses(
        tmp_path: Path, null_navigator: str, capsys: pytest.CaptureFixture[str]) -> None:
    """A real robot (the unit-level HTTP motion API of examples/, a camera and odometry):
    the recording has every frame sensed and the pose it carried; the event log alone, the
    rounds, units and the odometry's path."""
    out, recorded, exported = tmp_path / "run", tmp_path / "run.mcap", tmp_path / "log.mcap"
    api, url = _motion_api()
    try:
        assert main(["run", "--server", null_navigator, "--robot", "http", "--robot-url", url,
                     "--instruction", "walk down the hall", "--step-limit", "6",
                     "--time-scale", str(FIELD_SCALE), "--out", str(out), "--quiet",
                     "--record-mcap", str(recorded)]) == 0
    finally:
        _calls(api)
    log = out / "logs" / "navida-g1_livevln_ep0.jsonl"
    capsys.readouterr()
    assert main(["export", str(log), "--mcap", str(exported)]) == 0
    assert "no timed poses: a real robot's trajectory" in capsys.readouterr().out
    contents = read_log(log)
    senses = sum(e.get("command") == "Sense" for e in contents.events)
    rec, exp = read_mcap(recorded), read_mcap(exported)
    check_schemas(rec)
    check_schemas(exp)
    n = counts(rec)
    assert n["/livevln/camera"] == n["/livevln/pose"] == senses > 0
    assert "/livevln/cmd_vel" not in n  # a unit-level robot takes no velocity commands
    assert set(counts(exp)) == {"/livevln/rounds", "/livevln/units", "/livevln/log",
                                "/livevln/path"}
    for name in ("/livevln/rounds", "/livevln/units"):
        assert counts(exp)[name] == n[name]
    for recording in (rec, exp):
        assert lines(recording, "episode ended: step_limit")
        assert recording["start"] == pytest.approx(contents.summary["t0_unix"] * 1e9, abs=1e6)


def test_export_refuses_bad_input_and_writes_nothing(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    out = tmp_path / "bench"
    assert main(["bench", "--runtimes", "livevln", "--profiles", "navida-g1", "--episodes",
                 "1", "--out", str(out)]) == 0
    capsys.readouterr()
    file = tmp_path / "ep.mcap"
    assert main(["export", str(tmp_path / "nothing"), "--mcap", str(file)]) == 2
    assert "no such run folder or event log" in capsys.readouterr().err
    assert main(["export", str(out), "--mcap", str(file), "--runtime", "blocking"]) == 2
    assert "--runtime blocking: the run has livevln" in capsys.readouterr().err
    assert main(["export", str(out), "--mcap", str(file), "--episode", "3"]) == 2
    assert "--episode must be one of livevln's episodes (0), got 3" in capsys.readouterr().err
    binary = tmp_path / "frame.jpg"
    binary.write_bytes(b"\xff\xd8\xff\xe0 not text")
    assert main(["export", str(binary), "--mcap", str(file)]) == 2
    assert "is not a livevln event log" in capsys.readouterr().err
    binary.unlink()
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    assert main(["export", str(out), "--mcap", str(notes)]) == 2
    assert "exists and is not an MCAP file" in capsys.readouterr().err
    assert notes.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench", "notes.txt"]
    # Without the mcap package: the extra to install, in one line.
    code = ("import sys; sys.modules['mcap'] = None; from livevln.cli.main import main; "
            f"sys.exit(main(['export', {str(out)!r}, '--mcap', {str(file)!r}]))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "livevln: error: livevln export --mcap needs the mcap package, which is not "
        "installed: pip install '.[mcap]' in a livevln checkout"]
    assert not file.exists()


def test_a_recording_cut_by_an_error_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    with pytest.raises(RuntimeError), McapFile(path) as mcap:
        mcap.log("/livevln/log", 1.0, "info", "half-way")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []
