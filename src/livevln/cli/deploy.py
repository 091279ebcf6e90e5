"""The deployment commands: ``serve``, ``run`` and ``loopback`` (server and client on one host)."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from livevln import __version__
from livevln.cli.console import make_console
from livevln.core.errors import ConfigError
from livevln.core.text import printable

if TYPE_CHECKING:
    from livevln.adapters.transport.ray_serve import ScaleOut
    from livevln.cli.live import LiveStatus


def serve(navigator: str, preset: str, host: str, port: int, token: str,
          profile: str | None, time_scale: float, max_frame_bytes: int, workers: int,
          model: str | None = None, cert: Path | None = None, key: Path | None = None,
          batch_window_s: float = 0.0, max_batch: int = 1,
          scale_out: ScaleOut | None = None, log_level: str = "info") -> int:
    """``livevln serve``: one server in this process, or with ``scale_out`` replicas on Ray
    Serve behind one endpoint (``serve_on_ray``); logs on stderr from ``log_level`` up."""
    import asyncio

    import livevln.eval.served  # noqa: F401  (registers the world's oracle; no simulator yet)
    from livevln.adapters.navigators.served import (
        BATCHED,
        INPUTS,
        SERVED,
        build_factory,
        profile_delay,
    )
    from livevln.adapters.timemodel.profile import load_profile
    from livevln.adapters.transport.server import NavigatorServer, ServerConfig

    if navigator not in SERVED:
        raise ConfigError(f"unknown navigator {navigator!r}; servable: {', '.join(SERVED)}")
    if batch_window_s > 0 and max_batch == 1:
        raise ConfigError("--batch-window-ms needs --max-batch K > 1 (1: no batching)")
    if max_batch > 1 and navigator not in BATCHED:
        print(f"livevln serve: the {navigator} navigator has no batch entry point: "
              "--max-batch changes nothing, its requests are answered one by one",
              file=sys.stderr)
    if scale_out is None or scale_out.address == "local":
        check_listen(host, port)  # a cluster's proxies listen on its nodes, not here
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"livevln serve: {exposure(host, bool(token), cert is not None)}",
              file=sys.stderr)
    if profile is None and navigator in ("oracle", "null"):
        print(f"livevln serve: the {navigator} navigator answers at once and no --profile "
              "adds model time: robots will see no inference latency, unlike any real "
              "model's server (pass --profile navida-g1 to simulate one)", file=sys.stderr)
    delay = None if profile is None else profile_delay(load_profile(profile), time_scale)

    level = logging.getLevelName(log_level.upper())
    # debug is livevln's own: the libraries' debug lines (every frame of websockets) stay out
    logging.basicConfig(level=max(level, logging.INFO), format=LOG_FORMAT)
    logging.getLogger("livevln").setLevel(level)
    # websockets says at INFO each plain HTTP answer (every /healthz probe, every scrape):
    # from warning up only, its failures; livevln logs its own listening and sessions
    logging.getLogger("websockets").setLevel(max(level, logging.WARNING))
    if scale_out is not None:  # the replicas build the navigator (and load a model) there
        from livevln.adapters.transport.ray_serve import ReplicaSpec, serve_on_ray

        return serve_on_ray(ReplicaSpec(navigator, preset, token=token, delay=delay,
                                        max_frame_bytes=max_frame_bytes, workers=workers,
                                        model=model, max_batch=max_batch,
                                        batch_window_s=batch_window_s,
                                        sessions=scale_out.sessions_per_replica,
                                        factory=SERVED[navigator]), scale_out)
    nav_preset, factory = build_factory(navigator, preset, {"model": model})
    server = NavigatorServer(ServerConfig(navigator, nav_preset, factory, host=host, port=port,
                                          token=token, max_frame_bytes=max_frame_bytes,
                                          tls_cert=cert, tls_key=key,
                                          workers=workers, delay=delay,
                                          # announced in the welcome: a run at another
                                          # scale refuses the server
                                          time_scale=None if delay is None else time_scale,
                                          inputs=INPUTS[navigator],
                                          batch_window_s=batch_window_s,
                                          max_batch=max_batch))
    try:
        asyncio.run(server.serve())
    except OSError as exc:  # the port was taken since check_listen
        raise ConfigError(f"--host {host} --port {port}: cannot listen there "
                          f"({_bind_error(exc, port)})") from None
    print("livevln serve: stopped", file=sys.stderr)
    return 0


def exposure(host: str, token: bool, tls: bool) -> str:
    """What listening on ``host`` (not loopback) lets other hosts do, with or without a token
    and TLS: the line ``serve`` prints at start."""
    if not token:
        return (f"warning: listening on {host} without --token: every host that reaches it "
                "can drive the navigator" + ("" if tls else ", and frames cross the network "
                                              "unencrypted"))
    if not tls:
        return (f"warning: listening on {host}: sessions need the token, but without "
                "--cert/--key the token and the frames cross the network unencrypted "
                "(anyone on the path can read and reuse it)")
    return (f"listening on {host} with TLS (wss://): only clients that send the token open "
            "sessions; GET /healthz and /metrics answer every host that reaches it")


LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s %(message)s"
"""``livevln serve``'s log lines: time, level name, logger, message."""


def check_listen(host: str, port: int) -> None:
    """Bind ``host:port`` once and let go, as the server will (every address the host has), so
    that an unknown host, an address of another machine or a busy port is one line before
    anything starts."""
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                       flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host!r}: unknown host ({exc.strerror})") from None
    for family, kind, proto, _, address in addresses:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio does
            try:
                sock.bind(address)
            except OSError as exc:
                raise ConfigError(f"--host {host} --port {port}: cannot listen there "
                                  f"({_bind_error(exc, port)})") from None


def _bind_error(exc: OSError, port: int) -> str:
    if exc.errno == errno.EADDRINUSE:
        return f"port {port} is in use, by another server?"
    if exc.errno == errno.EADDRNOTAVAIL:
        return "not an address of this machine"
    if exc.errno == errno.EACCES:
        return "permission denied: ports below 1024 need privileges"
    return exc.strerror or str(exc)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.1)
    raise ConfigError(f"the server on port {port} did not become healthy in {timeout_s:.0f} s")


def start_server_process(profile: str, time_scale: float, port: int | None = None,
                         token: str = "", preset: str = "navida", navigator: str = "oracle"
                         ) -> tuple[subprocess.Popen[bytes], int]:
    """``livevln serve`` in a child process on loopback, once healthy: (process, port)."""
    port = port or _free_port()
    cmd = [sys.executable, "-m", "livevln.cli.main", "serve", "--navigator", navigator,
           "--preset", preset, "--port", str(port), "--profile", profile,
           "--time-scale", str(time_scale)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if token:
        env["LIVEVLN_TOKEN"] = token  # not on the command line, where `ps` shows it
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env)
    try:
        wait_healthy(port)
    except ConfigError:
        proc.kill()
        raise
    return proc, port


def run(server: str, runtimes: tuple[str, ...], profile_name: str, split: str, episodes: int,
        seed: int, time_scale: float, token: str, out: Path, command: str, robot: str = "sim",
        robot_url: str = "", step_limit: int = 500, motion: str = "discrete",
        fmt: str = "table", quiet: bool = False, ca: Path | None = None,
        reconnect_s: float = 0.0, record_mcap: Path | None = None) -> int:

    from livevln.adapters.timemodel.profile import load_profile
    from livevln.deploy.motion import parse_mode
    from livevln.eval.realtime import RunConfig, run_realtime
    from livevln.eval.report import write_tables
    from livevln.eval.tables import render_tables, tables_for
    from livevln.world.episodes import check_episodes, load_episodes

    profile = load_profile(profile_name)
    chosen = tuple(load_episodes(split)[:episodes])
    check_episodes(chosen)  # before anything connects
    console = make_console(stderr=fmt != "table")
    with live_status(quiet) as live:
        config = RunConfig(server=server, runtimes=runtimes, profile=profile, episodes=chosen,
                           seed=seed, time_scale=time_scale, token=token, out=out, robot=robot,
                           robot_url=robot_url, step_limit=step_limit,
                           motion=parse_mode(motion), observer=live, ca_file=ca,
                           reconnect_s=reconnect_s, record_mcap=record_mcap)
        doc = run_realtime(config)
    _write_manifest(out, {profile.name: doc}, command, split, seed)
    write_tables(out, {profile.name: doc}, heading="livevln run tables")
    failed = [e for entry in doc["runtimes"].values() for e in entry["episodes"]
              if e["outcome"] == "error"]
    with _said(doc, out):
        render_tables(tables_for(doc), fmt, make_console())
        for e in failed:
            # The reason may be a server's or a robot's words: no markup, no control characters.
            reason = printable(str(e["reason"]))
            console.print(f"episode {e['episode_id']} ended in error: {reason}", style="red",
                          markup=False)
        for fault in doc.get("faults", []):
            print(f"livevln run: {printable(fault)}", file=sys.stderr)
        console.print(f"results and JSONL event logs in {out}/")
        if record_mcap is not None:
            console.print(f"MCAP recording of the episodes in {record_mcap}")
    return _exit_code(doc, 1 if failed or doc.get("faults") else 0)


@contextlib.contextmanager
def _said(doc: dict[str, Any], out: Path) -> Iterator[None]:
    """What a run prints once its files are written; after an interrupt, the line that says
    so, and nothing fails for want of a terminal (SIGHUP: the session that had it is gone)."""
    interrupted = doc.get("interrupted")
    try:
        yield
        if interrupted:
            print(f"livevln: interrupted by {interrupted}: the robot was halted; what was "
                  f"measured is in {out}/ (JSON, tables.md, manifest.json, logs/)",
                  file=sys.stderr)
    except OSError:
        if not interrupted:
            raise


def _exit_code(doc: dict[str, Any], code: int) -> int:
    """128 + the signal's number for a run cut short by one (130 Ctrl-C, 143 SIGTERM, 129
    SIGHUP), else ``code``."""
    interrupted = doc.get("interrupted")
    return 128 + int(signal.Signals[interrupted]) if interrupted else code


@contextlib.contextmanager
def live_status(quiet: bool) -> Iterator[LiveStatus]:
    """The live status line on stderr while a real-time run goes, warnings printed through it
    (so they do not garble the line)."""
    from livevln.cli.live import LiveStatus

    with LiveStatus(quiet=quiet) as live:
        handler = live.log_handler()
        root = logging.getLogger()
        root.addHandler(handler)
        try:
            yield live
        finally:
            root.removeHandler(handler)


def run_field(server: str, runtimes: tuple[str, ...], profile_name: str,
              instructions: tuple[str, ...], robot: str, robot_url: str, ros2: dict[str, Any],
              seed: int, time_scale: float, token: str, out: Path, command: str,
              step_limit: int = 500, motion: str = "discrete", fmt: str = "table",
              quiet: bool = False, ca: Path | None = None, reconnect_s: float = 0.0,
              record_mcap: Path | None = None) -> int:
    """A real robot: no world, continuity metrics; 1 when an episode ended in a fault."""
    from livevln.adapters.timemodel.profile import load_profile
    from livevln.deploy.field import FieldConfig, failed
    from livevln.deploy.field import run_field as run_episodes
    from livevln.deploy.motion import parse_mode
    from livevln.eval.report import write_tables
    from livevln.eval.tables import render_tables, tables_for

    console = make_console(stderr=fmt != "table")
    with live_status(quiet) as live:
        config = FieldConfig(server=server, runtimes=runtimes,
                             profile=load_profile(profile_name), instructions=instructions,
                             robot=robot, robot_url=robot_url, ros2=ros2, seed=seed,
                             time_scale=time_scale, token=token, out=out,
                             step_limit=step_limit, motion=parse_mode(motion), observer=live,
                             ca_file=ca, reconnect_s=reconnect_s, record_mcap=record_mcap)
        doc = run_episodes(config)
    _write_manifest(out, {config.profile.name: doc}, command, "field", seed)
    write_tables(out, {config.profile.name: doc}, heading="livevln run tables")
    bad = [e for entry in doc["runtimes"].values() for e in entry["episodes"] if failed(e)]
    with _said(doc, out):
        render_tables(tables_for(doc), fmt, make_console())
        for e in bad:
            print(f"livevln run: episode {e['episode'] + 1} ({e['instruction'][:40]!r}) ended "
                  f"in error: {printable(episode_error(e))}", file=sys.stderr)
        for fault in doc.get("faults", []):
            print(f"livevln run: {printable(fault)}", file=sys.stderr)
        console.print(f"results and JSONL event logs in {out}/")
        if record_mcap is not None:
            console.print(f"MCAP recording of the episodes in {record_mcap}")
    return _exit_code(doc, 1 if bad or doc.get("faults") else 0)


_FAULT = re.compile(r"(.+?): [A-Z]\w*: (.+)", re.S)  # "halt failed: RobotError: <cause>"


def episode_error(entry: dict[str, Any]) -> str:
    """Why an episode failed, each cause said once: the robot faults after its reason that
    fail the same way (a base with no odometry fails the reset, the halt and the last
    odometry reading with one message) are named, not repeated."""
    said = [entry["reason"] or ""]
    same: list[str] = []
    for fault in entry.get("robot_faults", []):
        match = _FAULT.fullmatch(fault)
        head, cause = (match.group(1), match.group(2)) if match else (fault, fault)
        if any(cause in text for text in said):
            same.append(head)
        else:
            said.append(fault)
    why = "; ".join(text for text in said if text)
    return f"{why} ({', '.join(same)}: the same)" if same else why


def _write_manifest(out: Path, docs: dict[str, Any], command: str, split: str, seed: int) -> None:
    from livevln.files.atomic import run_folder, write_text

    write_text(run_folder(out, "--out") / "manifest.json", json.dumps({
        "command": command, "livevln_version": __version__, "profiles": list(docs),
        "config": {"split": split, "seed": seed}}, indent=1))


COMPARE = ("n_round", "t_execution", "t_wait", "t_episode", "eta_wait", "n_pause", "l_gap",
           "sr", "spl")


def loopback(runtimes: tuple[str, ...], profile_name: str, episodes: int, seed: int,
             time_scale: float, out: Path, command: str, motion: str = "discrete",
             quiet: bool = False) -> int:
    """Start a server process and a client on loopback, then compare with virtual time (the
    same motion mode in both)."""
    from rich.table import Table

    from livevln.adapters.timemodel.profile import load_profile
    from livevln.deploy.motion import parse_mode
    from livevln.eval.bench import BenchConfig, run_bench
    from livevln.eval.realtime import check_logs
    from livevln.eval.world_runner import WorldConfig
    from livevln.motion.chain import MotionMode
    from livevln.world.sim import Noise

    console = make_console()
    mode = parse_mode(motion)
    profile = load_profile(profile_name)
    if mode is MotionMode.CONTINUOUS:
        profile.require_motion()  # refused before a server is started
    proc, port = start_server_process(profile_name, time_scale, preset=profile.navigator)
    console.print(f"server pid {proc.pid} on ws://127.0.0.1:{port} (healthy)")
    started = time.perf_counter()
    try:
        code = run(f"ws://127.0.0.1:{port}", runtimes, profile_name, "val_unseen", episodes,
                   seed, time_scale, "", out, command, motion=motion, quiet=quiet)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    if code > 128:  # interrupted (its files written): no comparison
        return code
    wall = time.perf_counter() - started
    realtime = json.loads((out / f"{profile.name}.json").read_text())
    # The velocity robot integrates its commands exactly: compare with a world without
    # actuation noise, or the two runs take different paths and differ for that alone.
    world = WorldConfig(actuation=Noise(0.0, 0.0, 0.0)) if mode is MotionMode.CONTINUOUS \
        else WorldConfig()
    docs, _ = run_bench(BenchConfig(runtimes=runtimes, profiles=(profile_name,),
                                    split="val_unseen", episodes=episodes, seed=seed,
                                    motion=mode, world=world))
    virtual = docs[profile.name]
    table = Table(title=f"Real time (x{time_scale}, {wall:.0f} s of wall time) vs virtual time, "
                        f"{profile.name}, {motion} motion, {episodes} episodes")
    for header in ("runtime", "metric", "real time", "virtual", "difference"):
        table.add_column(header, justify="left" if header in ("runtime", "metric") else "right")
    worst = 0.0
    for name in runtimes:
        rt = realtime["runtimes"][name]["episode_mean"]
        vt = virtual["runtimes"][name]["episode_mean"]
        for key in COMPARE:
            a, b = rt[key], vt[key]
            rel = (a - b) / b if abs(b) > 1e-9 else 0.0
            if key in ("n_round", "t_execution", "t_episode") or (key == "t_wait"
                                                                  and name == "blocking"):
                worst = max(worst, abs(rel))
            table.add_row(name, key, f"{a:.3f}", f"{b:.3f}", f"{rel:+.1%}")
    console.print(table)
    console.print(f"largest relative difference on rounds, execution, episode time and "
                  f"blocking's waiting: {worst:.1%}")
    logs = check_logs(out, realtime)
    console.print(f"event logs: {logs['round_lines']} round lines, "
                  f"{logs['stale_round_lines']} differ from the client's records; metrics "
                  f"rebuilt from the logs equal the client's in {logs['metrics_equal']} of "
                  f"{logs['episodes']} episodes")
    from livevln.files.atomic import write_text

    write_text(out / "comparison.json", json.dumps({"realtime": realtime["runtimes"] and {
        n: realtime["runtimes"][n]["episode_mean"] for n in runtimes},
        "virtual": {n: virtual["runtimes"][n]["episode_mean"] for n in runtimes},
        "worst_relative": worst, "wall_s": wall, "logs": logs}, indent=1))
    return code

