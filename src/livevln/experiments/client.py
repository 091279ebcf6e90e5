"""The robot client's world-free parts: the navigator connection, an episode's runtime, logs."""

from __future__ import annotations

import dataclasses
import socket
import ssl
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from livevln.adapters.navigators.proxies import LiveVLNDemoProxy, ProxyConfig, StreamVLNProxy
from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator, ServerError
from livevln.adapters.timemodel.profile import Profile
from livevln.core.config import PrefixMode
from livevln.core.errors import ConfigError
from livevln.core.records import EpisodeRecord
from livevln.core.runtime import Runtime
from livevln.drivers.status import StatusSource
from livevln.experiments.motion import runtime_config
from livevln.motion.chain import MotionMode

ClientNavigator = RemoteNavigator | StreamVLNProxy | LiveVLNDemoProxy


class Observer(Protocol):
    """Who follows a real-time run as it goes (the CLI's live status line)."""

    def start_episode(self, label: str, source: StatusSource) -> None: ...

    def end_episode(self, record: EpisodeRecord) -> None: ...

    def connection(self, state: str, detail: str) -> None: ...


def episode_label(runtime: str, index: int, total: int) -> str:
    return f"{runtime} ep {index + 1}/{total}"


def open_navigator(server: str, token: str = "", request_timeout_s: float = 5.0,
                   on_connection: Callable[[str, str], None] | None = None,
                   ca_file: Path | None = None) -> ClientNavigator:
    """``ws://`` (or ``wss://``) is a livevln server; ``streamvln+http://`` and
    ``livevln-demo+http://`` are proxies to those projects' own servers (skip mode: they know
    nothing of prefixes). A livevln server is connected to at once (raises when it cannot be)."""
    if server.startswith("streamvln+"):
        return StreamVLNProxy(ProxyConfig(server.split("+", 1)[1], request_timeout_s))
    if server.startswith("livevln-demo+"):
        return LiveVLNDemoProxy(ProxyConfig(server.split("+", 1)[1], request_timeout_s))
    if not server.startswith(("ws://", "wss://")):
        raise ConfigError(f"--server {server!r}: expected ws://host:port, wss://host:port, "
                          "streamvln+http://... or livevln-demo+http://...")
    remote = RemoteNavigator(RemoteConfig(server, token=token,
                                          request_timeout_s=request_timeout_s,
                                          ca_file=ca_file),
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
                    forcing: bool) -> Runtime:
    """The core of one episode; continuous motion brings cruise durations and a stop margin.
    A navigator that cannot continue a committed prefix turns the variant's prefix mode into
    skip mode; a variant in skip mode by design (lerobot-async) stays in it."""
    chosen = runtime_config(runtime_name, profile, motion, step_limit=step_limit)
    if not forcing:
        chosen = dataclasses.replace(chosen, prefix=PrefixMode.NONE)
    return Runtime(chosen)


def prefix_mode(runtime: Runtime) -> str:
    """How the episode's requests stated what was committed: force, frozen or skip."""
    prefix = runtime.config.prefix
    return "skip" if prefix is PrefixMode.NONE else prefix.value


def episode_log(out: Path, profile: str, runtime: str, index: int) -> Path:
    return out / "logs" / f"{profile}_{runtime}_ep{index}.jsonl"


def unit_rows(record: EpisodeRecord) -> list[list[Any]]:
    """Issued units as compact rows [t_issue, t_done, role, kind, steps] for timelines."""
    return [[round(u.t_issue, 4), round(u.t_done if u.t_done is not None else u.t_issue, 4),
             u.role.value, u.unit.kind.value, u.unit.steps] for u in record.units]
