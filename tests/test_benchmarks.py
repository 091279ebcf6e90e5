"""Every script in benchmarks/ runs: its ``--quick`` mode (the same code paths at tiny sizes:
real servers on loopback, the real world, a real DDS node) as a subprocess of this venv's
Python, exiting 0 and printing what it exists to print, with its figures finite and positive.

The whole module takes about 75 s on two loaded cores, most of it batching.py (torch in two
``serve`` processes), ray_serve.py (Ray Serve's start) and hostile_clients.py (eight scenarios,
each with its own server process).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
HELPERS = {"procstat"}  # modules the scripts import, not scripts
SCRIPTS = ("batching", "calibration", "deploy_overhead", "fuzz_wire", "hostile_clients",
           "motion_modes", "peer_traces", "profile_family", "ray_serve", "record_hashes",
           "ros2_latency", "sim_speed", "soak")
NUMBER = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?|nan|inf)"


def quick(script: str, *options: str, timeout: float = 240.0) -> str:
    """``python benchmarks/SCRIPT.py --quick OPTIONS``: its stdout, once it exited 0."""
    proc = subprocess.run([sys.executable, str(BENCHMARKS / f"{script}.py"), "--quick", *options],
                          capture_output=True, text=True, timeout=timeout,
                          cwd=BENCHMARKS.parent, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 0, (f"{script} --quick exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-4000:]}\nstderr:\n"
                                  f"{proc.stderr[-4000:]}")
    return proc.stdout


def numbers(pattern: str, text: str) -> list[float]:
    """The groups of the first match of ``pattern`` (NUMBER where a figure stands) as floats."""
    found = re.search(pattern, text)
    assert found, f"no line matches {pattern!r} in:\n{text[-3000:]}"
    return [float(g) for g in found.groups()]


def positive(*values: float) -> None:
    assert all(math.isfinite(v) and v > 0 for v in values), values


def test_every_script_has_a_quick_test_here() -> None:
    present = {p.stem for p in BENCHMARKS.glob("*.py")} - HELPERS
    assert present == set(SCRIPTS), "a benchmark without a --quick test here, or a stale name"
    tested = {name[len("test_"):-len("_quick")] for name in globals()
              if name.startswith("test_") and name.endswith("_quick")}
    assert tested == set(SCRIPTS)


def test_batching_quick() -> None:
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    out = quick("batching")
    assert "| sessions | server | requests/s |" in out
    for sessions in (1, 2, 4, 8):
        for server in ("unbatched", "batched"):
            rate, p50, p99, batch = numbers(
                rf"\| {sessions} \| {server} \| {NUMBER} \| {NUMBER} \| {NUMBER} \| {NUMBER} \|",
                out)
            positive(rate, p50, p99, batch)
    assert "PASS  the batched answers are the unbatched ones" in out
    assert "PASS  no request failed (0 did)" in out and "FAIL" not in out
    assert "not judged with --quick" in out  # the throughput ratio of a few requests


def test_calibration_quick() -> None:
    out = quick("calibration")
    for profile, predicted in (("navida-g1", "livevln"), ("streamvln-g1", "livevln-fixed")):
        assert f"## {profile} (3 simulated episodes, seed 0)" in out
        for mode in ("discrete", "continuous"):
            n_round, t_execution = numbers(
                rf"\| predicted, {mode} \| {predicted} \| {NUMBER} \([-+]\d+%\) \| {NUMBER} ",
                out[out.index(f"## {profile}"):])
            positive(n_round, t_execution)


def test_deploy_overhead_quick() -> None:
    out = quick("deploy_overhead")
    (rounds, boundaries, p50, p99) = numbers(
        rf"over {NUMBER} rounds; physical gap between units over {NUMBER} boundaries: "
        rf"p50 {NUMBER} ms, p99 {NUMBER} ms", out)
    positive(rounds, boundaries, p50, p99)
    assert p50 < 40.0  # the handoff takes far less than a 40 ms unit
    positive(*numbers(rf"client round trip +{NUMBER} / +{NUMBER}", out))
    positive(*numbers(rf"navigator \(JPEG decode only\) +{NUMBER} / +{NUMBER}", out))
    one = numbers(rf"1 session : p50 {NUMBER}, p99 {NUMBER}, {NUMBER} requests/s", out)
    eight = numbers(rf"8 sessions: p50 {NUMBER}, p99 {NUMBER}, {NUMBER} requests/s in all "
                    rf"\({NUMBER}x one session\)", out)
    positive(*one, *eight)


def test_fuzz_wire_quick() -> None:
    pytest.importorskip("hypothesis")
    out = quick("fuzz_wire")
    frames, through_server = numbers(rf"{NUMBER} frames in .*?, {NUMBER} through the server", out)
    positive(frames, through_server)
    assert "decoded (server limits): " in out and "refused" in out


def test_hostile_clients_quick() -> None:
    out = quick("hostile_clients")
    for scenario in ("hostile", "guess", "seed", "token-type", "delay", "sessions", "fds",
                     "sigterm", "tls-idle", "pipeline", "jpeg", "hellos"):
        assert re.search(rf"^{scenario} +PASS ", out, re.M), scenario
    assert "12/12 scenarios passed" in out and "FAILED" not in out
    positive(*numbers(rf"guess +PASS +{NUMBER} tries/s", out))


def test_motion_modes_quick() -> None:
    pytest.importorskip("mujoco")
    out = quick("motion_modes")
    for profile in ("navida-g1", "streamvln-g1"):
        assert f"## {profile}: 2 episodes per runtime and mode, units base (simulated)" in out
    for runtime in ("blocking", "livevln", "livevln-fixed", "rtc-freeze"):
        positive(*numbers(rf"\| {runtime} \| {NUMBER} / {NUMBER} \|", out))  # t_execution
    episodes, seconds = numbers(rf"\n{NUMBER} episodes in {NUMBER} s", out)
    assert episodes == 32
    positive(seconds)


def test_profile_family_quick() -> None:
    out = quick("profile_family")
    assert "## held-out members 1-1 of the family" in out
    for runtime in ("livevln", "rtc-freeze", "livevln-adaptive"):
        wait, removable, staleness = numbers(
            rf"\| family-01-bimodal-navida \| {runtime} \| {NUMBER} \| {NUMBER} \| {NUMBER} \|",
            out)
        assert 0 <= removable <= wait  # the removable part is a part of the after-boot wait
        positive(staleness)
    assert "- livevln-adaptive: goal as written on" in out


def test_profile_family_members_differ_and_are_reproducible() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("profile_family",
                                                  BENCHMARKS / "profile_family.py")
    assert spec is not None and spec.loader is not None
    family = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(family)
    members = [family.member(i) for i in range(12)]
    assert len({m.name for m in members}) == 12
    assert members[3] == family.member(3)  # the same member on every call
    kinds = {m.name.split("-")[2] for m in members}
    assert kinds == {"heavy", "bimodal", "slow", "drifting", "bursty", "outage"}
    # every member keeps its robot: the paper profile's motion and handoff dead time
    assert all(m.motion is not None and m.motion.handoff_s == 0.10 for m in members)


def test_ray_serve_quick() -> None:
    pytest.importorskip("ray.serve")
    out = quick("ray_serve")
    positive(*numbers(rf"Ray Serve start-up \(a local Ray instance, 2 replicas\): {NUMBER} s", out))
    for sessions in (1, 2):
        for frame in ("pose", "rgb 640x480"):
            for server in ("direct", "Ray Serve"):
                positive(*numbers(rf"\| {sessions} \| {frame} \| {server} \| {NUMBER} \| "
                                  rf"{NUMBER} \| {NUMBER} \|", out))
    assert "PASS  no request failed (0 did)" in out


def test_ros2_latency_quick() -> None:
    pytest.importorskip("cyclonedds")
    # A domain of its own: tests/test_ros2.py takes ids up to 219, the script's default 150-199.
    out = quick("ros2_latency", "--domain-id", str(220 + os.getpid() % 13))
    assert "7 units (forward turn_left" in out
    twists, per_second = numbers(rf"1. commands on the wire: {NUMBER} Twists seen by the "
                                 rf"subscriber .*?: {NUMBER} per wall second", out)
    positive(twists, per_second)
    units = numbers(rf"2. issue -> first non-zero Twist, {NUMBER} units", out)
    assert units == [7.0]
    positive(*numbers(rf"on the wire \(subscriber\) +p50 +{NUMBER}, p99 +{NUMBER}, "
                      rf"max +{NUMBER}", out))
    positive(*numbers(rf"3. odometry reaching the adapter: {NUMBER} samples per wall second", out))


def test_record_hashes_quick(tmp_path: Path) -> None:
    """Two runs decide the same (every run's hash equal), and a changed run is named."""
    pytest.importorskip("mujoco")
    import json

    saved = tmp_path / "hashes.json"
    out = quick("record_hashes", "--save", str(saved))
    (runs,) = numbers(rf"{NUMBER} runs, combined sha256 [0-9a-f]{{64}}", out)
    doc = json.loads(saved.read_text())
    assert len(doc["hashes"]) == runs > 100 and any(k.startswith("world/") for k in doc["hashes"])
    key = "timing/navida-g1/livevln"
    doc["hashes"][key] = "0" * 64
    # A run saved under a runtime's old name is compared under its new one; a runtime added
    # since is new, not changed.
    hashes = doc["hashes"]
    hashes["timing/spiky/lerobot-rtc"] = hashes.pop("timing/spiky/lerobot-rtc-adapted")
    del hashes["world/navida-g1/lerobot-async-literal"]
    saved.write_text(json.dumps(doc))
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "record_hashes.py"), "--quick",
                           "--check", str(saved)], capture_output=True, text=True, timeout=240,
                          cwd=BENCHMARKS.parent)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert f"changed: {key}\n" in proc.stdout
    assert "new: world/navida-g1/lerobot-async-literal\n" in proc.stdout
    assert "spiky/lerobot-rtc" not in proc.stdout
    assert f"{runs - 2:g} of {runs - 1:g} saved runs identical" in proc.stdout


def test_peer_traces_quick() -> None:
    """The four LeRobot peers tick by tick, and their counts over the ticks."""
    out = quick("peer_traces")
    assert out.startswith("| tick | lerobot-async-literal | lerobot-async-adapted |")
    for name in ("lerobot-async-literal", "lerobot-async-adapted", "lerobot-rtc-literal",
                 "lerobot-rtc-adapted"):
        inferences, units, standing = numbers(
            rf"{name} +{NUMBER} inferences, +{NUMBER} units run, +{NUMBER} ticks standing", out)
        positive(inferences, units)
        assert units + standing == 40
    merges = numbers(rf"lerobot-rtc-literal .* {NUMBER} of {NUMBER} merges", out)
    assert 0 < merges[0] <= merges[1]


def test_sim_speed_quick() -> None:
    pytest.importorskip("mujoco")
    out = quick("sim_speed")
    positive(*numbers(rf"generate \+ compile \+ occupancy grid {NUMBER} ms, geodesic field "
                      rf"{NUMBER} ms", out))
    positive(*numbers(rf"no rendering +{NUMBER}", out))
    for mode in ("rgb 640x480", "rgbd 640x480", "rgb 128x128", "rgbd 128x128"):
        positive(*numbers(rf"{mode} every step +{NUMBER}", out))


def test_soak_quick() -> None:
    pytest.importorskip("mujoco")
    out = quick("soak")
    assert "soak: 2 sessions x livevln on 2 episodes" in out
    episodes, requests, p50 = numbers(
        rf"episodes: {NUMBER} \{{.*?\}}, .*?; {NUMBER} requests, round trip p50 {NUMBER} ms", out)
    positive(episodes, requests, p50)
    assert "server log: " in out and " 0 tracebacks" in out
    assert "verdict: PASS: " in out and "not judged with --quick" in out
