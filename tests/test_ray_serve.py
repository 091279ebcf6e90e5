"""``livevln serve --ray-serve``: two oracle replicas on a local Ray Serve behind one endpoint.

Robots connect with ``RemoteNavigator`` as to one server; each session's requests reach one
replica (its per-session counters say so) and its history there (the oracle's noise streams
advance with every request, so a round answered elsewhere would differ); a dropped connection
comes back as a fresh session; the session's typed errors and frame limits are those of
``livevln serve``. One Ray instance and one deployment for the module (start-up about 6 s).
"""

from __future__ import annotations

import json
import socket
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import local_ray

pytest.importorskip("ray.serve")  # the [serve] extra: ray.serve imports fastapi and starlette
pytest.importorskip("mujoco")  # the oracle's world

import ray
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.navigators.served import build_factory
from livevln.adapters.transport.protocol import Error, Hello, Infer, Reset, Welcome, decode, encode
from livevln.adapters.transport.ray_serve import Deployment, ReplicaSpec, ScaleOut, deployed
from livevln.adapters.transport.server import request_from_wire
from livevln.cli.main import main
from livevln.core.errors import ConfigError
from livevln.core.units import ActionUnit
from livevln.eval.served import oracle_factory  # registers the oracle with build_factory
from livevln.ports.navigator import NavRequest, Observation
from livevln.world.episodes import load_episodes, to_vlnce

TOKEN = "t0k"
FRAME_BYTES = 64 * 1024  # max_frame_bytes of the replicas: over 4x a frame closes with 1009
EPISODES = load_episodes("val_unseen")[:2]
_, ORACLE = build_factory("oracle", "navida")  # the navigator each replica builds


@pytest.fixture(scope="module")
def deployment(ray_auth_token: Path) -> Iterator[Deployment]:
    """Ray on 2 CPUs (its token in a file of the test session, conftest.py), Serve's proxy on a
    free port, two replicas of half a CPU each, at most 4 sessions per replica."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with local_ray(ray_auth_token):
        spec = ReplicaSpec("oracle", token=TOKEN, max_frame_bytes=FRAME_BYTES, sessions=4,
                           factory=oracle_factory)
        options = ScaleOut(replicas=2, port=port, sessions_per_replica=4, replica_cpus=0.5,
                           graceful_shutdown_s=0.2)
        with deployed(spec, options) as running:
            yield running


def _reset(i: int) -> Reset:
    episode = EPISODES[i]
    return Reset(instruction=episode.instruction, episode=to_vlnce([episode])["episodes"][0],
                 seed=0, index=i)


def _request(i: int, round_: int) -> NavRequest:
    """Round ``round_`` of robot ``i``: at its start pose, 100 s after the last round (so the
    oracle's pose error is a fresh draw of its noise stream each round)."""
    episode = EPISODES[i]
    return NavRequest(round_, Observation(round_, 100.0 * round_, {"pose": episode.start}, 0),
                      (), 0.0, episode.instruction)


def _local(i: int, rounds: range, fresh_each_round: bool = False
           ) -> list[tuple[ActionUnit, ...]]:
    """What one oracle answers to robot ``i``'s rounds, as a replica sees them."""
    answers = []
    navigator = ORACLE(_reset(i))
    for round_ in rounds:
        if fresh_each_round:
            navigator = ORACLE(_reset(i))
        pose = EPISODES[i].start
        wire = Infer(round_, 100.0 * round_, {"pose": [pose.x, pose.y, pose.yaw]},
                     instruction=EPISODES[i].instruction)
        answers.append(navigator.infer(request_from_wire(wire)).units)
    return answers


def _replica(session: str) -> str:
    return session.split("-")[0]  # a replica's session ids: <replica>-<hex>


def _robot(deployment: Deployment, i: int) -> RemoteNavigator:
    navigator = RemoteNavigator(RemoteConfig(deployment.url, token=TOKEN, backoff_s=0.05))
    navigator.start_episode(_reset(i))
    return navigator


def test_two_robots_through_one_endpoint_each_on_one_replica(deployment: Deployment) -> None:
    rounds = range(4)
    for i in range(2):  # the check means something: a navigator per round answers otherwise
        assert _local(i, rounds) != _local(i, rounds, fresh_each_round=True)
    robots = [_robot(deployment, i) for i in range(2)]
    try:
        assert all(isinstance(r.welcome, Welcome) for r in robots)
        sessions = [r.welcome.session for r in robots if r.welcome is not None]
        # Serve sent the second robot to the replica that held no session yet.
        assert _replica(sessions[0]) != _replica(sessions[1])
        answers: list[list[tuple[ActionUnit, ...]]] = [[], []]
        for round_ in rounds:
            for i, robot in enumerate(robots):
                reply = robot.infer(_request(i, round_))
                assert reply.readable, reply.text
                assert reply.timing["batch"] == 1.0 and reply.timing["server_s"] >= 0
                answers[i].append(reply.units)
        for i in range(2):  # each history stayed whole on its replica
            assert answers[i] == _local(i, rounds)
        stats = deployment.replica_stats()
        assert set(stats) == {_replica(s) for s in sessions}
        for session in sessions:
            for name, replica in stats.items():
                if name == _replica(session):
                    assert replica["sessions"][session] == len(rounds)
                else:
                    assert session not in replica["sessions"]
        with urllib.request.urlopen(deployment.url.replace("ws://", "http://") + "/healthz",
                                    timeout=5) as answer:
            health = json.loads(answer.read())
        assert answer.status == 200 and health["ok"] and health["navigator"] == "oracle"
        assert health["replica"] in stats
    finally:
        for robot in robots:
            robot.close()


def test_a_dropped_connection_comes_back_as_a_fresh_session(deployment: Deployment) -> None:
    robot = _robot(deployment, 0)
    try:
        assert robot.welcome is not None
        first = robot.welcome.session
        for round_ in range(2):
            assert robot.infer(_request(0, round_)).readable
        assert robot._ws is not None
        robot._ws.socket.shutdown(socket.SHUT_RDWR)  # the link drops: no close handshake
        lost = robot.infer(_request(0, 2))
        assert not lost.readable and "connection lost" in lost.text
        back = robot.infer(_request(0, 3))  # reconnects, replays the reset
        assert back.readable and robot.reconnects == 1
        assert robot.welcome is not None and robot.welcome.session != first
        # A new navigator: its history starts over, unlike the old session's fourth round.
        assert back.units == _local(0, range(3, 4))[0] != _local(0, range(4))[3]
        deadline = time.monotonic() + 10
        while True:  # the proxy tells the old replica its connection is gone
            stats = deployment.replica_stats()
            every = {s: n for replica in stats.values() for s, n in replica["sessions"].items()}
            if first not in every or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert first not in every and every[robot.welcome.session] == 1
    finally:
        robot.close()


def test_a_robot_whose_replica_dies_reconnects_to_another(deployment: Deployment) -> None:
    robot = _robot(deployment, 1)
    try:
        assert robot.welcome is not None and robot.infer(_request(1, 0)).readable
        first = robot.welcome.session
        # Serve's own name for the replica's actor (a private detail; good enough here).
        actor = ray.get_actor(f"SERVE_REPLICA::livevln#navigator#{_replica(first)}",
                              namespace="serve")
        ray.kill(actor, no_restart=True)  # asynchronous: the replica may answer a while yet
        rounds = 1
        deadline = time.monotonic() + 20
        while robot.reconnects == 0 and time.monotonic() < deadline:
            robot.infer(_request(1, rounds))  # until the connection drops with its replica
            rounds += 1
            time.sleep(0.05)
        assert robot.reconnects >= 1
        assert robot.infer(_request(1, rounds)).readable  # a fresh session on another one
        assert robot.welcome is not None and _replica(robot.welcome.session) != _replica(first)
    finally:
        robot.close()


def _raw(deployment: Deployment, hello: Any) -> tuple[ClientConnection, Any]:
    ws = connect(deployment.url, open_timeout=5, max_size=None, compression=None).__enter__()
    ws.send(hello)
    return ws, decode(ws.recv(timeout=5))


def test_errors_and_frame_limits_as_on_one_server(deployment: Deployment) -> None:
    ws, welcome = _raw(deployment, encode(Hello(token=TOKEN)))
    try:
        assert isinstance(welcome, Welcome) and welcome.max_frame_bytes == FRAME_BYTES
        ws.send("a text frame")
        error = decode(ws.recv(timeout=5))
        assert isinstance(error, Error) and error.code == "malformed"
        ws.send(encode(Infer(round=0, t=0.0, frame={"pose": [0.0, 0.0, 0.0]})))
        error = decode(ws.recv(timeout=5))
        assert isinstance(error, Error) and (error.code, error.round) == ("no_episode", 0)
        ws.send(b"\x00" * (FRAME_BYTES + 1))
        error = decode(ws.recv(timeout=5))
        assert isinstance(error, Error) and error.code == "frame_too_large"  # still open
        ws.send(b"\x00" * (4 * FRAME_BYTES + 1))
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        assert ws.close_code == 1009
    finally:
        ws.close()
    # Failed authentications last: each puts this address in backoff on its replica.
    ws = connect(deployment.url, open_timeout=5, max_size=None, compression=None).__enter__()
    ws.send(b"\x00" * (64 * 1024 + 1))  # a first frame over the hello's 64 KiB
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=5)
    assert ws.close_code == 1009
    with pytest.raises(ServerError, match=r"bad_token|backoff"):
        RemoteNavigator(RemoteConfig(deployment.url, token="wrong")).connect()


def test_scale_out_options_are_checked_before_anything_starts(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--replicas", "2"]) == 2
    assert "--replicas: only with --ray-serve" in capsys.readouterr().err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    assert main(["serve", "--ray-serve", "--navigator", "null", "--max-batch", "8",
                 "--sessions-per-replica", "4", "--port", port]) == 2
    assert "a replica never holds enough sessions" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"--port must be in 1\.\.65535 with --ray-serve"):
        ScaleOut(port=0)
