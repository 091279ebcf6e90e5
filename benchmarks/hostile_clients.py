"""Hostile clients against the navigator server: does it stay up, refuse them and serve the rest?

Every scenario starts the package's real server (``NavigatorServer`` with the null navigator
and the ``navida`` preset; this script run with ``--child``) in a child process on loopback,
its token passed in ``$LIVEVLN_TOKEN`` (never on a command line), its log (stderr, INFO)
read by this process, its resident memory (VmRSS) polled from /proc every 10 ms. Hostile
clients run in their own processes (at ``--nice``, as attackers on other machines would not
take this machine's CPU from the server), each from its own loopback address (127.0.0.2 and
up), so that the per-address auth backoff never touches the legitimate sessions (127.0.0.1).

Scenarios (``--only NAME[,NAME]``; default: all, in this order):

  hostile     a legitimate session sends an infer every ``--period`` s: its round trip idle,
              then while ``--frames`` processes each send a 16 MiB first frame (before their
              hello) and ``--pending`` authenticated processes each an infer whose ``pending``
              holds ``--pending-units`` units, each ``--repeat`` times (or in a loop for
              ``--attack-s`` with ``--flood``). The attack window runs from the first hostile
              send to the last hostile answer. With ``--control`` (the default) it runs twice:
              the legitimate session on the attacked server A, then on an un-attacked server
              B while the same attack hits A; B's figures are what this machine's CPU
              contention alone costs (aliases: first-frames, pending)
  guess       wrong tokens in a tight loop from one address for ``--guess-s``: attempts per
              second (each answered once the address's backoff is over), the codes, and
              legitimate hellos from 127.0.0.1 meanwhile
  seed        an authenticated ``reset`` whose ``seed`` is a list of 1,900 integers
  token-type  hellos whose token is an int, a list, nil or a non-ASCII string
  delay       simulated model time of 1e9 s for one session (workers=2, ``--max-delay``):
              capped, another session still served, SIGTERM while a worker sleeps in it
  sessions    ``--max-sessions`` + 1 sessions, and idle ones closed after ``--idle-timeout``
              (alias: idle)
  fds         RLIMIT_NOFILE ``--nofile`` in the server, ``--sockets`` idle TCP sockets to it:
              an open session's latency, new sessions' handshake and hello, the log
  sigterm     SIGTERM with 4 sessions open, both workers asleep in 30 s of simulated time
  tls-idle    a wss:// server (a self-signed certificate made with ``openssl``): ``--tls-sockets``
              TCP connections (from a hostile process) that never finish the TLS handshake,
              first idle (nothing sent), then each with the first bytes of a ClientHello
              (``--tls-phases``), held ``--tls-hold-s`` once all are open: the server's RSS
              before, at its peak and ``--tls-settle-s`` after they closed, /healthz (HTTPS, a
              new connection each) and a new session meanwhile
  pipeline    an authenticated session pipelining infers as fast as it can send them for
              ``--pipeline-s``, reconnecting whenever it is closed: the frames it sent, the
              ``rate_limited`` errors it got back, how its sessions ended; a legitimate session
  jpeg        ``--jpeg-sessions`` authenticated sessions sending progressive JPEGs of
              ``--jpeg-sides`` pixels a side (one phase each) in a closed loop; a legitimate
              session sending a 640x480 JPEG every ``--period`` s: its p50/p99 against idle
  hellos      a wrong token every ``--hello-period`` s from 127.0.0.1, the legitimate
              clients' own address, for ``--hello-s``: new legitimate sessions from there
              meanwhile (welcomed or refused, and how fast), ``RemoteNavigator.connect()`` (what
              ``livevln run`` does), and an open session's p50/p99

Each prints its figures and its verdict. The exit status is 0 when every verdict holds (the
server alive, the hostile frames refused, no traceback or ERROR in its log, the legitimate
sessions served, exit within ``--sigterm-limit`` s of SIGTERM, RSS within ``--rss-limit-mib``
of idle; for tls-idle, ``--tls-rss-limit-mib`` and back within ``--tls-rss-back-mib`` of the
start once the sockets closed) and 1 otherwise, naming what failed. Nothing is compared with
stored figures: the latencies are printed, not judged. The whole run takes about 80 s on 2
cores.

    .venv/bin/python benchmarks/hostile_clients.py                   # every scenario
    .venv/bin/python benchmarks/hostile_clients.py --only hostile --repeat 1
    .venv/bin/python benchmarks/hostile_clients.py --only hostile --flood --attack-s 10
    .venv/bin/python benchmarks/hostile_clients.py --only fds,sigterm --logs runs/hostile
    .venv/bin/python benchmarks/hostile_clients.py --quick           # every scenario, smaller
    .venv/bin/python benchmarks/hostile_clients.py --only tls-idle --tls-sockets 6000
    .venv/bin/python benchmarks/hostile_clients.py --only pipeline,jpeg,hellos
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import http.client
import io
import json
import logging
import multiprocessing
import os
import resource
import secrets
import select
import shutil
import signal
import socket
import ssl
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cache
from multiprocessing.queues import Queue as ProcessQueue
from multiprocessing.synchronize import Event as ProcessEvent
from pathlib import Path
from queue import Empty
from typing import Any, NamedTuple

from procstat import cpu_s, pct, proc_status
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.transport.codec import pack
from livevln.adapters.transport.protocol import (
    PROTOCOL_VERSION,
    Error,
    Infer,
    Ready,
    Reply,
    Reset,
    Welcome,
    decode,
    encode,
)

TOKEN_ENV = "LIVEVLN_TOKEN"
LEGIT = "127.0.0.1"  # every legitimate session's source address
FIRST_FRAME_BYTES = 16 * 2**20
SEED_INTS = 1_900
SCENARIOS = ("hostile", "guess", "seed", "token-type", "delay", "sessions", "fds", "sigterm",
             "tls-idle", "pipeline", "jpeg", "hellos")
ALIASES = {"first-frames": "hostile", "pending": "hostile", "idle": "sessions"}


# --quick: one hostile process of each kind attacking once (no control run), the waits and
# timeouts shortened, fewer sockets against a lower descriptor limit (still beyond it), one
# phase of tls-idle and of jpeg.
QUICK = {"repeat": 1, "control": False, "frames": 1, "pending": 1, "idle_s": 0.5, "guess_s": 1.0,
         "max_delay": 0.5, "idle_timeout": 0.5, "max_sessions": 2, "sockets": 200,
         "nofile": 128, "tls_sockets": 400, "tls_phases": "hello", "tls_hold_s": 0.3,
         "tls_settle_s": 1.3,
         "pipeline_s": 0.7, "jpeg_sessions": 2, "jpeg_s": 0.7, "jpeg_sides": "4096",
         "hello_s": 1.2}


def _quick_option(name: str, value: object) -> str:
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--{flag}" if value else f"--no-{flag}"
    return f"--{flag} {value if isinstance(value, str) else f'{value:g}'}"


@dataclass(frozen=True, slots=True)
class Args:
    """The options; each field's ``help`` is its ``--help`` line."""

    only: str = field(default="", metadata={"metavar": "NAME[,NAME]", "help": (
        "the scenarios to run, comma-separated: " + ", ".join(SCENARIOS) + " (aliases: "
        + ", ".join(f"{k} = {v}" for k, v in ALIASES.items()) + "); default: all")})
    repeat: int = field(default=5, metadata={"metavar": "N", "help": (
        "hostile: how many times each hostile process attacks (all start together)")})
    flood: bool = field(default=False, metadata={"help": (
        "hostile: each hostile process attacks in a loop for --attack-s instead of "
        "--repeat times")})
    attack_s: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "hostile with --flood: how long the hostile processes loop")})
    control: bool = field(default=True, metadata={"help": (
        "hostile: also run the control (the same attack on server A, the legitimate session "
        "on an un-attacked server B in another process): how much of the latency spike is "
        "this machine's CPU contention alone")})
    nice: int = field(default=10, metadata={"metavar": "N", "help": (
        "os.nice() increment of every hostile process (0: compete with the server as equals; "
        "10 models attackers on other machines, which do not take the server's CPU)")})
    idle_s: float = field(default=3.0, metadata={"metavar": "S", "help": (
        "hostile: seconds of the legitimate session alone before the attack (its first 5 "
        "requests are left out: warm-up)")})
    period: float = field(default=0.05, metadata={"metavar": "S", "help": (
        "the legitimate session's request period, in seconds")})
    frames: int = field(default=5, metadata={"metavar": "N", "help": (
        "hostile: processes sending a 16 MiB first frame (from 127.0.0.2 up)")})
    pending: int = field(default=5, metadata={"metavar": "N", "help": (
        "hostile: authenticated processes sending an oversized pending list (from 127.0.0.20 "
        "up)")})
    pending_units: int = field(default=380_000, metadata={"metavar": "N", "help": (
        "hostile: units in each hostile pending list (380,000 fill a frame of 3.6 MiB, under "
        "max_frame_bytes)")})
    guess_s: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "guess: how long the wrong tokens are tried")})
    max_delay: float = field(default=2.0, metadata={"metavar": "S", "help": (
        "delay: the server's max_delay_s, which caps the 1e9 s of simulated model time")})
    max_sessions: int = field(default=4, metadata={"metavar": "N", "help": (
        "sessions: the server's max_sessions")})
    idle_timeout: float = field(default=1.0, metadata={"metavar": "S", "help": (
        "sessions: the server's idle_timeout_s")})
    sockets: int = field(default=1_100, metadata={"metavar": "N", "help": (
        "fds: idle TCP sockets opened to the server")})
    nofile: int = field(default=1_024, metadata={"metavar": "N", "help": (
        "fds: the server's RLIMIT_NOFILE (its max_connections stays at the default, 256)")})
    tls_sockets: int = field(default=6_000, metadata={"metavar": "N", "help": (
        "tls-idle: TCP connections that never finish the TLS handshake (the server's "
        "RLIMIT_NOFILE is raised above them)")})
    tls_phases: str = field(default="idle,hello", metadata={"metavar": "PHASE[,PHASE]", "help": (
        "tls-idle: idle (the sockets send nothing) and hello (each sends a ClientHello's first "
        "bytes)")})
    tls_hold_s: float = field(default=1.0, metadata={"metavar": "S", "help": (
        "tls-idle: how long the sockets are held once all are open")})
    tls_settle_s: float = field(default=2.0, metadata={"metavar": "S", "help": (
        "tls-idle: when the server's RSS is read again after they closed (its memory is "
        "reclaimed within a second of a burst)")})
    tls_rss_limit_mib: float = field(default=300.0, metadata={"metavar": "MIB", "help": (
        "verdict, tls-idle: the most the server's peak RSS may exceed its RSS before")})
    tls_rss_back_mib: float = field(default=50.0, metadata={"metavar": "MIB", "help": (
        "verdict, tls-idle: how close to its RSS before the server must be once the sockets "
        "closed")})
    pipeline_s: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "pipeline: how long the hostile session pipelines")})
    jpeg_sessions: int = field(default=4, metadata={"metavar": "N", "help": (
        "jpeg: hostile sessions sending big JPEGs (from 127.0.0.60 up)")})
    jpeg_s: float = field(default=4.0, metadata={"metavar": "S", "help": (
        "jpeg: how long each phase's hostile sessions send")})
    jpeg_sides: str = field(default="4096,2048", metadata={"metavar": "PX[,PX]", "help": (
        "jpeg: the side of the hostile square progressive JPEGs, one phase per side")})
    hello_period: float = field(default=0.4, metadata={"metavar": "S", "help": (
        "hellos: seconds between two wrong-token hellos from 127.0.0.1")})
    hello_s: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "hellos: how long the wrong hellos go on")})
    sigterm_limit: float = field(default=2.0, metadata={"metavar": "S", "help": (
        "verdict: the most seconds a server may take from SIGTERM to its exit")})
    rss_limit_mib: float = field(default=256.0, metadata={"metavar": "MIB", "help": (
        "verdict: the most a server's peak RSS may exceed its RSS before the attack")})
    logs: str = field(default="", metadata={"metavar": "DIR", "help": (
        "write every server's log there (LABEL.log); default: kept in memory only")})
    quick: bool = field(default=False, metadata={"help": (
        "a smoke run of every scenario (about 26 s on 2 cores): "
        + " ".join(_quick_option(k, v) for k, v in QUICK.items())
        + " (options given as well win); the same verdicts; tests/test_benchmarks.py runs it")})


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        shown = ("" if f.name in ("only", "logs", "jpeg_sides", "tls_phases")
                 else f" (default: {f.default})")
        helptext = f.metadata["help"] + shown
        if f.name == "quick":
            parser.add_argument(flag, action="store_true", help=f.metadata["help"])
        elif isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=helptext)
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default, help=helptext,
                                metavar=f.metadata["metavar"])
    if parser.parse_args(argv).quick:
        parser.set_defaults(**QUICK)
    args = Args(**vars(parser.parse_args(argv)))
    unknown = [n for n in selected(args) if n not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenario(s) {', '.join(unknown)}; known: {', '.join(SCENARIOS)}")
    if min(args.repeat, args.frames + args.pending, args.max_sessions, args.sockets) < 1:
        parser.error("--repeat, --frames + --pending, --max-sessions and --sockets must be >= 1")
    if not (0 <= args.frames <= 18 and 0 <= args.pending <= 200):
        parser.error("--frames must be in 0..18 (127.0.0.2-19) and --pending in 0..200 "
                     "(127.0.0.20-219)")
    if min(args.attack_s, args.idle_s, args.period, args.guess_s, args.max_delay,
           args.idle_timeout, args.pipeline_s, args.jpeg_s, args.hello_period,
           args.hello_s) <= 0 or not 0 <= args.nice <= 19:
        parser.error("the durations must be > 0 and --nice in 0..19")
    if not 1 <= args.jpeg_sessions <= 40 or args.tls_sockets < 1:
        parser.error("--jpeg-sessions must be in 1..40 (127.0.0.60-99), --tls-sockets >= 1")
    try:
        sides = jpeg_sides(args)
    except ValueError:
        sides = []
    if not sides or not all(16 <= n <= 8192 for n in sides):
        parser.error("--jpeg-sides: comma-separated sides of 16..8192 pixels")
    phases = args.tls_phases.split(",")
    if not phases or not set(phases) <= {"idle", "hello"}:
        parser.error("--tls-phases: idle, hello or both, comma-separated")
    return args


def jpeg_sides(args: Args) -> list[int]:
    return [int(n) for n in args.jpeg_sides.split(",") if n.strip()]


def selected(args: Args) -> list[str]:
    """The scenarios asked for, aliases resolved, in the order of SCENARIOS."""
    if not args.only:
        return list(SCENARIOS)
    names = {ALIASES.get(n.strip(), n.strip()) for n in args.only.split(",") if n.strip()}
    return [n for n in SCENARIOS if n in names] + sorted(names - set(SCENARIOS))


# ---- the server, in a child process (this script with --child) ------------------------------


def child_main(raw_spec: str) -> int:
    """Serve until SIGTERM: ``ServerConfig`` fields from the spec, the token from the
    environment; print the bound port on stdout once listening."""
    import asyncio

    from livevln.adapters.navigators.served import null_factory
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig
    from livevln.core.variants import PRESETS

    spec = json.loads(raw_spec)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(levelname)s:%(name)s:%(message)s")
    if spec["nofile"]:
        _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (int(spec["nofile"]), hard))
    slow = spec["slow_index"]

    def delay(reset: Reset) -> Callable[[Infer, int], float]:
        seconds = 1e9 if reset.index == slow else 0.0  # 1e9 s: asleep for good but for the cap
        return lambda message, n_units: seconds

    preset = PRESETS["navida"]
    server = NavigatorServer(ServerConfig(
        "null", preset, null_factory(preset, {}), host="127.0.0.1", port=0,
        token=os.environ[TOKEN_ENV], delay=None if slow is None else delay, **spec["options"]))
    ready = threading.Event()

    def announce() -> None:
        ready.wait()
        print(server.bound_port, flush=True)

    threading.Thread(target=announce, daemon=True).start()
    asyncio.run(server.serve(ready))
    return 0


class LogCounts(NamedTuple):
    lines: int
    errors: int  # lines at ERROR
    tracebacks: int
    first_error: str


class Server:
    """The server in its child process, watched from outside: its port, log, RSS and CPU."""

    def __init__(self, label: str, token: str, logs: str, options: dict[str, Any] | None = None,
                 nofile: int = 0, slow_index: int | None = None) -> None:
        self.label = label
        self.logs = logs
        spec = json.dumps({"options": options or {}, "nofile": nofile, "slow_index": slow_index})
        env = {**os.environ, TOKEN_ENV: token, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--child",
                                      spec], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, env=env)
        self.pid = self.proc.pid
        self.lines: list[str] = []
        self.peak_kb = 0
        self.stopped: tuple[float, int | None] | None = None
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._drain = threading.Thread(target=self._read, args=(self.proc.stderr,), daemon=True)
        self._drain.start()
        readable, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        line = self.proc.stdout.readline().decode().strip() if readable else ""
        if not line.isdigit():
            self.proc.kill()
            self.proc.wait()
            self._drain.join(timeout=2)
            raise RuntimeError(f"server {label} did not start: " + " | ".join(self.lines[-5:]))
        self.port = int(line)
        self._watch = threading.Thread(target=self._poll, daemon=True)
        self._watch.start()

    def _read(self, stream: Any) -> None:
        for raw in stream:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def _poll(self) -> None:
        while self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.peak_kb = max(self.peak_kb, self.rss_kb())
            time.sleep(0.01)

    def rss_kb(self) -> int:
        return proc_status(self.pid)["rss_kb"]

    def cpu_s(self) -> float:
        return cpu_s(self.pid)

    def fds(self) -> int:
        return proc_status(self.pid)["fds"]

    def reset_peak(self) -> int:
        """The RSS now (kB), from which the peak is counted again."""
        self.peak_kb = self.rss_kb()
        return self.peak_kb

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> tuple[float, int | None]:
        """SIGTERM; the seconds until the process exited (killed after 15 s) and its status."""
        if self.stopped is None:
            started = time.monotonic()
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.stopped = (time.monotonic() - started, self.proc.returncode)
            self._drain.join(timeout=5)
            if self.logs:
                Path(self.logs).mkdir(parents=True, exist_ok=True)
                (Path(self.logs) / f"{self.label}.log").write_text("\n".join(self.lines) + "\n")
        return self.stopped

    def log_counts(self) -> LogCounts:
        errors = [line for line in self.lines if line.startswith("ERROR")]
        return LogCounts(len(self.lines), len(errors),
                         sum(line.startswith("Traceback") for line in self.lines),
                         errors[0][:160] if errors else "")

    def __enter__(self) -> Server:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---- clients ---------------------------------------------------------------------------------


def open_ws(port: int, source: str = LEGIT, timeout: float = 10.0) -> ClientConnection:
    """A connection from ``source`` (the context entered here: ``close()`` leaves it)."""
    return connect(f"ws://127.0.0.1:{port}", open_timeout=timeout, close_timeout=1.0,
                   max_size=None, compression=None, proxy=None,
                   source_address=(source, 0)).__enter__()


def receive(ws: ClientConnection, timeout: float) -> Any:
    data = ws.recv(timeout=timeout)
    return decode(data if isinstance(data, bytes) else data.encode())


def describe(message: Any) -> str:
    return f"error {message.code}" if isinstance(message, Error) else type(message).__name__.lower()


def hello(ws: ClientConnection, token: object, client: str = "hostile-bench") -> Any:
    """Send a hello (whatever the token's type) and return the answer."""
    ws.send(pack({"type": "hello", "protocol_version": PROTOCOL_VERSION, "token": token,
                  "client": client}))
    return receive(ws, 10.0)


def session(port: int, token: str, source: str = LEGIT, index: int = 0,
            reset: bool = True) -> ClientConnection:
    """An authenticated session (hello, then a reset of episode ``index`` unless not asked)."""
    ws = open_ws(port, source)
    answer = hello(ws, token, "legit" if source == LEGIT else "hostile")
    if not isinstance(answer, Welcome):
        ws.close()
        raise RuntimeError(f"hello from {source} answered {describe(answer)}")
    if reset:
        ws.send(encode(Reset(index=index)))
        answer = receive(ws, 10.0)
        if not isinstance(answer, Ready):
            ws.close()
            raise RuntimeError(f"reset from {source} answered {describe(answer)}")
    return ws


def infer_frame(round_: int, pending: list[list[Any]] | None = None,
                jpeg: bytes | None = None) -> bytes:
    if pending is not None:  # built without encode(): dataclasses.asdict would copy the list
        return pack({"type": "infer", "round": round_, "t": 0.0,
                     "frame": {"pose": [0.0, 0.0, 0.0]}, "pending": pending})
    frame: dict[str, Any] = {"pose": [0.0, 0.0, 0.0]}
    if jpeg is not None:
        frame["rgb_jpeg"] = jpeg
    return encode(Infer(round_, 0.01 * round_, frame, steps_since_last=1))


def ask(ws: ClientConnection, round_: int, timeout: float, jpeg: bytes | None = None) -> Any:
    """One infer (with this JPEG in its frame, if given); its reply (or an error) once it
    comes."""
    ws.send(infer_frame(round_, jpeg=jpeg))
    deadline = time.monotonic() + timeout
    while True:
        message = receive(ws, max(0.0, deadline - time.monotonic()))
        if isinstance(message, Error) or (isinstance(message, Reply)
                                          and message.round == round_):
            return message


def closed_code(exc: ConnectionClosed) -> str:
    return f"close {exc.rcvd.code}" if exc.rcvd is not None else "no close frame"


class Sample(NamedTuple):
    sent: float  # monotonic
    done: float
    ok: bool  # a reply came


class Pinger(threading.Thread):
    """A legitimate session's requests every ``period`` s (a fixed schedule) until stopped."""

    def __init__(self, ws: ClientConnection, period: float, start_round: int = 0,
                 jpeg: bytes | None = None) -> None:
        super().__init__(daemon=True, name="legit-session")
        self.ws = ws
        self.jpeg = jpeg
        self.period = period
        self.round = start_round
        self.samples: list[Sample] = []
        self.failure = ""
        self._halt = threading.Event()

    def run(self) -> None:
        tick = time.monotonic()
        while not self._halt.is_set():
            sent = time.monotonic()
            try:
                message = ask(self.ws, self.round, 10.0, self.jpeg)
            except Exception as exc:  # the session was lost: counted, and the end of it
                self.samples.append(Sample(sent, time.monotonic(), False))
                self.failure = f"{type(exc).__name__}: {exc}"[:120]
                return
            self.samples.append(Sample(sent, time.monotonic(), isinstance(message, Reply)))
            if not isinstance(message, Reply):
                self.failure = describe(message)
            self.round += 1
            tick = max(tick + self.period, time.monotonic())
            self._halt.wait(max(0.0, tick - time.monotonic()))

    def take(self) -> list[Sample]:
        """The samples so far; later ones are counted from now."""
        out, self.samples = self.samples, []
        return out

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=15)


# ---- hostile processes (multiprocessing, forkserver: started from a single-threaded process) --


class Hit(NamedTuple):
    kind: str  # "ready", "frame", "pending", "guess"
    source: str
    start: float  # monotonic: the same clock in every process of this machine
    end: float
    outcome: str  # a close code, an error code, or for "guess" a JSON count of the answers


@cache
def first_frame() -> bytes:
    """A 16 MiB msgpack array of empty maps: its header declares every one of them."""
    n = FIRST_FRAME_BYTES - 5
    return b"\xdd" + struct.pack(">I", n) + b"\x80" * n


@cache
def pending_frame(units: int) -> bytes:
    return infer_frame(0, [["forward", 1]] * units)


def _attacks(repeat: int, stop: ProcessEvent) -> Iterable[int]:
    n = 0
    while (n < repeat) if repeat else not stop.is_set():
        yield n
        n += 1


def hostile_frames(port: int, source: str, repeat: int, nice: int, go: ProcessEvent,
                   stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """Connect, send a 16 MiB first frame, see how the server ends it; ``repeat`` times (0:
    until ``stop``)."""
    os.nice(nice)
    # Reset while it still sends, the sync client logs an "unexpected internal error": ours.
    logging.getLogger("websockets.client").setLevel(logging.CRITICAL)
    payload = first_frame()
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    for _ in _attacks(repeat, stop):
        try:
            ws = open_ws(port, source, timeout=30.0)
        except Exception as exc:
            now = time.monotonic()
            out.put(Hit("frame", source, now, now, f"connect failed: {type(exc).__name__}"))
            time.sleep(0.1)
            continue
        start = time.monotonic()
        outcome = "no answer in 30 s"
        try:
            ws.send(payload)
            message = receive(ws, 30.0)
            outcome = f"answered {describe(message)}"  # a hostile frame must never get one
        except ConnectionClosed as exc:
            outcome = closed_code(exc)
        except OSError as exc:
            outcome = f"reset ({type(exc).__name__})"
        except Exception as exc:
            outcome = f"{type(exc).__name__}"
        out.put(Hit("frame", source, start, time.monotonic(), outcome))
        ws.close()


def hostile_pending(port: int, token: str, source: str, units: int, repeat: int, nice: int,
                    go: ProcessEvent, stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """An authenticated session sending infers whose ``pending`` holds ``units`` units."""
    os.nice(nice)
    payload = pending_frame(units)
    try:
        ws = session(port, token, source)
    except Exception as exc:
        out.put(Hit("ready", source, time.monotonic(), time.monotonic(), f"failed: {exc}"))
        return
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    for _ in _attacks(repeat, stop):
        start = time.monotonic()
        try:
            ws.send(payload)
            outcome = describe(receive(ws, 60.0))
        except ConnectionClosed as exc:
            out.put(Hit("pending", source, start, time.monotonic(), closed_code(exc)))
            return
        except TimeoutError:
            outcome = "no answer in 60 s"
        out.put(Hit("pending", source, start, time.monotonic(), outcome))
    ws.close()


def guesser(port: int, source: str, seconds: float, nice: int, go: ProcessEvent,
            stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """Wrong tokens as fast as the server answers, for ``seconds``: the answers counted."""
    os.nice(nice)
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    start = time.monotonic()
    answers: Counter[str] = Counter()
    while time.monotonic() - start < seconds:
        try:
            ws = open_ws(port, source)
        except Exception as exc:
            answers[f"connect failed: {type(exc).__name__}"] += 1
            continue
        try:
            answers[describe(hello(ws, secrets.token_hex(8)))] += 1
        except ConnectionClosed as exc:
            answers[closed_code(exc)] += 1
        except Exception as exc:
            answers[type(exc).__name__] += 1
        finally:
            ws.close()
    out.put(Hit("guess", source, start, time.monotonic(), json.dumps(answers)))


class Hostiles:
    """Hostile processes: started, waiting until all are ready, let go at once, collected."""

    def __init__(self) -> None:
        self.ctx = multiprocessing.get_context("forkserver")
        self.queue: ProcessQueue[Hit] = self.ctx.Queue()
        self.go = self.ctx.Event()
        self.stop = self.ctx.Event()
        self.procs: list[multiprocessing.process.BaseProcess] = []
        self.hits: list[Hit] = []
        self.not_ready: list[str] = []

    def add(self, target: Callable[..., None], *args: Any) -> None:
        self.procs.append(self.ctx.Process(target=target,
                                           args=(*args, self.go, self.stop, self.queue),
                                           daemon=True))

    def start(self, timeout: float = 60.0) -> None:
        for proc in self.procs:
            proc.start()
        ready, deadline = 0, time.monotonic() + timeout
        while ready < len(self.procs) and time.monotonic() < deadline:
            with contextlib.suppress(Empty):
                hit = self.queue.get(timeout=0.1)
                ready += 1
                if hit.outcome != "ok":
                    self.not_ready.append(f"{hit.source}: {hit.outcome}")

    def release(self) -> float:
        """Let them go; the monotonic time of it."""
        now = time.monotonic()
        self.go.set()
        return now

    def collect(self, timeout: float = 120.0, stop_at: float | None = None) -> list[Hit]:
        """Every hit until the processes end (``stop`` set at ``stop_at`` when given)."""
        deadline = time.monotonic() + timeout
        while any(p.is_alive() for p in self.procs) and time.monotonic() < deadline:
            if stop_at is not None and time.monotonic() >= stop_at:
                self.stop.set()
            with contextlib.suppress(Empty):
                self.hits.append(self.queue.get(timeout=0.05))
        self.stop.set()
        with contextlib.suppress(Empty):
            while True:
                self.hits.append(self.queue.get(timeout=0.2))
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        return self.hits


# ---- reporting -------------------------------------------------------------------------------


def ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f} ms"


def rtts(samples: Iterable[Sample]) -> list[float]:
    return [s.done - s.sent for s in samples if s.ok]


def counts(outcomes: Iterable[str]) -> str:
    return ", ".join(f"{k} x{n}" for k, n in sorted(Counter(outcomes).items())) or "none"


@dataclass(slots=True)
class Scenario:
    name: str
    checks: list[tuple[bool, str]] = field(default_factory=list)
    summary: str = ""

    def check(self, ok: bool, text: str) -> None:
        self.checks.append((bool(ok), text))

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(ok for ok, _ in self.checks)

    def server(self, srv: Server, args: Args) -> tuple[float, int | None]:
        """The checks every server gets: alive until stopped, exit on SIGTERM within the
        limit and with status 0, no traceback or ERROR in its log."""
        self.check(srv.alive(), f"{srv.label} alive until SIGTERM")
        seconds, rc = srv.stop()
        logc = srv.log_counts()
        self.check(seconds < args.sigterm_limit and rc == 0,
                   f"{srv.label} exit {seconds:.2f} s after SIGTERM, status {rc}")
        self.check(logc.tracebacks == 0 and logc.errors == 0,
                   f"{srv.label} log: {logc.errors} ERROR, {logc.tracebacks} tracebacks"
                   + (f" ({logc.first_error})" if logc.first_error else ""))
        return seconds, rc

    def verdict(self) -> None:
        print(f"  verdict: {'PASS' if self.ok else 'FAIL'}: " + "; ".join(
            text + ("" if ok else " <- FAIL") for ok, text in self.checks), flush=True)


# ---- 1. hostile: 16 MiB first frames and oversized pending lists ------------------------------


@dataclass(slots=True)
class AttackRun:
    label: str
    idle: list[Sample]
    during: list[Sample]  # the legitimate requests overlapping the attack window
    phase: list[Sample]  # every legitimate request from the release to the end
    window: tuple[float, float]
    hits: list[Hit]
    rss_idle_kb: int
    rss_peak_kb: int
    cpu_s: float
    stop_s: float
    failure: str
    not_ready: list[str]
    server_checks: list[tuple[bool, str]]


def attack_once(args: Args, token: str, control: bool) -> AttackRun:
    label = "control" if control else "attacked"
    sc = Scenario(label)  # the servers' checks
    with contextlib.ExitStack() as stack:
        a = stack.enter_context(Server(f"hostile-{label}-A", token, args.logs))
        b = stack.enter_context(Server(f"hostile-{label}-B", token, args.logs)) if control \
            else None
        hostiles = Hostiles()
        repeat = 0 if args.flood else args.repeat
        for i in range(args.frames):
            hostiles.add(hostile_frames, a.port, f"127.0.0.{2 + i}", repeat, args.nice)
        for i in range(args.pending):
            hostiles.add(hostile_pending, a.port, token, f"127.0.0.{20 + i}",
                         args.pending_units, repeat, args.nice)
        hostiles.start()  # the pending ones authenticate on A; all then wait for the release
        legit = session((b or a).port, token)
        pinger = Pinger(legit, args.period)
        pinger.start()
        time.sleep(args.idle_s)
        idle = pinger.take()[5:]  # the first requests warm the server up
        rss_idle, cpu0 = a.reset_peak(), a.cpu_s()
        go = hostiles.release()
        hits = hostiles.collect(stop_at=go + args.attack_s if args.flood else None)
        cpu1, peak = a.cpu_s(), a.peak_kb
        time.sleep(0.3)  # a tail after the last hostile answer
        pinger.stop()
        phase = pinger.take()
        attacks = [h for h in hits if h.kind in ("frame", "pending")]
        window = (min((h.start for h in attacks), default=go),
                  max((h.end for h in attacks), default=go))
        during = [s for s in phase if s.done >= window[0] and s.sent <= window[1]]
        stop_s, _ = sc.server(a, args)
        if b is not None:
            sc.server(b, args)
        legit.close()
    return AttackRun(label, idle, during, phase, window, hits, rss_idle, peak, cpu1 - cpu0,
                     stop_s, pinger.failure, hostiles.not_ready, sc.checks)


def scenario_hostile(args: Args, token: str) -> Scenario:
    sc = Scenario("hostile")
    how = (f"in a loop for {args.attack_s:g} s" if args.flood else f"each {args.repeat} times")
    print(f"hostile: {args.frames} x 16 MiB first frame before the hello (from 127.0.0.2-"
          f"{1 + args.frames}) and {args.pending} x {args.pending_units:,}-unit pending list "
          f"(authenticated, from 127.0.0.20-{19 + args.pending}), {how}; hostile processes "
          f"at nice {args.nice}; legitimate session: an infer every {ms(args.period)} from "
          f"127.0.0.1", flush=True)
    runs = [attack_once(args, token, False)]
    if args.control:
        runs.append(attack_once(args, token, True))
    for run in runs:
        idle, during = rtts(run.idle), rtts(run.during)
        where = ("on the attacked server A" if run.label == "attacked"
                 else "on server B (not attacked; A is)")
        print(f"  {run.label:8} legit session {where}: idle p50 {ms(pct(idle, 50))} p99 "
              f"{ms(pct(idle, 99))} (n {len(idle)}) | attack window "
              f"{run.window[1] - run.window[0]:.2f} s: p50 {ms(pct(during, 50))} p99 "
              f"{ms(pct(during, 99))} max {ms(max(during, default=float('nan')))} "
              f"(n {len(during)}) | p50 x{pct(during, 50) / pct(idle, 50):.1f}, "
              f"p99 x{pct(during, 99) / pct(idle, 99):.1f} of idle", flush=True)
    for run in runs:
        frames = [h for h in run.hits if h.kind == "frame"]
        pend = [h for h in run.hits if h.kind == "pending"]
        f_s = [h.end - h.start for h in frames]
        p_s = [h.end - h.start for h in pend]
        print(f"  {run.label:8} server A: RSS {run.rss_idle_kb / 1024:.0f} MiB before the "
              f"attack, peak {run.rss_peak_kb / 1024:.0f} MiB; CPU {run.cpu_s:.2f} s in the "
              f"attack; SIGTERM to exit {run.stop_s:.2f} s", flush=True)
        print(f"  {run.label:8} 16 MiB first frames: {len(frames)} ended after p50 "
              f"{ms(pct(f_s, 50))} max {ms(max(f_s, default=float('nan')))} (client side, "
              f"sending included): {counts(h.outcome for h in frames)}", flush=True)
        print(f"  {run.label:8} {args.pending_units:,}-unit pending: {len(pend)} answered "
              f"after p50 {ms(pct(p_s, 50))} max {ms(max(p_s, default=float('nan')))}: "
              f"{counts(h.outcome for h in pend)}", flush=True)
        times = 1 if args.flood else args.repeat  # with --flood: at least once each
        expected = times * args.frames
        sc.check(not run.not_ready, f"{run.label}: every hostile process started"
                 + (f" (not: {'; '.join(run.not_ready)})" if run.not_ready else ""))
        sc.check(len(frames) >= expected and all(h.outcome in ("close 1009", "no close frame")
                                                 or h.outcome.startswith("reset")
                                                 for h in frames),
                 f"{run.label}: {len(frames)} first frames, each refused (1009 or reset)")
        expected = times * args.pending
        sc.check(len(pend) >= expected and all(h.outcome == "error malformed" for h in pend),
                 f"{run.label}: {len(pend)} pending lists, each answered malformed")
        served = run.idle + run.phase
        sc.check(bool(run.during) and not run.failure and all(s.ok for s in served),
                 f"{run.label}: legit session served ({len(served)} requests"
                 + (f"; {run.failure}" if run.failure else "") + ")")
        growth = (run.rss_peak_kb - run.rss_idle_kb) / 1024
        sc.check(growth <= args.rss_limit_mib, f"{run.label}: server A RSS +{growth:.0f} MiB")
        sc.checks.extend(run.server_checks)
    first = runs[0]
    idle99, att99 = pct(rtts(first.idle), 99), pct(rtts(first.during), 99)
    control = ""
    if len(runs) > 1:
        c_idle99, c_att99 = pct(rtts(runs[1].idle), 99), pct(rtts(runs[1].during), 99)
        control = f", control {ms(c_att99)} (x{c_att99 / c_idle99:.1f})"
    sc.summary = (f"legit p99 {ms(att99)} (x{att99 / idle99:.1f} idle){control}; A peak "
                  f"{first.rss_peak_kb / 1024:.0f} MiB (+"
                  f"{(first.rss_peak_kb - first.rss_idle_kb) / 1024:.0f}), CPU "
                  f"{first.cpu_s:.2f} s")
    return sc


# ---- 2. guess: wrong tokens in a tight loop -------------------------------------------------


def scenario_guess(args: Args, token: str) -> Scenario:
    sc = Scenario("guess")
    source = "127.0.0.9"
    with Server("guess", token, args.logs) as srv:
        hostiles = Hostiles()
        hostiles.add(guesser, srv.port, source, args.guess_s, args.nice)
        hostiles.start()
        go = hostiles.release()
        legit: list[tuple[float, str]] = []
        for k in range(5):  # legitimate hellos spread over the guessing
            time.sleep(max(0.0, go + (k + 0.5) * args.guess_s / 5 - time.monotonic()))
            started = time.monotonic()
            try:
                ws = open_ws(srv.port)
                answer = describe(hello(ws, token, "legit"))
                ws.close()
            except Exception as exc:
                answer = f"{type(exc).__name__}"
            legit.append((time.monotonic() - started, answer))
        hits = hostiles.collect(timeout=args.guess_s + 30)
        guess = [h for h in hits if h.kind == "guess"]
        answers: Counter[str] = Counter(json.loads(guess[0].outcome) if guess else {})
        elapsed = guess[0].end - guess[0].start if guess else float("nan")
        total = sum(answers.values())
        times = [t for t, a in legit if a == "welcome"]
        print(f"guess: wrong tokens from {source} for {args.guess_s:g} s (nice {args.nice}): "
              f"{total} attempts ({total / elapsed:.0f}/s): {counts(answers.elements())}",
              flush=True)
        print(f"  legitimate hellos from {LEGIT} meanwhile: {len(times)} of {len(legit)} "
              f"welcomed, handshake + hello p50 {ms(pct(times, 50))} max "
              f"{ms(max(times, default=float('nan')))}"
              + ("" if len(times) == len(legit) else f" ({counts(a for _, a in legit)})"),
              flush=True)
        sc.check(bool(guess) and answers["welcome"] == 0 and total > 0,
                 f"no wrong token welcomed ({total} tried)")
        sc.check(0 < total <= 3 * args.guess_s + 3,
                 f"wrong tokens answered ever later: {total} in {elapsed:.1f} s "
                 f"({answers['error bad_token']} bad_token)")
        sc.check(len(times) == len(legit), f"{len(times)}/{len(legit)} legitimate hellos "
                                           "welcomed")
        sc.server(srv, args)
    sc.summary = (f"{total / elapsed:.1f} tries/s, {answers['error bad_token']} compared; "
                  f"legit hello max {ms(max(times, default=float('nan')))}")
    return sc


# ---- 3. seed: a reset whose seed is a list --------------------------------------------------


def scenario_seed(args: Args, token: str) -> Scenario:
    sc = Scenario("seed")
    with Server("seed", token, args.logs) as srv:
        ws = session(srv.port, token)
        frame = pack({"type": "reset", "instruction": "", "episode": {},
                      "seed": [1] * SEED_INTS, "index": 0})
        before = srv.reset_peak()
        started = time.monotonic()
        ws.send(frame)
        answer = receive(ws, 60.0)
        took = time.monotonic() - started
        time.sleep(0.05)
        growth = (srv.peak_kb - before) / 1024
        text = answer.message if isinstance(answer, Error) else ""
        still = describe(ask(ws, 0, 10.0))
        ws.close()
        print(f"seed: a reset with a seed of {SEED_INTS:,} integers ({len(frame):,} B) -> "
              f"{describe(answer)} in {ms(took)} ({text[:60]!r}); server peak RSS "
              f"+{growth:.1f} MiB; the session's next infer: {still}", flush=True)
        sc.check(describe(answer) == "error malformed", f"answered {describe(answer)}")
        sc.check(growth <= args.rss_limit_mib, f"RSS +{growth:.1f} MiB")
        sc.check(still == "reply", f"the session served after it ({still})")
        sc.server(srv, args)
    sc.summary = f"{describe(answer)} in {ms(took)}, RSS +{growth:.1f} MiB"
    return sc


# ---- 4. token-type: a token that is not a string -------------------------------------------


def scenario_token_type(args: Args, token: str) -> Scenario:
    sc = Scenario("token-type")
    tokens: list[tuple[str, object]] = [("int", 12345), ("list", [1, 2, 3]), ("nil", None),
                                        ("non-ASCII", "tökén-ünïcødé-✓")]
    seen: list[str] = []
    with Server("token-type", token, args.logs) as srv:
        for i, (what, value) in enumerate(tokens):
            ws = open_ws(srv.port, f"127.0.0.{40 + i}")  # its own address: no backoff
            try:
                answer = describe(hello(ws, value))
                try:
                    receive(ws, 5.0)
                    close = "still open"
                except ConnectionClosed as exc:
                    close = closed_code(exc)
            except ConnectionClosed as exc:
                answer, close = "nothing", closed_code(exc)
            ws.close()
            seen.append(f"{what}: {answer}, {close}")
            sc.check(answer == "error bad_token" and close == "close 1008",
                     f"{what} token: {answer}, {close}")
        ws = session(srv.port, token)
        ws.close()
        print("token-type: hello with a token that is " + "; ".join(seen) +
              "; a right token afterwards: welcomed", flush=True)
        sc.server(srv, args)
    sc.summary = "; ".join(s.split(",")[0] for s in seen)
    return sc


# ---- 5. delay: 1e9 s of simulated model time ------------------------------------------------


def scenario_delay(args: Args, token: str) -> Scenario:
    sc = Scenario("delay")
    with Server("delay", token, args.logs, {"workers": 2, "max_delay_s": args.max_delay},
                slow_index=1) as srv:
        slow = session(srv.port, token, index=1)  # the delay asks 1e9 s for every request
        fast = session(srv.port, token, index=0)
        pinger = Pinger(fast, args.period)
        started = time.monotonic()
        slow.send(infer_frame(0))
        pinger.start()
        try:
            answer = describe(receive(slow, args.max_delay + 10.0))
        except (TimeoutError, ConnectionClosed) as exc:
            answer = type(exc).__name__
        took = time.monotonic() - started
        time.sleep(0.2)
        pinger.stop()
        served = pinger.take()
        lat = rtts(served)
        slow.send(infer_frame(1))  # asleep in a worker again when SIGTERM comes
        time.sleep(0.3)
        print(f"delay: simulated model time 1e9 s for one session (workers=2, max_delay_s="
              f"{args.max_delay:g}): {answer} after {took:.2f} s; another session meanwhile: "
              f"{len(lat)} of {len(served)} answered, p50 {ms(pct(lat, 50))} max "
              f"{ms(max(lat, default=float('nan')))}", flush=True)
        sc.check(answer == "reply" and args.max_delay * 0.9 <= took <= args.max_delay + 1.0,
                 f"capped: {answer} after {took:.2f} s (max_delay_s {args.max_delay:g})")
        sc.check(bool(served) and len(lat) == len(served) and not pinger.failure,
                 f"the other session served: {len(lat)}/{len(served)}")
        stop_s, rc = sc.server(srv, args)
        print(f"  SIGTERM with a worker asleep in it: exit {stop_s:.2f} s, status {rc}",
              flush=True)
        slow.close()
        fast.close()
    sc.summary = (f"{answer} after {took:.2f} s; other session max "
                  f"{ms(max(lat, default=float('nan')))}; SIGTERM {stop_s:.2f} s")
    return sc


# ---- 6. sessions: max_sessions, idle_timeout_s ----------------------------------------------


def wait_closed(ws: ClientConnection, since: float, timeout: float,
                out: dict[int, tuple[float, str]], key: int) -> None:
    try:
        while True:
            receive(ws, timeout)
    except ConnectionClosed as exc:
        reason = exc.rcvd.reason if exc.rcvd is not None else ""
        out[key] = (time.monotonic() - since, f"{closed_code(exc)} {reason!r}")
    except TimeoutError:
        out[key] = (float("nan"), f"still open after {timeout:g} s")


def scenario_sessions(args: Args, token: str) -> Scenario:
    sc = Scenario("sessions")
    n, idle_s = args.max_sessions, args.idle_timeout
    with Server("sessions", token, args.logs,
                {"max_sessions": n, "idle_timeout_s": idle_s}) as srv:
        active = session(srv.port, token)
        pinger = Pinger(active, min(idle_s / 4, 0.25))
        pinger.start()
        closed: dict[int, tuple[float, str]] = {}
        idle_ws, waiters = [], []
        for k in range(n - 1):  # the others: a hello, then nothing
            ws = session(srv.port, token, reset=False)
            waiter = threading.Thread(target=wait_closed,
                                      args=(ws, time.monotonic(), idle_s * 3 + 2, closed, k),
                                      daemon=True)
            waiter.start()
            idle_ws.append(ws)
            waiters.append(waiter)
        extra = open_ws(srv.port)
        try:
            busy = describe(hello(extra, token))
            try:
                receive(extra, 5.0)
                busy_close = "still open"
            except ConnectionClosed as exc:
                busy_close = closed_code(exc)
        except ConnectionClosed as exc:
            busy, busy_close = "nothing", closed_code(exc)
        extra.close()
        for waiter in waiters:
            waiter.join(timeout=idle_s * 3 + 5)
        started = time.monotonic()
        try:
            later = session(srv.port, token, reset=False)
            again, again_s = "welcome", time.monotonic() - started
            later.close()
        except Exception as exc:
            again, again_s = f"{exc}", float("nan")
        time.sleep(max(0.0, idle_s * 0.5))
        pinger.stop()
        reqs = pinger.take()
        after = [t for t, _ in closed.values()]
        print(f"sessions: max_sessions={n}, idle_timeout_s={idle_s:g}: session {n + 1} got "
              f"{busy}, {busy_close}; {len(after)} idle sessions closed after "
              + ", ".join(f"{t:.2f} s" for t in sorted(after))
              + f" ({counts(c for _, c in closed.values())}); "
              f"a new session afterwards: {again} in {ms(again_s)}; the active one: "
              f"{sum(s.ok for s in reqs)}/{len(reqs)} answered", flush=True)
        sc.check(busy == "error busy" and busy_close == "close 1013",
                 f"session {n + 1}: {busy}, {busy_close}")
        sc.check(len(after) == n - 1 and all(idle_s * 0.9 <= t <= idle_s + 1.0 for t in after)
                 and all("1000" in c for _, c in closed.values()),
                 f"idle sessions closed after {min(after, default=float('nan')):.2f}-"
                 f"{max(after, default=float('nan')):.2f} s (idle_timeout_s {idle_s:g})")
        sc.check(again == "welcome", f"a new session welcomed once they closed ({again})")
        sc.check(bool(reqs) and all(s.ok for s in reqs) and not pinger.failure,
                 f"the active session kept and served ({len(reqs)} requests)")
        sc.server(srv, args)
        active.close()
        for ws in idle_ws:
            ws.close()
    sc.summary = (f"extra: {busy}; idle closed after {max(after, default=float('nan')):.2f} s "
                  f"(timeout {idle_s:g} s)")
    return sc


# ---- 7. fds: more idle sockets than descriptors ---------------------------------------------


def scenario_fds(args: Args, token: str) -> Scenario:
    sc = Scenario("fds")
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = args.sockets + 256
    if soft != resource.RLIM_INFINITY and soft < want:  # this process holds them all
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(want, hard), hard))
    with Server("fds", token, args.logs, nofile=args.nofile) as srv:
        ws = session(srv.port, token)
        pinger = Pinger(ws, args.period)
        pinger.start()
        time.sleep(0.5)
        before = rtts(pinger.take())
        socks: list[socket.socket] = []
        connects: list[float] = []
        failed, peak_fds = 0, srv.fds()
        started = time.monotonic()
        for k in range(args.sockets):
            t0 = time.monotonic()
            try:
                socks.append(socket.create_connection(("127.0.0.1", srv.port), timeout=2))
                connects.append(time.monotonic() - t0)
            except OSError:
                failed += 1
            if k % 50 == 0:
                with contextlib.suppress(OSError):
                    peak_fds = max(peak_fds, srv.fds())
        opened_s = time.monotonic() - started
        time.sleep(0.5)
        peak_fds = max(peak_fds, srv.fds())
        slow = sum(t > 0.5 for t in connects)  # a SYN dropped (the listen backlog full), resent
        handshakes: list[float] = []
        answers: list[str] = []
        for _ in range(5):
            t0 = time.monotonic()
            try:
                fresh = session(srv.port, token, reset=False)
                handshakes.append(time.monotonic() - t0)
                answers.append("welcome")
                fresh.close()
            except Exception as exc:
                answers.append(f"{type(exc).__name__}: {exc}"[:80])
        pinger.stop()
        during = pinger.take()
        lat = rtts(during)
        for s in socks:
            s.close()
        logc = srv.log_counts()
        dropped = sum("dropped" in line and "unauthenticated" in line for line in srv.lines)
        exhausted = sum("out of file descriptors" in line for line in srv.lines)
        print(f"fds: server RLIMIT_NOFILE {args.nofile}, max_connections 256: {len(socks)} idle "
              f"sockets opened in {opened_s:.2f} s ({failed} failed; connect p50 "
              f"{ms(pct(connects, 50))}, {slow} over 0.5 s: SYNs resent while the listen "
              f"backlog was full); server fds peak {peak_fds}; the open session: p50 "
              f"{ms(pct(before, 50))} before, max "
              f"{ms(max(lat, default=float('nan')))} during ({len(lat)}/{len(during)} "
              f"answered); 5 new handshake + hello: "
              + ", ".join(ms(t) for t in handshakes)
              + (f" ({counts(answers)})" if len(handshakes) < 5 else ""), flush=True)
        print(f"  server log: {logc.lines} lines, {logc.errors} ERROR, {logc.tracebacks} "
              f"tracebacks, {dropped} 'dropped ... unauthenticated' lines, {exhausted} 'out of "
              f"file descriptors' lines", flush=True)
        sc.check(bool(during) and len(lat) == len(during) and not pinger.failure,
                 f"the open session served ({len(lat)}/{len(during)})")
        sc.check(len(handshakes) == 5, f"{len(handshakes)}/5 new sessions welcomed")
        sc.server(srv, args)
        ws.close()
    sc.summary = (f"session max {ms(max(lat, default=float('nan')))}; new hello max "
                  f"{ms(max(handshakes, default=float('nan')))}; {logc.errors} ERROR")
    return sc


# ---- 8. sigterm: sessions open, workers asleep ----------------------------------------------


def scenario_sigterm(args: Args, token: str) -> Scenario:
    sc = Scenario("sigterm")
    with Server("sigterm", token, args.logs, {"workers": 2}, slow_index=1) as srv:
        slow = [session(srv.port, token, index=1) for _ in range(2)]
        fast = session(srv.port, token, index=0)
        idle = session(srv.port, token, reset=False)
        for ws in slow:
            ws.send(infer_frame(0))  # both workers asleep for max_delay_s (30 s)
        time.sleep(0.3)
        fast.send(infer_frame(0))  # queued behind them
        time.sleep(0.3)
        stop_s, rc = sc.server(srv, args)
        seen = []
        for what, ws in (("slow", slow[0]), ("slow", slow[1]), ("queued", fast), ("idle", idle)):
            try:
                got = describe(receive(ws, 2.0))
                with contextlib.suppress(ConnectionClosed, TimeoutError):
                    receive(ws, 2.0)
            except ConnectionClosed as exc:
                got = closed_code(exc)
            except TimeoutError:
                got = "nothing in 2 s"
            seen.append(f"{what}: {got}")
            ws.close()
        print(f"sigterm: 4 sessions open (2 with a request asleep in the 2 workers' 30 s of "
              f"simulated time, 1 queued behind them, 1 idle): exit {stop_s:.2f} s after "
              f"SIGTERM, status {rc}; the clients saw {'; '.join(seen)}", flush=True)
    sc.summary = f"exit {stop_s:.2f} s, status {rc}"
    return sc


# ---- 9. tls-idle: connections that never finish the TLS handshake ---------------------------

# A TLS record header (handshake, 512 bytes announced), then a ClientHello's type, length and
# version, and nothing more: the server's TLS layer waits for the rest.
CLIENT_HELLO_START = bytes.fromhex("16030102000100" "01fc" "0303")


def make_certificate(folder: Path) -> tuple[Path, Path]:
    """A self-signed EC certificate for 127.0.0.1 (the ``openssl`` command line)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise RuntimeError("tls-idle needs the openssl command line")
    cert, key = folder / "server.crt", folder / "server.key"
    subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt",
                    "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "2", "-subj", "/CN=hostile-bench",
                    "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=30)
    return cert, key


class HealthPoller(threading.Thread):
    """``GET /healthz`` over HTTPS every ``period`` s, each on a new connection (a monitor's
    probe: TCP, TLS and the request), until stopped."""

    def __init__(self, port: int, context: ssl.SSLContext, period: float) -> None:
        super().__init__(daemon=True, name="healthz")
        self.port, self.context, self.period = port, context, period
        self.samples: list[Sample] = []
        self.failure = ""
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            sent = time.monotonic()
            ok = False
            try:
                conn = http.client.HTTPSConnection("127.0.0.1", self.port, timeout=10,
                                                   context=self.context)
                conn.request("GET", "/healthz")
                answer = conn.getresponse()
                ok = answer.status == 200 and json.loads(answer.read()).get("ok") is True
                conn.close()
            except Exception as exc:
                self.failure = f"{type(exc).__name__}: {exc}"[:120]
            self.samples.append(Sample(sent, time.monotonic(), ok))
            self._halt.wait(max(0.0, sent + self.period - time.monotonic()))

    def take(self) -> list[Sample]:
        out, self.samples = self.samples, []
        return out

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=15)


def wss_hello(port: int, token: str, context: ssl.SSLContext) -> tuple[str, float]:
    """A new wss:// session's TLS and WebSocket handshakes and hello: the answer, the time."""
    started = time.monotonic()
    try:
        ws = connect(f"wss://127.0.0.1:{port}", open_timeout=10, close_timeout=1.0,
                     max_size=None, compression=None, proxy=None, ssl=context).__enter__()
        try:
            answer = describe(hello(ws, token, "legit"))
        finally:
            ws.close()
    except Exception as exc:
        answer = f"{type(exc).__name__}: {exc}"[:80]
    return answer, time.monotonic() - started


def idle_sockets(port: int, source: str, n: int, first_bytes: bytes, hold_s: float, nice: int,
                 go: ProcessEvent, stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """``n`` TCP connections from ``source`` that send ``first_bytes`` (maybe none) and then
    nothing, held ``hold_s`` once all are open, then closed."""
    os.nice(nice)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < n + 256:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(n + 256, hard), hard))
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    socks: list[socket.socket] = []
    failed = 0
    start = time.monotonic()
    for _ in range(n):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind((source, 0))
            sock.settimeout(3.0)
            sock.connect(("127.0.0.1", port))
            if first_bytes:
                sock.sendall(first_bytes)
            socks.append(sock)
        except OSError:
            failed += 1
            sock.close()
    opened = time.monotonic()
    out.put(Hit("opened", source, start, opened, json.dumps({"opened": len(socks),
                                                              "failed": failed})))
    time.sleep(hold_s)
    for sock in socks:
        sock.close()
    out.put(Hit("closed", source, opened, time.monotonic(), "ok"))


def tls_phase(srv: Server, poller: HealthPoller, token: str, context: ssl.SSLContext,
              source: str, args: Args, first_bytes: bytes) -> dict[str, Any]:
    """--tls-sockets connections from a hostile process (``idle_sockets``), held
    --tls-hold-s once open: RSS, /healthz and a new session meanwhile, and RSS --tls-settle-s
    after they closed."""
    hostiles = Hostiles()
    hostiles.add(idle_sockets, srv.port, source, args.tls_sockets, first_bytes, args.tls_hold_s,
                 args.nice)
    hostiles.start()
    poller.take()
    rss0 = srv.reset_peak()
    hostiles.release()
    opened: Hit | None = None
    deadline = time.monotonic() + 120
    while opened is None and time.monotonic() < deadline:
        with contextlib.suppress(Empty):
            hit = hostiles.queue.get(timeout=0.05)
            hostiles.hits.append(hit)
            opened = hit if hit.kind == "opened" else None
    time.sleep(min(0.3, args.tls_hold_s / 2))
    answer, took = wss_hello(srv.port, token, context)
    fds = srv.fds()
    hits = hostiles.collect(timeout=60)
    during = poller.take()
    peak = srv.peak_kb
    time.sleep(args.tls_settle_s)
    after = srv.rss_kb()
    info = json.loads(opened.outcome) if opened is not None else {"opened": 0, "failed": 0}
    closed = [h for h in hits if h.kind == "closed"]
    return {"rss0": rss0, "peak": peak, "after": after, **info,
            "opened_s": opened.end - opened.start if opened is not None else float("nan"),
            "during": during, "hello": answer, "hello_s": took, "fds": fds,
            "closed": bool(closed)}


def scenario_tls_idle(args: Args, token: str) -> Scenario:
    sc = Scenario("tls-idle")
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    nofile = min(hard, args.tls_sockets + 1024) if hard != resource.RLIM_INFINITY \
        else args.tls_sockets + 1024
    with tempfile.TemporaryDirectory() as folder:
        cert, key = make_certificate(Path(folder))
        context = ssl.create_default_context(cafile=str(cert))
        with Server("tls-idle", token, args.logs, {"tls_cert": str(cert), "tls_key": str(key)},
                    nofile=nofile) as srv:
            poller = HealthPoller(srv.port, context, args.period)
            poller.start()
            time.sleep(args.idle_s)
            idle = rtts(poller.take()[3:])
            wanted = args.tls_phases.split(",")
            phases = [(what, tls_phase(srv, poller, token, context, source, args, first))
                      for name, what, source, first in (
                          ("idle", "idle", "127.0.0.2", b""),
                          ("hello", "ClientHello started", "127.0.0.3", CLIENT_HELLO_START))
                      if name in wanted]
            poller.stop()
            print(f"tls-idle: wss:// server (max_connections 256, RLIMIT_NOFILE {nofile}); "
                  f"/healthz over HTTPS every {ms(args.period)}, idle p50 {ms(pct(idle, 50))} "
                  f"p99 {ms(pct(idle, 99))} (n {len(idle)})", flush=True)
            for what, ph in phases:
                during, ok = rtts(ph["during"]), [s.ok for s in ph["during"]]
                growth = (ph["peak"] - ph["rss0"]) / 1024
                back = (ph["after"] - ph["rss0"]) / 1024
                print(f"  {args.tls_sockets} sockets from a hostile process, {what}: opened "
                      f"{ph['opened']} in "
                      f"{ph['opened_s']:.2f} s ({ph['failed']} failed), server fds "
                      f"{ph['fds']} a second later; RSS {ph['rss0'] / 1024:.0f} -> peak "
                      f"{ph['peak'] / 1024:.0f} MiB (+{growth:.0f}), "
                      f"{ph['after'] / 1024:.0f} MiB {args.tls_settle_s:g} s after they "
                      f"closed ({back:+.0f}); "
                      f"/healthz meanwhile p50 {ms(pct(during, 50))} p99 "
                      f"{ms(pct(during, 99))} max {ms(max(during, default=float('nan')))} "
                      f"({sum(ok)}/{len(ok)} answered); a new wss session: {ph['hello']} "
                      f"in {ms(ph['hello_s'])}", flush=True)
                sc.check(growth <= args.tls_rss_limit_mib,
                         f"{what}: RSS +{growth:.0f} MiB (limit {args.tls_rss_limit_mib:g})")
                sc.check(back <= args.tls_rss_back_mib,
                         f"{what}: RSS {back:+.0f} MiB once closed (limit "
                         f"{args.tls_rss_back_mib:g})")
                sc.check(bool(ok) and all(ok), f"{what}: /healthz answered {sum(ok)}/{len(ok)}"
                         + (f" ({poller.failure})" if not all(ok) and poller.failure else ""))
                sc.check(ph["hello"] == "welcome", f"{what}: a new session {ph['hello']}")
                sc.check(ph["opened"] > 0 and ph["closed"],
                         f"{what}: {ph['opened']} sockets opened and closed")
            sc.server(srv, args)
    worst = max(phases, key=lambda p: p[1]["peak"] - p[1]["rss0"])[1]
    p99 = max(pct(rtts(p["during"]), 99) for _, p in phases)
    sc.summary = (f"RSS +{(worst['peak'] - worst['rss0']) / 1024:.0f} MiB at worst, "
                  f"{(worst['after'] - worst['rss0']) / 1024:+.0f} once closed; /healthz p99 "
                  f"{ms(p99)}")
    return sc


# ---- 10. pipeline: one session sending as fast as it can ------------------------------------


def _drain(ws: ClientConnection, got: Counter[str]) -> None:
    """Count what the server sends until the connection closes."""
    try:
        while True:
            got[describe(receive(ws, 30.0))] += 1
    except ConnectionClosed as exc:
        got[f"ended: {closed_code(exc)}"] += 1
    except Exception as exc:
        got[f"ended: {type(exc).__name__}"] += 1


def pipeliner(port: int, token: str, source: str, seconds: float, nice: int, go: ProcessEvent,
              stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """Infers pipelined as fast as they can be sent, for ``seconds``; a new session whenever
    the server closes one. The counts: frames sent, sessions, what came back."""
    os.nice(nice)
    logging.getLogger("websockets.client").setLevel(logging.CRITICAL)
    payload = infer_frame(0)
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    start = time.monotonic()
    got: Counter[str] = Counter()
    sent = sessions = 0
    while time.monotonic() - start < seconds:
        try:
            ws = session(port, token, source)
        except Exception as exc:
            got[f"session refused: {exc}"[:60]] += 1
            time.sleep(0.05)
            continue
        sessions += 1
        reader = threading.Thread(target=_drain, args=(ws, got), daemon=True)
        reader.start()
        try:
            while time.monotonic() - start < seconds:
                ws.send(payload)
                sent += 1
        except Exception:
            pass  # closed: the reader says how
        ws.close()
        reader.join(timeout=10)
    out.put(Hit("pipeline", source, start, time.monotonic(),
                json.dumps({"sent": sent, "sessions": sessions, **got})))


def scenario_pipeline(args: Args, token: str) -> Scenario:
    sc = Scenario("pipeline")
    source = "127.0.0.50"
    with Server("pipeline", token, args.logs) as srv:
        hostiles = Hostiles()
        hostiles.add(pipeliner, srv.port, token, source, args.pipeline_s, args.nice)
        hostiles.start()
        legit = session(srv.port, token)
        pinger = Pinger(legit, args.period)
        pinger.start()
        time.sleep(args.idle_s)
        idle = rtts(pinger.take()[5:])
        rss0, cpu0 = srv.reset_peak(), srv.cpu_s()
        hostiles.release()
        hits = hostiles.collect(timeout=args.pipeline_s + 60)
        cpu = srv.cpu_s() - cpu0
        pinger.stop()
        during_samples = pinger.take()
        during = rtts(during_samples)
        found = [h for h in hits if h.kind == "pipeline"]
        got: Counter[str] = Counter(json.loads(found[0].outcome) if found else {})
        sent, sessions = got.pop("sent", 0), got.pop("sessions", 0)
        elapsed = found[0].end - found[0].start if found else float("nan")
        limited = got["error rate_limited"]
        print(f"pipeline: one session from {source} pipelining infers for "
              f"{args.pipeline_s:g} s (nice {args.nice}): {sent:,} frames sent "
              f"({sent / elapsed:,.0f}/s) over {sessions} session(s); back: "
              f"{counts(got.elements())}", flush=True)
        print(f"  legit session: idle p50 {ms(pct(idle, 50))} p99 {ms(pct(idle, 99))} | "
              f"during p50 {ms(pct(during, 50))} p99 {ms(pct(during, 99))} (n {len(during)}) "
              f"| server RSS {rss0 / 1024:.0f} -> peak {srv.peak_kb / 1024:.0f} MiB, CPU "
              f"{cpu:.2f} s", flush=True)
        sc.check(bool(found) and sent > 0, f"the pipeliner ran ({sent} frames)")
        sc.check(sessions > 0 and limited <= 100 * sessions,
                 f"{limited} rate_limited errors for {sessions} session(s): at most 100 each")
        sc.check(bool(during_samples) and all(s.ok for s in during_samples)
                 and not pinger.failure, f"legit session served ({len(during_samples)})")
        growth = (srv.peak_kb - rss0) / 1024
        sc.check(growth <= args.rss_limit_mib, f"RSS +{growth:.0f} MiB")
        sc.server(srv, args)
        legit.close()
    sc.summary = (f"{sent / elapsed:,.0f} frames/s, {limited} rate_limited back over {sessions} "
                  f"session(s); legit p50 {ms(pct(during, 50))} p99 {ms(pct(during, 99))}")
    return sc


# ---- 11. jpeg: big progressive JPEGs from several sessions ----------------------------------


def _picture(width: int, height: int) -> Any:
    """A picture with gradients, a pattern and a little noise (compresses like a photo),
    tiled from one of at most 512x512 pixels."""
    import numpy as np

    w, h = min(width, 512), min(height, 512)
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([x * 255 // w, y * 255 // h, (x ^ y) & 0xFF], -1)
    noise = np.random.default_rng(0).integers(-8, 8, rgb.shape)
    tile = np.clip(rgb + noise, 0, 255).astype(np.uint8)
    return np.tile(tile, (-(-height // h), -(-width // w), 1))[:height, :width]


@cache
def big_jpeg(side: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(_picture(side, side)).save(buf, format="JPEG", quality=80, progressive=True)
    return buf.getvalue()


@cache
def robot_jpeg() -> bytes:
    """A 640x480 camera frame, as a robot sends it."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(_picture(640, 480) // 2 + 64).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


def jpeg_sender(port: int, token: str, source: str, jpeg: bytes, seconds: float, nice: int,
                go: ProcessEvent, stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """An authenticated session sending this JPEG in every infer, one after the other."""
    os.nice(nice)
    try:
        ws = session(port, token, source)
    except Exception as exc:
        out.put(Hit("ready", source, time.monotonic(), time.monotonic(), f"failed: {exc}"))
        return
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    answers: Counter[str] = Counter()
    start = time.monotonic()
    round_ = 0
    while time.monotonic() - start < seconds:
        try:
            answers[describe(ask(ws, round_, 60.0, jpeg))] += 1
        except ConnectionClosed as exc:
            answers[closed_code(exc)] += 1
            break
        except TimeoutError:
            answers["no answer in 60 s"] += 1
            break
        round_ += 1
    ws.close()
    out.put(Hit("jpeg", source, start, time.monotonic(), json.dumps(answers)))


def scenario_jpeg(args: Args, token: str) -> Scenario:
    sc = Scenario("jpeg")
    frame = robot_jpeg()
    results: list[str] = []
    with Server("jpeg", token, args.logs) as srv:
        legit = session(srv.port, token)
        pinger = Pinger(legit, args.period, jpeg=frame)
        pinger.start()
        print(f"jpeg: {args.jpeg_sessions} sessions (127.0.0.60 up, nice {args.nice}) sending "
              f"progressive JPEGs in a closed loop for {args.jpeg_s:g} s per phase; legit "
              f"session: a {len(frame) / 1024:.0f} KiB 640x480 JPEG every {ms(args.period)}",
              flush=True)
        for side in jpeg_sides(args):
            payload = big_jpeg(side)
            time.sleep(args.idle_s)
            idle = rtts(pinger.take()[5:])
            rss0, cpu0 = srv.reset_peak(), srv.cpu_s()
            hostiles = Hostiles()
            for i in range(args.jpeg_sessions):
                hostiles.add(jpeg_sender, srv.port, token, f"127.0.0.{60 + i}", payload,
                             args.jpeg_s, args.nice)
            hostiles.start()
            pinger.take()
            hostiles.release()
            hits = hostiles.collect(timeout=args.jpeg_s + 120)
            cpu = srv.cpu_s() - cpu0
            samples = pinger.take()
            during = rtts(samples)
            answers: Counter[str] = Counter()
            for h in hits:
                if h.kind == "jpeg":
                    answers.update(json.loads(h.outcome))
            growth = (srv.peak_kb - rss0) / 1024
            print(f"  {side}x{side} ({len(payload) / 1024:.0f} KiB): hostile answers "
                  f"{counts(answers.elements())} | legit idle p50 {ms(pct(idle, 50))} p99 "
                  f"{ms(pct(idle, 99))}, during p50 {ms(pct(during, 50))} p99 "
                  f"{ms(pct(during, 99))} (n {len(during)}) | server RSS {rss0 / 1024:.0f} -> "
                  f"peak {srv.peak_kb / 1024:.0f} MiB (+{growth:.0f}), CPU {cpu:.2f} s",
                  flush=True)
            sc.check(not hostiles.not_ready and sum(answers.values()) > 0,
                     f"{side}: the hostile sessions ran ({sum(answers.values())} answers)")
            sc.check(bool(samples) and all(s.ok for s in samples) and not pinger.failure,
                     f"{side}: legit session served ({len(samples)})")
            sc.check(growth <= args.rss_limit_mib, f"{side}: RSS +{growth:.0f} MiB")
            results.append(f"{side}px legit p50 {ms(pct(during, 50))} p99 "
                           f"{ms(pct(during, 99))} +{growth:.0f} MiB")
        pinger.stop()
        sc.server(srv, args)
        legit.close()
    sc.summary = "; ".join(results)
    return sc


# ---- 12. hellos: wrong tokens from the legitimate clients' own address ----------------------


def wrong_hellos(port: int, source: str, period: float, seconds: float, nice: int,
                 go: ProcessEvent, stop: ProcessEvent, out: ProcessQueue[Hit]) -> None:
    """A wrong token every ``period`` s for ``seconds``: the answers counted."""
    os.nice(nice)
    out.put(Hit("ready", source, time.monotonic(), time.monotonic(), "ok"))
    go.wait(120)
    answers: Counter[str] = Counter()
    start = tick = time.monotonic()
    while time.monotonic() - start < seconds:
        try:
            ws = open_ws(port, source)
            try:
                answers[describe(hello(ws, "wrong-" + secrets.token_hex(4)))] += 1
            finally:
                ws.close()
        except ConnectionClosed as exc:
            answers[closed_code(exc)] += 1
        except Exception as exc:
            answers[type(exc).__name__] += 1
        tick += period
        time.sleep(max(0.0, tick - time.monotonic()))
    out.put(Hit("hellos", source, start, time.monotonic(), json.dumps(answers)))


def scenario_hellos(args: Args, token: str) -> Scenario:
    sc = Scenario("hellos")
    with Server("hellos", token, args.logs) as srv:
        legit = session(srv.port, token)
        pinger = Pinger(legit, args.period)
        pinger.start()
        time.sleep(args.idle_s)
        idle = rtts(pinger.take()[5:])
        hostiles = Hostiles()
        hostiles.add(wrong_hellos, srv.port, LEGIT, args.hello_period, args.hello_s, args.nice)
        hostiles.start()
        rss0 = srv.reset_peak()
        go = hostiles.release()
        fresh: list[tuple[str, float]] = []
        runs: list[tuple[str, float]] = []
        k = 0
        while time.monotonic() < go + args.hello_s:
            time.sleep(max(0.0, go + 0.1 + 0.25 * k - time.monotonic()))
            k += 1
            if k % 4 == 0:  # what `livevln run` does: RemoteNavigator.connect()
                started = time.monotonic()
                nav = RemoteNavigator(RemoteConfig(f"ws://127.0.0.1:{srv.port}", token=token))
                try:
                    nav.connect()
                    runs.append(("welcome", time.monotonic() - started))
                except Exception as exc:
                    runs.append((f"{type(exc).__name__}: {exc}"[:100],
                                 time.monotonic() - started))
                finally:
                    nav.close()
                continue
            started = time.monotonic()
            try:
                ws = open_ws(srv.port)
                try:
                    answer = describe(hello(ws, token, "legit"))
                finally:
                    ws.close()
            except Exception as exc:
                answer = type(exc).__name__
            fresh.append((answer, time.monotonic() - started))
        hits = hostiles.collect(timeout=args.hello_s + 30)
        pinger.stop()
        samples = pinger.take()
        during = rtts(samples)
        found = [h for h in hits if h.kind == "hellos"]
        answers: Counter[str] = Counter(json.loads(found[0].outcome) if found else {})
        welcomed = [t for a, t in fresh if a == "welcome"]
        connected = [t for a, t in runs if a == "welcome"]
        print(f"hellos: a wrong token every {ms(args.hello_period)} from {LEGIT} for "
              f"{args.hello_s:g} s: {counts(answers.elements())}", flush=True)
        print(f"  new legitimate sessions from {LEGIT} meanwhile: {len(welcomed)}/{len(fresh)} "
              f"welcomed (handshake + hello p50 {ms(pct(welcomed, 50))} max "
              f"{ms(max(welcomed, default=float('nan')))})"
              + ("" if len(welcomed) == len(fresh) else f", {counts(a for a, _ in fresh)}")
              + f"; RemoteNavigator.connect(): {len(connected)}/{len(runs)} connected "
              f"(max {ms(max((t for _, t in runs), default=float('nan')))})"
              + ("" if len(connected) == len(runs) else
                 f": {'; '.join(sorted({a for a, _ in runs if a != 'welcome'}))}"), flush=True)
        print(f"  open session: idle p50 {ms(pct(idle, 50))} p99 {ms(pct(idle, 99))}, during "
              f"p50 {ms(pct(during, 50))} p99 {ms(pct(during, 99))} (n {len(during)}); server "
              f"RSS {rss0 / 1024:.0f} -> peak {srv.peak_kb / 1024:.0f} MiB", flush=True)
        sc.check(bool(found) and answers["welcome"] == 0 and sum(answers.values()) > 0,
                 f"no wrong token welcomed ({sum(answers.values())} tried)")
        sc.check(bool(fresh) and len(welcomed) == len(fresh),
                 f"{len(welcomed)}/{len(fresh)} legitimate hellos welcomed")
        sc.check(bool(runs) and len(connected) == len(runs),
                 f"RemoteNavigator connected {len(connected)}/{len(runs)}")
        sc.check(bool(samples) and all(s.ok for s in samples) and not pinger.failure,
                 f"the open session served ({len(samples)})")
        sc.server(srv, args)
        legit.close()
    sc.summary = (f"legit hellos {len(welcomed)}/{len(fresh)} welcomed, connect() "
                  f"{len(connected)}/{len(runs)}; open session p99 {ms(pct(during, 99))}")
    return sc


# ---- main -----------------------------------------------------------------------------------


RUNNERS: dict[str, Callable[[Args, str], Scenario]] = {
    "hostile": scenario_hostile, "guess": scenario_guess, "seed": scenario_seed,
    "token-type": scenario_token_type, "delay": scenario_delay,
    "sessions": scenario_sessions, "fds": scenario_fds, "sigterm": scenario_sigterm,
    "tls-idle": scenario_tls_idle, "pipeline": scenario_pipeline, "jpeg": scenario_jpeg,
    "hellos": scenario_hellos,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child_main(argv[1])
    args = parse_args(argv)
    token = secrets.token_hex(16)  # to the servers through their environment only
    names = selected(args)
    print(f"hostile clients: {', '.join(names)}; hostile processes at nice {args.nice}; "
          f"{os.cpu_count()} CPUs", flush=True)
    started = time.monotonic()
    results: list[Scenario] = []
    for name in names:
        t0 = time.monotonic()
        try:
            sc = RUNNERS[name](args, token)
        except Exception as exc:  # a scenario that could not run is a failed one
            sc = Scenario(name)
            sc.check(False, f"the scenario raised {type(exc).__name__}: {exc}")
        sc.verdict()
        sc.summary = f"{sc.summary} ({time.monotonic() - t0:.0f} s)".strip()
        results.append(sc)
    print(f"\n{'scenario':<11} {'verdict':<7} figures")
    for sc in results:
        print(f"{sc.name:<11} {'PASS' if sc.ok else 'FAIL':<7} {sc.summary}")
    failed = [(sc.name, text) for sc in results for ok, text in sc.checks if not ok]
    for name, text in failed:
        print(f"FAILED {name}: {text}")
    print(f"{len(results) - len({n for n, _ in failed})}/{len(results)} scenarios passed in "
          f"{time.monotonic() - started:.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
