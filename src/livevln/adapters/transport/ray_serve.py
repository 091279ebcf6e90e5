"""Navigator replicas on Ray Serve behind one WebSocket endpoint (``livevln serve --ray-serve``).

Each replica is a Serve deployment replica holding one :class:`NavigatorServer` (its sessions,
its worker pool, its batching) without a socket of its own: Serve's proxy accepts the robots'
WebSocket connections on ``host:port`` and hands each to one replica for its whole life
(``ray_replica.py`` runs the same session as ``livevln serve`` over Starlette's WebSocket).
The connection is the session affinity: a robot's frame history stays on the replica that
took its handshake; a dropped connection reconnects as a new session, wherever Serve routes it,
and replays the episode's reset (as with one server). ``sessions_per_replica`` is the
deployment's ``max_ongoing_requests``: the connections one replica holds at once.

Ray and Serve (the ``[serve]`` extra) are imported only when a deployment starts; so is
``ray_replica.py``, the one module that imports fastapi and starlette.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from livevln.adapters.extras import require
from livevln.adapters.ray_address import check_ray_address
from livevln.adapters.transport.protocol import MAX_FRAME_BYTES, Infer, Reset
from livevln.adapters.transport.server import ServerConfig
from livevln.core.errors import ConfigError
from livevln.core.validation import require_finite

log = logging.getLogger("livevln.ray_serve")

LOCAL = "local"
"""The address that starts a new Ray instance on this machine (Ray's own meaning of it)."""

APP = "livevln"
"""The Serve application's name (one per Serve instance: ``serve.delete`` takes it)."""


@dataclass(frozen=True, slots=True)
class ReplicaSpec:
    """What every replica builds its server from: ``livevln serve``'s options. It is pickled
    into the deployment's arguments, the token included: whoever can reach the Ray cluster
    can read it (and run code in the replicas anyway)."""

    navigator: str
    preset: str = "navida"
    token: str = field(default="", repr=False)
    # Simulated model time (``serve --profile``): ServerConfig.delay, built where the
    # command runs and pickled along (by value: a closure over the loaded profile).
    delay: Callable[[Reset], Callable[[Infer, int], float]] | None = None
    max_frame_bytes: int = MAX_FRAME_BYTES
    workers: int = 4
    model: str | None = None
    max_batch: int = 1
    batch_window_s: float = 0.0
    sessions: int = 32  # connections a replica holds at once (max_ongoing_requests)
    # ``served.SERVED[navigator]``, for a navigator registered from above the adapters (the
    # world's oracle, by livevln.eval.served): pickled by reference, so that the replica
    # imports the module that defines it, and with it the registration build_factory reads.
    factory: Callable[..., Any] | None = None

    def server_config(self) -> ServerConfig:
        """The replica's server (builds the navigator factory: a model loads here)."""
        from livevln.adapters.navigators.served import INPUTS, build_factory

        preset, factory = build_factory(self.navigator, self.preset, {"model": self.model})
        # Serve never hands a replica more than `sessions` connections, so neither limit is
        # reached: a robot beyond them waits in the proxy for a free slot instead of "busy".
        return ServerConfig(self.navigator, preset, factory, token=self.token,
                            max_frame_bytes=self.max_frame_bytes, workers=self.workers,
                            delay=self.delay,
                            inputs=INPUTS[self.navigator], max_batch=self.max_batch,
                            batch_window_s=self.batch_window_s, max_sessions=self.sessions,
                            max_connections=self.sessions)


@dataclass(frozen=True, slots=True)
class ScaleOut:
    """Where and how many: the Ray cluster, Serve's endpoint and the replicas' resources."""

    replicas: int = 2
    address: str = LOCAL  # "local": a Ray instance started here; else auto or host:6379
    host: str = "127.0.0.1"  # Serve's proxy listens here (on every node of the cluster)
    port: int = 8765
    sessions_per_replica: int = 32  # the deployment's max_ongoing_requests
    replica_cpus: float = 1.0
    replica_gpus: float = 0.0
    cert: Path | None = None  # TLS on Serve's proxy (wss://): both or neither
    key: Path | None = None
    # How long a replica being removed (serve stops, a scale-down) waits for its sessions
    # before they are dropped.
    graceful_shutdown_s: float = 2.0

    def __post_init__(self) -> None:
        require_finite(self, "ray_serve")
        if self.replicas < 1:
            raise ConfigError(f"--replicas must be at least 1, got {self.replicas}")
        if self.sessions_per_replica < 1:
            raise ConfigError(f"--sessions-per-replica must be at least 1, got "
                              f"{self.sessions_per_replica}")
        if self.replica_cpus < 0 or self.replica_gpus < 0:
            raise ConfigError("--replica-cpus and --replica-gpus must be >= 0")
        if not 1 <= self.port <= 65535:
            raise ConfigError(f"--port must be in 1..65535 with --ray-serve (Serve's proxy "
                              f"takes no free port of its own choosing), got {self.port}")
        if (self.cert is None) != (self.key is None):
            raise ConfigError("--cert and --key go together: give both (wss://) or neither")
        if self.graceful_shutdown_s < 0:
            raise ConfigError("graceful_shutdown_s must be >= 0")

    @property
    def scheme(self) -> str:
        return "ws" if self.cert is None else "wss"


def check(spec: ReplicaSpec, options: ScaleOut) -> None:
    """Refuse a deployment that cannot work before anything starts."""
    if spec.max_batch > options.sessions_per_replica:
        raise ConfigError(f"--max-batch {spec.max_batch} exceeds --sessions-per-replica "
                          f"{options.sessions_per_replica}: a replica never holds enough "
                          "sessions to fill a batch")
    for module in ("fastapi", "starlette", "uvicorn", "ray"):  # [serve] brings all four
        require(module, "livevln serve --ray-serve")


@dataclass(slots=True)
class Deployment:
    """A running deployment: its URL, the Serve handle of its replicas and how long it took
    to start (Ray, Serve's proxy and controller, every replica ready)."""

    url: str
    handle: Any
    replicas: int
    sessions_per_replica: int
    started_s: float

    def replica_stats(self, bursts: int = 3) -> dict[str, dict[str, Any]]:
        """Each replica's ``stats()``, by replica name. Serve sends a call to the less busy
        of two replicas (sessions count), so one call may never reach a busy replica: each
        burst sends concurrent calls that stay 0.1 s, enough to even out the load until
        every replica got some; up to ``bursts`` bursts."""
        seen: dict[str, dict[str, Any]] = {}
        calls = self.replicas * (2 + self.sessions_per_replica)
        for _ in range(bursts):
            pending = [self.handle.stats.remote(0.1) for _ in range(calls)]
            for response in pending:
                stats = response.result()
                seen[stats["replica"]] = stats
            if len(seen) >= self.replicas:
                break
        return seen


@contextlib.contextmanager
def deployed(spec: ReplicaSpec, options: ScaleOut,
             connected: Callable[[], None] | None = None) -> Iterator[Deployment]:
    """Ray (started here or joined), Serve's proxy on ``host:port`` and ``replicas`` replicas
    of the navigator, all ready; on exit the application is deleted (its sessions dropped)
    and a Ray instance started here is shut down. When this process is connected to Ray
    already, that connection is used and left open. ``connected`` is called once Ray is."""
    check(spec, options)
    import ray
    from ray import serve

    t0 = time.perf_counter()
    started = not ray.is_initialized()
    if started:
        check_ray_address(options.address)  # an unknown host says so, not as Ray's error
        init: dict[str, Any] = {"logging_level": logging.WARNING}
        if options.address == LOCAL:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            init.update(include_dashboard=False)
        try:
            ray.init(address=options.address, **init)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            flag = "--ray-serve" if options.address == LOCAL else f"--ray {options.address}"
            raise ConfigError(f"{flag}: cannot start or join a Ray cluster "
                              f"({type(exc).__name__}: {exc})") from None
    try:
        if connected is not None:
            connected()
        _check_resources(ray.cluster_resources(), options)
        serve.start(http_options=_http_options(options))
        from livevln.adapters.transport.ray_replica import NavigatorReplica

        deployment: Any = NavigatorReplica  # a serve.Deployment, which mypy cannot see
        app = deployment.options(
            num_replicas=options.replicas, max_ongoing_requests=options.sessions_per_replica,
            ray_actor_options={"num_cpus": options.replica_cpus,
                               "num_gpus": options.replica_gpus},
            graceful_shutdown_timeout_s=options.graceful_shutdown_s,
            graceful_shutdown_wait_loop_s=min(0.5, max(0.1, options.graceful_shutdown_s)),
        ).bind(spec)
        try:
            handle = serve.run(app, name=APP, route_prefix="/")
        except RuntimeError as exc:  # a replica's constructor failed (each try is logged)
            raise ConfigError(f"--ray-serve: the replicas did not start: "
                              f"{_why_failed(serve) or exc}") from None
        host, port = _bound(options)
        running = Deployment(f"{options.scheme}://{host}:{port}", handle, options.replicas,
                             options.sessions_per_replica, time.perf_counter() - t0)
        try:
            yield running
        finally:
            with contextlib.suppress(Exception):
                serve.delete(APP)
    finally:
        if started:
            with contextlib.suppress(Exception):
                serve.shutdown()
            ray.shutdown()


def _why_failed(serve: Any) -> str:
    """The last line of the replica's error, from Serve's status of the deployment."""
    with contextlib.suppress(Exception):
        message = str(serve.status().applications[APP].deployments["navigator"].message)
        lines = [line.strip() for line in message.splitlines() if line.strip()]
        errors = [line for line in lines if "Error:" in line or "Exception:" in line]
        return (errors or lines)[-1]
    return ""


def _check_resources(resources: dict[str, Any], options: ScaleOut) -> None:
    """A local instance cannot grow: refuse replicas it could never place (Serve would wait
    for them for ever). A cluster may autoscale: only say so."""
    wanted = {"CPU": options.replicas * options.replica_cpus,
              "GPU": options.replicas * options.replica_gpus}
    for kind, amount in wanted.items():
        have = float(resources.get(kind, 0.0))
        if amount > have + 1e-9:
            text = (f"{options.replicas} replicas of --replica-{kind.lower()}s "
                    f"{amount / options.replicas:g} need {amount:g} {kind}s; the Ray cluster "
                    f"has {have:g}")
            if options.address == LOCAL:
                raise ConfigError(text)
            log.warning("%s: the replicas wait until the cluster has them", text)


def _http_options(options: ScaleOut) -> dict[str, Any]:
    http: dict[str, Any] = {"host": options.host, "port": options.port}
    if options.cert is not None and options.key is not None:
        from ray.serve.config import HTTPOptions

        if "ssl_certfile" not in getattr(HTTPOptions, "model_fields", {}):
            raise ConfigError("--cert/--key with --ray-serve need a Ray whose Serve proxy "
                              "speaks TLS (HTTPOptions.ssl_certfile): upgrade ray")
        http.update(ssl_certfile=str(options.cert), ssl_keyfile=str(options.key))
    return http


def _bound(options: ScaleOut) -> tuple[str, int]:
    """Where Serve's proxy listens: ours, unless Serve ran on the cluster already (its HTTP
    options stay; said once)."""
    try:
        from ray.serve.context import _get_global_client

        config = _get_global_client().http_config
        host, port = str(config.host), int(config.port)
    except Exception:  # a private API: without it, trust the options
        return options.host, options.port
    if (host, port) != (options.host, options.port):
        log.warning("Serve was running on this cluster already: it listens on %s:%d, not "
                    "--host %s --port %d", host, port, options.host, options.port)
    return host, port


def serve_on_ray(spec: ReplicaSpec, options: ScaleOut) -> int:
    """``livevln serve --ray-serve``: deploy, say where and how long it took, serve until
    SIGINT, SIGTERM or SIGHUP, then delete the application (and stop a Ray started here)."""
    stop = threading.Event()
    previous: dict[int, Any] = {}

    def catch_signals() -> None:  # after ray.init, whose SIGTERM handler aborts the driver
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())

    try:
        with deployed(spec, options, connected=catch_signals) as running:
            print(f"livevln serve: {running.replicas} replicas of {spec.navigator} on Ray "
                  f"Serve at {running.url} (ready in {running.started_s:.1f} s; at most "
                  f"{options.sessions_per_replica} sessions per replica)", file=sys.stderr)
            while not stop.wait(0.5):
                pass
            print("livevln serve: stopping the replicas", file=sys.stderr)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("livevln serve: stopped", file=sys.stderr)
    return 0
