"""``livevln serve`` as operations expect it: driven from a config file, log lines with their
level and ``--log-level``, ``GET /healthz`` as JSON and a Prometheus ``GET /metrics`` scraped
while a real ``livevln run`` drives an episode against it (501 and a hint without
prometheus-client)."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from test_field import SCALE, _calls, _motion_api
from websockets.sync.client import connect

from livevln.adapters.navigators.served import build_factory
from livevln.adapters.transport.protocol import Error, Hello, Welcome, decode, encode
from livevln.adapters.transport.server import (
    METRICS_HINT,
    NavigatorServer,
    ServerConfig,
    ServerThread,
)

parser = pytest.importorskip("prometheus_client.parser")

CLI = [sys.executable, "-m", "livevln.cli.main"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(port: int, path: str) -> tuple[int, str, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as answer:
            return answer.status, answer.headers["Content-Type"], answer.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers["Content-Type"], exc.read().decode()


def _scrape(port: int) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of one scrape, parsed by prometheus_client's own parser:
    (name, sorted labels) -> value."""
    status, kind, text = _get(port, "/metrics")
    assert status == 200 and kind.startswith("text/plain"), (status, text)
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in parser.text_string_to_metric_families(text) for s in family.samples}


def _count(samples: dict[Any, float], phase: str) -> float:
    return samples[("livevln_request_seconds_count", (("phase", phase),))]


def _wait_listening(port: int, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "the server did not start"
            time.sleep(0.1)


def test_metrics_are_scraped_during_an_episode_of_a_configured_run(tmp_path: Path) -> None:
    port = _free_port()
    serve_toml = tmp_path / "serve.toml"
    serve_toml.write_text(f'navigator = "null"\nprofile = "navida-g1"\ntime_scale = {SCALE}\n'
                          f'port = {port}\nlog-level = "debug"\n')
    server = subprocess.Popen([*CLI, "serve", "--config", str(serve_toml)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    api, url = _motion_api()
    try:
        _wait_listening(port, server)
        status, kind, body = _get(port, "/healthz")
        assert (status, kind) == (200, "application/json")
        health = json.loads(body)
        assert (health["ok"], health["navigator"], health["sessions"]) == (True, "null", 0)
        idle = _scrape(port)
        assert idle[("livevln_sessions", ())] == 0 and _count(idle, "total") == 0
        run_toml = tmp_path / "run.toml"
        run_toml.write_text(f'server = "ws://127.0.0.1:{port}"\nrobot = "http"\n'
                            f'robot-url = "{url}"\ninstruction = ["go"]\nstep_limit = 8\n'
                            f'time-scale = {SCALE}\nquiet = true\nout = "{tmp_path / "run"}"\n')
        run = subprocess.Popen([*CLI, "run", "--config", str(run_toml)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        during: dict[Any, float] = {}
        deadline = time.monotonic() + 60
        while run.poll() is None and time.monotonic() < deadline:  # scraped mid-episode
            samples = _scrape(port)
            if samples[("livevln_sessions", ())] == 1 and _count(samples, "total") >= 2:
                during = samples
                break
            time.sleep(0.05)
        _, err = run.communicate(timeout=60)
        assert run.returncode == 0, err
        # A client's mistake: counted by its code.
        with connect(f"ws://127.0.0.1:{port}", open_timeout=5) as ws:
            ws.send(encode(Hello(token="")))
            assert isinstance(decode(ws.recv(timeout=5)), Welcome)
            ws.send("not msgpack")
            assert decode(ws.recv(timeout=5)).code == "malformed"
        after = _scrape(port)
    finally:
        _calls(api)
        server.terminate()
        _, log = server.communicate(timeout=20)
    assert during, "no scrape saw the episode's session"
    assert during[("livevln_sessions_opened_total", ())] == 1
    assert after[("livevln_sessions", ())] == 0
    answered = _count(after, "total")
    assert answered == after[("livevln_requests_total", ())] >= _count(during, "total") >= 2
    assert _count(after, "queue") == _count(after, "inference") == answered
    total_s = after[("livevln_request_seconds_sum", (("phase", "total"),))]
    infer_s = after[("livevln_request_seconds_sum", (("phase", "inference"),))]
    assert total_s >= infer_s > 0  # the profile's simulated model time is inside each total
    assert after[("livevln_errors_total", (("code", "malformed"),))] == 1
    assert after[("livevln_batch_size_count", ())] == answered
    lines = log.splitlines()
    level = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR) "
                       r"livevln\.server ")
    assert all(level.match(line) for line in lines if "livevln.server" in line)
    assert any(re.search(r" DEBUG livevln\.server session \S+ round \d+: queue ", line)
               for line in lines)
    assert any(" INFO livevln.server session " in line and " opened from " in line
               for line in lines)
    assert any(" WARNING livevln.server " in line and "error malformed" in line
               for line in lines)
    # debug is livevln's: no library's debug lines (websockets logs every frame at DEBUG),
    # nor a line per scrape (websockets' INFO "HTTP response sent")
    assert [line for line in lines if " DEBUG " in line and " DEBUG livevln." not in line] == []
    assert not [line for line in lines if "HTTP response sent" in line]


def test_log_level_warning_leaves_out_info_and_debug(tmp_path: Path) -> None:
    port = _free_port()
    server = subprocess.Popen([*CLI, "serve", "--navigator", "null", "--port", str(port),
                               "--log-level", "warning"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_listening(port, server)
        with connect(f"ws://127.0.0.1:{port}", open_timeout=5) as ws:
            ws.send(encode(Hello(token="")))
            decode(ws.recv(timeout=5))
            ws.send("not msgpack")
            assert isinstance(decode(ws.recv(timeout=5)), Error)
    finally:
        server.terminate()
        _, log = server.communicate(timeout=20)
    assert " WARNING livevln.server " in log
    assert " INFO " not in log and " DEBUG " not in log


def test_metrics_without_prometheus_client_answer_501_with_a_hint(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # As if the [metrics] extra were not installed: the import fails as it would then.
    monkeypatch.setitem(sys.modules, "prometheus_client", None)
    monkeypatch.delitem(sys.modules, "livevln.adapters.transport.metrics", raising=False)
    preset, factory = build_factory("null", "navida")
    srv = NavigatorServer(ServerConfig("null", preset, factory, port=0))
    with ServerThread(srv) as running:
        port = running.server.bound_port
        assert port is not None
        status, _, body = _get(port, "/metrics")
        assert (status, body) == (501, METRICS_HINT + "\n")
        assert body.count("\n") == 1 and "pip install '.[metrics]'" in body
        assert _get(port, "/healthz")[0] == 200  # the rest of the server is unchanged
