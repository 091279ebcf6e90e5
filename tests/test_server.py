"""The navigator server on loopback: handshake, limits, bad clients, and faults mid-episode."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("mujoco")

from websockets.sync.client import connect

import livevln.eval.served  # noqa: F401  (registers the oracle with build_factory)
from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.navigators.served import build_factory
from livevln.adapters.timemodel import load_profile
from livevln.adapters.transport.codec import pack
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
)
from livevln.adapters.transport.server import (
    NavigatorServer,
    ServerConfig,
    ServerThread,
)
from livevln.cli.deploy import start_server_process
from livevln.eval.realtime import RunConfig, check_logs, run_realtime
from livevln.world.episodes import load_episodes, to_vlnce

EPISODE = load_episodes("val_unseen")[0]
RESET = Reset(instruction=EPISODE.instruction, episode=to_vlnce([EPISODE])["episodes"][0])
INFER = Infer(round=0, t=0.0, frame={"pose": [EPISODE.start.x, EPISODE.start.y,
                                              EPISODE.start.yaw]})


@pytest.fixture(scope="module")
def server():
    preset, factory = build_factory("oracle", "navida")
    # Every client here comes from 127.0.0.1: no backoff after the wrong tokens tried on
    # purpose (the backoff has its own tests in test_hardening.py).
    srv = NavigatorServer(ServerConfig("oracle", preset, factory, port=0, token="t0k",
                                       max_frame_bytes=64 * 1024, auth_backoff_s=0.0))
    with ServerThread(srv) as running:
        yield running


def _session(url: str, token: str = "t0k"):
    ws = connect(url, open_timeout=5).__enter__()
    ws.send(encode(Hello(token=token)))
    return ws, decode(ws.recv(timeout=5))


def test_healthz_and_handshake(server: ServerThread) -> None:
    port = server.server.bound_port
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as reply:
        assert reply.status == 200 and reply.headers["Content-Type"] == "application/json"
        health = json.loads(reply.read())
    assert (health["ok"], health["navigator"], health["sessions"]) == (True, "oracle", 0)
    ws, welcome = _session(server.url)
    assert isinstance(welcome, Welcome)
    assert (welcome.navigator, welcome.grammar, welcome.horizon) == ("oracle", "navida", 3)
    assert welcome.max_frame_bytes == 64 * 1024 and welcome.protocol_version == 2
    ws.send(encode(RESET))
    assert isinstance(decode(ws.recv(timeout=10)), Ready)
    ws.send(encode(INFER))
    reply = decode(ws.recv(timeout=10))
    assert isinstance(reply, Reply) and reply.round == 0 and reply.units
    assert reply.timing["server_s"] >= reply.timing["model_s"] > 0
    ws.close()


def test_bad_clients_get_an_error_and_others_keep_being_served(server: ServerThread) -> None:
    good, _ = _session(server.url)
    good.send(encode(RESET))
    assert isinstance(decode(good.recv(timeout=10)), Ready)

    bad, answer = _session(server.url, token="wrong")
    assert isinstance(answer, Error) and answer.code == "bad_token"
    bad.close()

    good.send(b"\x93\x01\x02")  # a msgpack array, not a map
    err = decode(good.recv(timeout=5))
    assert isinstance(err, Error) and err.code == "malformed" and "Traceback" not in err.message
    good.send("hello as text")
    assert decode(good.recv(timeout=5)).code == "malformed"
    good.send(pack({"type": "infer", "round": 1, "t": 0.0,
                    "frame": {"pose": [0, 0, 0], "pad": b"x" * 100_000}}))
    err = decode(good.recv(timeout=5))
    assert err.code == "frame_too_large" and "65536" in err.message
    good.send(encode(Infer(round="two", t=0.0, frame={})))  # type: ignore[arg-type]
    assert decode(good.recv(timeout=5)).code == "malformed"
    # Still served after all that, on the same connection.
    good.send(encode(INFER))
    assert isinstance(decode(good.recv(timeout=10)), Reply)
    good.close()


def test_infer_before_reset_and_a_bad_episode(server: ServerThread) -> None:
    ws, _ = _session(server.url)
    ws.send(encode(INFER))
    assert decode(ws.recv(timeout=5)).code == "no_episode"
    ws.send(encode(Reset(episode={"episode_id": "x"})))
    err = decode(ws.recv(timeout=10))
    assert err.code == "bad_episode" and "field" in err.message
    ws.close()
    with pytest.raises(ServerError, match="bad_token"):
        RemoteNavigator(RemoteConfig(server.url, token="nope")).connect()


def _run(url: str, out: Path, runtime: str = "livevln", timeout_s: float = 5.0,
         scale: float = 0.1, reconnect_s: float = 0.0) -> dict:
    config = RunConfig(server=url, runtimes=(runtime,), profile=load_profile("navida-g1"),
                       episodes=(EPISODE,), time_scale=scale, out=out,
                       request_timeout_s=timeout_s, reconnect_s=reconnect_s)
    return run_realtime(config)


def test_server_killed_and_restarted_mid_episode(tmp_path: Path) -> None:
    proc, port = start_server_process("navida-g1", 0.1)
    result: dict = {}

    def client() -> None:
        result["doc"] = _run(f"ws://127.0.0.1:{port}", tmp_path, timeout_s=6.0)

    thread = threading.Thread(target=client)
    thread.start()
    time.sleep(1.2)
    proc.kill()
    proc.wait()
    time.sleep(0.8)
    proc2, _ = start_server_process("navida-g1", 0.1, port=port)
    try:
        thread.join(timeout=120)
    finally:
        proc2.terminate()
        proc2.wait(timeout=10)
    entry = result["doc"]["runtimes"]["livevln"]["episodes"][0]
    assert entry["outcome"] == "stopped"  # resumed after the restart
    assert entry["reconnects"] >= 1
    failed = [r for r in entry["rounds"] if r["failed"]]
    assert failed and "connection lost" in failed[0]["failed"]
    log = tmp_path / "logs" / "navida-g1_livevln_ep0.jsonl"
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert (tmp_path / "logs" / "navida-g1_livevln_ep0.summary.json").exists()
    assert sorted(x["round"] for x in lines if x["line"] == "round") == [
        r["round"] for r in entry["rounds"]]  # no round lost from the log
    # Each line is final: the record the client kept says the same.
    logged = {x["round"]: {k: v for k, v in x.items() if k != "line"}
              for x in lines if x["line"] == "round"}
    assert [logged[r["round"]] for r in entry["rounds"]] == entry["rounds"]
    assert check_logs(tmp_path, result["doc"]) == {
        "round_lines": len(entry["rounds"]), "stale_round_lines": 0, "episodes": 1,
        "metrics_equal": 1}


def _commands(out: Path) -> list[dict]:
    log = (out / "logs" / "navida-g1_livevln_ep0.jsonl").read_text().splitlines()
    return [json.loads(x) for x in log if '"line": "command"' in x]


def test_a_server_back_within_the_reconnect_window_the_robot_halted_meanwhile(
        tmp_path: Path) -> None:
    """Issue 23, item 8: a server restarting took 8 s to load its model, and the episode had
    ended in error after 3 failed rounds. Here it is gone for 4 s against a 1 s request
    deadline (3 rounds would have failed): the episode waits, halted, and resumes."""
    proc, port = start_server_process("navida-g1", 0.1)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(doc=_run(
        f"ws://127.0.0.1:{port}", tmp_path, timeout_s=1.0, reconnect_s=20.0)))
    thread.start()
    time.sleep(1.2)
    proc.kill()
    proc.wait()
    time.sleep(4.0)  # the new server loads its model
    proc2, _ = start_server_process("navida-g1", 0.1, port=port)
    try:
        thread.join(timeout=120)
    finally:
        proc2.terminate()
        proc2.wait(timeout=10)
    entry = result["doc"]["runtimes"]["livevln"]["episodes"][0]
    assert entry["outcome"] == "stopped" and entry["reconnects"] == 1, entry["reason"]
    assert not [r for r in entry["rounds"] if r["failed"]]  # late, never failed
    commands = _commands(tmp_path)
    halted = [(c, after) for c, after in itertools.pairwise(commands)
              if c["command"] == "Halt"]
    # The robot stood halted through the outage (4 s of wall time: 40 profile seconds),
    # nothing executed until the server was back.
    assert any(after["t"] - c["t"] > 30.0 for c, after in halted), halted


def test_run_refuses_a_server_at_another_time_scale_in_one_line(tmp_path: Path) -> None:
    proc, port = start_server_process("navida-g1", 0.1)
    try:
        client = subprocess.run(
            [sys.executable, "-m", "livevln.cli.main", "run", "--server",
             f"ws://127.0.0.1:{port}", "--episodes", "1", "--time-scale", "0.2", "--out",
             str(tmp_path)], capture_output=True, text=True, timeout=60)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    lines = client.stderr.strip().splitlines()
    assert client.returncode == 2 and len(lines) == 1, client.stderr
    assert "--time-scale 0.1 and this client runs at --time-scale 0.2" in lines[0]


def _run_then_kill_the_server(tmp_path: Path, episodes: int) -> tuple[int, str]:
    """``livevln run`` with a 1 s reconnect window; its server SIGKILLed once the first
    episode is under way. The client's exit status and stderr, once it ended."""
    proc, port = start_server_process("navida-g1", 0.1)
    try:
        client = subprocess.Popen(
            [sys.executable, "-m", "livevln.cli.main", "run", "--server",
             f"ws://127.0.0.1:{port}", "--episodes", str(episodes), "--time-scale", "0.1",
             "--reconnect-s", "1", "--quiet", "--out", str(tmp_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        log = tmp_path / "logs" / "navida-g1_livevln_ep0.jsonl"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 2000):
            time.sleep(0.1)
    finally:
        proc.kill()
        proc.wait()
    _, err = client.communicate(timeout=60)
    return client.returncode, err


def test_run_past_the_reconnect_window_exits_1_in_one_line(tmp_path: Path) -> None:
    code, err = _run_then_kill_the_server(tmp_path, episodes=1)
    said = err.strip().splitlines()  # --quiet: the episode's end alone
    assert code == 1 and len(said) == 1, err
    assert "lost for more than 1 s (the reconnect window)" in said[0]
    assert _commands(tmp_path)[-2]["command"] == "Halt"


def test_a_run_of_episodes_past_the_reconnect_window_stops_there_exit_1(tmp_path: Path
                                                                      ) -> None:
    """The next episode cannot start on a server gone for good: the run ends with what it
    measured and says why (it exited 2 with a traceback's last line, nothing written)."""
    code, err = _run_then_kill_the_server(tmp_path, episodes=2)
    assert code == 1, err
    assert "livevln episode 2 did not start: the server" in err, err
    doc = json.loads((tmp_path / "navida-g1.json").read_text())
    assert [e["outcome"] for e in doc["runtimes"]["livevln"]["episodes"]] == ["error"]
    assert doc["faults"] and (tmp_path / "tables.md").is_file()


def test_server_gone_for_good_halts_and_ends_in_error(tmp_path: Path) -> None:
    proc, port = start_server_process("navida-g1", 0.1)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(
        doc=_run(f"ws://127.0.0.1:{port}", tmp_path, timeout_s=1.0)))
    thread.start()
    time.sleep(1.2)
    proc.kill()
    proc.wait()
    thread.join(timeout=60)
    entry = result["doc"]["runtimes"]["livevln"]["episodes"][0]
    assert entry["outcome"] == "error" and "rounds in a row failed" in entry["reason"]
    log = (tmp_path / "logs" / "navida-g1_livevln_ep0.jsonl").read_text().splitlines()
    commands = [json.loads(x) for x in log if '"line": "command"' in x]
    assert commands[-1]["command"] == "End" and commands[-2]["command"] == "Halt"


def test_sigint_on_the_client_halts_the_robot_first(tmp_path: Path) -> None:
    proc, port = start_server_process("navida-g1", 0.1)
    try:
        client = subprocess.Popen(
            [sys.executable, "-m", "livevln.cli.main", "run", "--server",
             f"ws://127.0.0.1:{port}", "--runtime", "livevln", "--episodes", "1",
             "--time-scale", "0.1", "--out", str(tmp_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=dict(os.environ))
        log = tmp_path / "logs" / "navida-g1_livevln_ep0.jsonl"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 2000):
            time.sleep(0.1)
        client.send_signal(signal.SIGINT)
        _, err = client.communicate(timeout=30)
        assert client.returncode == 130, err.decode()
        commands = [json.loads(x) for x in log.read_text().splitlines()
                    if '"line": "command"' in x]
        assert commands[-1]["command"] == "End" and "interrupted" in commands[-1]["reason"]
        assert commands[-2]["command"] == "Halt"
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    # The killed run is still readable: report rebuilds it from the log.
    from livevln.cli.main import main

    assert main(["report", str(tmp_path)]) == 0
    assert (tmp_path / "report.html").exists()


def test_sigterm_shuts_the_server_down_gracefully() -> None:
    proc, port = start_server_process("navida-g1", 0.1)
    nav = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{port}"))
    nav.connect()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0 and b"stopped" in err
    nav.close()
