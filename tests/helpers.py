"""Shared test helpers: a runtime of a variant with StreamVLN-like unit durations, a check
that an event log's lines are the core's final records, a local Ray instance, and for tests
with child processes a poll with a deadline, a child's lines, a guard against hangs, DDS on
loopback and a null navigator server."""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any, TypeVar

from livevln.core import Runtime, make_config
from livevln.core.config import DurationPrior

T = TypeVar("T")
STREAM_PRIOR = DurationPrior(forward_per_step_s=1.14, turn_per_step_s=1.14)


def runtime(name: str = "livevln", preset: str = "streamvln", **overrides: Any) -> Runtime:
    return Runtime(make_config(name, preset, STREAM_PRIOR, **overrides))


def kinds(commands: list[Any]) -> list[str]:
    return [type(c).__name__ for c in commands]


def assert_lines_are_final(contents: Any, record: Any) -> None:
    """Every round and unit line of a (possibly cut) log equals the record's final state."""
    rounds = {r.round: r.to_dict() for r in record.rounds}
    for line in contents.rounds:
        assert line == rounds[line["round"]], f"round {line['round']} line is stale"
    for line in contents.units:
        assert line == record.units[line["seq"]].to_dict(), f"unit {line['seq']} line is stale"


class StepsRoute:
    """A route navigator for any robot's frames: its position along the route is the steps it
    completed (the drivers count them) plus the running unit's progress."""

    def __init__(self, route: tuple[Any, ...], horizon: int = 4) -> None:
        from livevln.adapters.navigators.route import RouteNavigator

        self.inner = RouteNavigator(route, horizon)
        self.completed = 0

    def reset(self) -> None:
        self.completed = 0

    def infer(self, request: Any) -> Any:
        import dataclasses

        self.completed += request.observation.steps_since_last
        running = request.progress * request.pending[0].steps if request.pending else 0.0
        observation = dataclasses.replace(request.observation, frame=self.completed + running)
        return self.inner.infer(dataclasses.replace(request, observation=observation))


@contextlib.contextmanager
def local_ray(auth_token: Path) -> Iterator[None]:
    """Ray on 2 CPUs, no dashboard, no usage report, nothing of the workers' logs here, a small
    object store, its token in ``auth_token`` (conftest.py's ``ray_auth_token``); the
    environment as it was afterwards."""
    import ray

    env = {"RAY_AUTH_TOKEN_PATH": str(auth_token), "RAY_USAGE_STATS_ENABLED": "0"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.ERROR, object_store_memory=100 * 2**20)
    try:
        yield
    finally:
        ray.shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def poll(read: Callable[[], T], done: Callable[[T], bool], timeout: float, what: str,
         every_s: float = 0.005) -> T:
    """``read()`` until ``done`` says yes; past ``timeout`` seconds, fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = read()
        if done(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}; last: {value}")
        time.sleep(every_s)


def stream_lines(stream: IO[str]) -> queue.Queue[str]:
    """The lines of ``stream`` (a child's stdout) as a reader thread gets them; "" at its end."""
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in stream:
            lines.put(line)
        lines.put("")

    threading.Thread(target=pump, daemon=True).start()
    return lines


def hang_guard(seconds: int) -> Iterator[None]:
    """For an autouse fixture (``yield from hang_guard(60)``): a test that runs past
    ``seconds`` fails with TimeoutError instead of hanging the run."""
    def expire(signum: int, frame: Any) -> None:
        raise TimeoutError(f"the test ran past its {seconds} s guard")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def loopback_dds() -> Iterator[None]:
    """For a module fixture (``yield from loopback_dds()``): Cyclone DDS on 127.0.0.1 only
    (unicast discovery), in this process and the nodes it starts; no ROS_DOMAIN_ID leaks in."""
    import pytest

    from livevln.adapters.robots.ros2 import loopback_dds_config

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CYCLONEDDS_URI", loopback_dds_config())
        mp.delenv("ROS_DOMAIN_ID", raising=False)
        yield


def null_server(time_scale: float) -> Iterator[str]:
    """For a module fixture (``yield from null_server(SCALE)``): ``livevln serve --navigator
    null`` on navida-g1 in its own process, its ws:// URL, stopped afterwards."""
    from livevln.cli.deploy import start_server_process

    proc, port = start_server_process("navida-g1", time_scale, navigator="null")
    try:
        yield f"ws://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def make_certificate(folder: Path, name: str = "server") -> tuple[Path, Path]:
    """A self-signed EC certificate for 127.0.0.1 and localhost, valid for two days (the
    ``openssl`` command line; a test without it is skipped)."""
    import pytest

    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("needs the openssl command line")
    cert, key = folder / f"{name}.crt", folder / f"{name}.key"
    subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt",
                    "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "2", "-subj", "/CN=livevln-test",
                    "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True, timeout=30)
    return cert, key
