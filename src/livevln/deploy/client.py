"""The robot client's world-free parts: the navigator connection, an episode's runtime, logs."""

from __future__ import annotations

import dataclasses
import json
import socket
import ssl
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from livevln.adapters.navigators.openai_chat import (
    ChatNavigator,
    is_chat_url,
    open_chat_navigator,
)
from livevln.adapters.navigators.proxies import LiveVLNDemoProxy, ProxyConfig, StreamVLNProxy
from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.timemodel.profile import Profile
from livevln.core.config import PrefixMode
from livevln.core.errors import ConfigError
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import Runtime
from livevln.deploy.motion import Carried, carried_budget, runtime_config
from livevln.drivers.eventlog import EventLog, summary_of
from livevln.drivers.realtime import RealtimeDriver, interrupt_signal
from livevln.drivers.status import StatusSource
from livevln.files.atomic import run_folder, subfolder, write_text
from livevln.motion.chain import MotionMode

ClientNavigator = RemoteNavigator | StreamVLNProxy | LiveVLNDemoProxy | ChatNavigator


class Observer(Protocol):
    """Who follows a real-time run as it goes (the CLI's live status line)."""

    def start_episode(self, label: str, source: StatusSource) -> None: ...

    def end_episode(self, record: EpisodeRecord) -> None: ...

    def connection(self, state: str, detail: str) -> None: ...


def episode_label(runtime: str, index: int, total: int) -> str:
    return f"{runtime} ep {index + 1}/{total}"


def open_navigator(server: str, token: str = "", request_timeout_s: float = 5.0,
                   on_connection: Callable[[str, str], None] | None = None,
                   ca_file: Path | None = None, reconnect_s: float = 0.0,
                   time_scale: float | None = None) -> ClientNavigator:
    """``ws://`` (or ``wss://``) is a livevln server (``reconnect_s``, ``time_scale``:
    RemoteConfig's); ``streamvln+http://`` and
    ``livevln-demo+http://`` are proxies to those projects' own servers (skip mode: they know
    nothing of prefixes); ``navida+openai://`` is an OpenAI-compatible chat server (vLLM), the
    token its API key. A livevln server or a chat server is connected to at once (raises when
    it cannot be)."""
    if is_chat_url(server):
        return open_chat_navigator(server, token, request_timeout_s)
    if server.startswith("streamvln+"):
        return StreamVLNProxy(ProxyConfig(server.split("+", 1)[1], request_timeout_s))
    if server.startswith("livevln-demo+"):
        return LiveVLNDemoProxy(ProxyConfig(server.split("+", 1)[1], request_timeout_s))
    if not server.startswith(("ws://", "wss://")):
        raise ConfigError(f"--server {server!r}: expected ws://host:port, wss://host:port, "
                          "streamvln+http://..., livevln-demo+http://... or "
                          "navida+openai://host:port/v1")
    remote = RemoteNavigator(RemoteConfig(server, token=token,
                                          request_timeout_s=request_timeout_s,
                                          ca_file=ca_file, reconnect_s=reconnect_s,
                                          time_scale=time_scale),
                             on_connection=on_connection)
    try:
        remote.connect()
    except OSError as exc:
        raise ServerError(f"cannot reach {server}: {unreachable(exc)}") from None
    return remote


def unreachable(exc: OSError) -> str:
    """Why a connection failed, in the words an operator needs."""
    if isinstance(exc, socket.gaierror):
        return "unknown host"
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused (is `livevln serve` running there, on that port?)"
    if isinstance(exc, ssl.SSLError):
        return (f"TLS failed ({exc.reason or type(exc).__name__}): does the server speak "
                "wss://, with a certificate this machine trusts?")
    if isinstance(exc, TimeoutError):
        return "no answer in time (a firewall, or the wrong address?)"
    return exc.strerror or f"{type(exc).__name__}: {exc}"


def needs_images(navigator: object) -> bool:
    """A proxy or a served model needs RGB frames; the embedded oracle reads the pose."""
    if isinstance(navigator, RemoteNavigator):
        return navigator.welcome is not None and "rgb" in navigator.welcome.inputs
    return True


def episode_runtime(runtime_name: str, profile: Profile, motion: MotionMode, step_limit: int,
                    forcing: bool, carried: Carried | None = None) -> Runtime:
    """The core of one episode; continuous motion brings cruise durations and a stop margin.
    A navigator that cannot continue a committed prefix turns the variant's prefix mode into
    skip mode; a variant in skip mode by design (lerobot-async) stays in it. ``carried``: the
    session's budgets, for a variant that keeps its latency model from episode to episode."""
    chosen = runtime_config(runtime_name, profile, motion, step_limit=step_limit)
    if not forcing:
        chosen = dataclasses.replace(chosen, prefix=PrefixMode.NONE)
    return Runtime(chosen, budget=carried_budget(carried, runtime_name, chosen))


def prefix_mode(runtime: Runtime) -> str:
    """How the episode's requests stated what was committed: force, frozen or skip."""
    prefix = runtime.config.prefix
    return "skip" if prefix is PrefixMode.NONE else prefix.value


def episode_log(out: Path, profile: str, runtime: str, index: int) -> Path:
    return out / "logs" / f"{profile}_{runtime}_ep{index}.jsonl"


def new_episode_log(out: Path, profile: str, runtime: str, index: int) -> Path:
    """``episode_log``'s path, to write: ``logs/`` checked (a link out of the run folder is
    refused) and created, and a link in the log's place removed (the log never writes
    through it)."""
    path = subfolder(run_folder(out, "--out"), "logs") / episode_log(out, profile, runtime,
                                                                    index).name
    if path.is_symlink():
        path.unlink()
    return path


def unit_rows(record: EpisodeRecord) -> list[list[Any]]:
    """Issued units as compact rows [t_issue, t_done, role, kind, steps] for timelines."""
    return [[round(u.t_issue, 4), round(u.t_done if u.t_done is not None else u.t_issue, 4),
             u.role.value, u.unit.kind.value, u.unit.steps] for u in record.units]


@dataclass(frozen=True, slots=True)
class Driven:
    """One episode driven in real time: its record and what the client saw of it."""

    record: EpisodeRecord
    driver: RealtimeDriver
    wall_s: float
    reconnects: int  # this episode's, not the run's
    t0_unix: float  # the episode's time 0 on the wall clock (seconds since 1970)
    interrupt: KeyboardInterrupt | None = None  # Ctrl-C or a signal cut it short: the robot
    # is halted; the caller keeps the episode, then raises it again (``raise_if_interrupted``)

    def client_fields(self) -> dict[str, Any]:
        """The client-side entries of a bench document's episode."""
        fields = {"server_timing": {str(k): v for k, v in self.driver.reply_timing.items()},
                  "wall_s": self.wall_s, "t0_unix": self.t0_unix,
                  "reconnects": self.reconnects,
                  "prefix_mode": prefix_mode(self.driver.runtime)}
        if self.interrupt is not None:
            fields["interrupted"] = interrupt_signal(self.interrupt).name
        return fields


def drive(runtime: Runtime, navigator: ClientNavigator, robot: Any, log: EventLog,
          label: str, instruction: str, time_scale: float, observer: Observer | None
          ) -> Driven:
    """Run one episode with the real-time driver, followed by ``observer``. An interrupt
    (Ctrl-C, SIGTERM, SIGHUP) ends the episode with the robot halted and is returned in
    ``Driven.interrupt``, so that the caller keeps what was measured."""
    driver = RealtimeDriver(runtime, navigator, robot, time_scale=time_scale,
                            instruction=instruction, log=log, label=label)
    if observer is not None:
        observer.start_episode(label, driver)
    reconnects = getattr(navigator, "reconnects", 0)  # the run's so far
    wall_minus_monotonic = time.time() - time.monotonic()
    started = time.perf_counter()
    interrupt = None
    try:
        record = driver.run()
    except KeyboardInterrupt as exc:  # the driver halted the robot before it raised
        interrupt, record = exc, driver.runtime.record
    wall = time.perf_counter() - started
    if observer is not None:
        observer.end_episode(record)
    return Driven(record, driver, wall, getattr(navigator, "reconnects", 0) - reconnects,
                  wall_minus_monotonic + driver.started_at, interrupt)


def raise_if_interrupted(entry: dict[str, Any]) -> None:
    """Raise again the interrupt that cut an episode short (its entry's ``"interrupted"``, the
    signal's name), once the entry is kept."""
    if entry.get("interrupted"):
        raise KeyboardInterrupt(entry["interrupted"])


def close_log(log: EventLog, log_path: Path, record: EpisodeRecord, extra: dict[str, Any],
              ids: dict[str, Any]) -> None:
    """End the episode's event log with ``extra`` and write its summary beside it."""
    log.close(record, extra)
    write_text(log_path.with_suffix(".summary.json"), json.dumps(
        {**summary_of(record), **extra, **ids}, indent=1))
