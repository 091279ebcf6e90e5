"""Soak: concurrent robot sessions against one ``livevln serve`` process, watched for drift.

Starts ``livevln serve`` in a child process (the navigator and profile below, every model time
times the time scale) and runs ``--sessions`` robots in this process, one thread and one
WebSocket connection each, every one running real-time episodes back to back through the real
driver (``run_realtime_episode``: ``RemoteNavigator``, the simulated robot in real time, the
event log) until ``--minutes`` of profile time have passed (wall time: minutes x time scale);
the episodes under way then finish. With ``--jitter`` every session goes through the fault
proxy of tests/faultproxy.py, adding a uniform random delay to each direction.

Every ``--every`` wall seconds one line (one window): the server's resident memory (VmRSS),
open file descriptors and threads (from /proc/PID), this client's RSS, the window's requests
and their latency p50/p99 in wall ms (the round trip measured around
``RemoteNavigator.infer``; the part of it beyond the simulated model time: queue, transport and
both ends' own work; the server's queue p99), episodes finished, misses, failed rounds,
reconnects and episodes ended in error. At the end: the server's RSS (idle, first, last,
peak), descriptors, latency drift and a verdict (exit status 0 when it passes, 1 when not),
comparing the second window (the first is the warm-up: caches filling) with the last one
before the deadline (after it the sessions finish their last episodes one by one). Nothing is
compared with stored figures: each run measures itself, its start against its end.

    python benchmarks/soak.py                       # 8 sessions, 10 profile minutes at x0.1
    python benchmarks/soak.py --minutes 60 --jitter 0.03 --out runs/soak
    python benchmarks/soak.py --quick                 # 2 sessions for 3 s
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from procstat import pct, proc_status

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.timemodel import load_profile
from livevln.cli.deploy import start_server_process
from livevln.eval.realtime import RunConfig, run_realtime_episode
from livevln.eval.world_runner import WorldCache, WorldConfig
from livevln.ports.navigator import NavReply, NavRequest
from livevln.world.episodes import load_episodes


@dataclass(frozen=True, slots=True)
class Args:
    """The options; each field's ``help`` is its ``--help`` line."""

    sessions: int = field(default=8, metadata={"metavar": "N", "help": (
        "concurrent robot sessions: threads of this process, one connection each")})
    minutes: float = field(default=10.0, metadata={"metavar": "M", "help": (
        "profile minutes during which each session starts episodes (those under way then "
        "finish); the wall time is M x --time-scale: 10 x 0.1 = 1 minute")})
    time_scale: float = field(default=0.1, metadata={"metavar": "X", "help": (
        "wall seconds per profile second, for unit durations and model times alike")})
    every: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "wall seconds between two report lines (one window)")})
    jitter: float = field(default=0.0, metadata={"metavar": "S", "help": (
        "route every session through the fault proxy (tests/faultproxy.py), adding a uniform "
        "random delay of up to S profile seconds to each direction (S x --time-scale of wall "
        "time); 0: connect directly")})
    episodes: int = field(default=8, metadata={"metavar": "N", "help": (
        "the pool: the first N val_unseen episodes (5 per scene), which every session cycles "
        "through from its own offset, episode i always with the seed of index i. A fixed "
        "working set: the caches (scenes, and goal fields of 0.75 MB per episode and seed, "
        "on the server and in each session) fill within the first cycle, so that growth "
        "after it means a leak")})
    navigator: str = field(default="oracle", metadata={"choices": ("oracle", "null"), "help": (
        "what the server hosts: oracle (episodes end at STOP) or null (forward steps from "
        "decoded frames: episodes end at the step limit)")})
    profile: str = field(default="navida-g1", metadata={"metavar": "NAME", "help": (
        "timing profile: the server's model times and the robot's unit durations")})
    runtime: str = field(default="livevln", metadata={"metavar": "NAME", "help": (
        "the runtime variant every robot runs")})
    request_timeout: float = field(default=5.0, metadata={"metavar": "S", "help": (
        "deadline of one inference call, in wall seconds")})
    max_rss_growth: float = field(default=0.10, metadata={"metavar": "F", "help": (
        "verdict: the largest tolerated growth of the server's RSS between the two windows "
        "compared (0.10: 10%%)")})
    max_latency_drift: float = field(default=0.25, metadata={"metavar": "F", "help": (
        "verdict: the largest tolerated growth of the round trip's p50 between the two "
        "windows compared (0.25: 25%%)")})
    seed: int = field(default=0, metadata={"metavar": "N", "help": (
        "run seed: actuation noise, model times, the proxy's jitter")})
    out: str = field(default="", metadata={"metavar": "DIR", "help": (
        "write the event logs and soak.json (every window) there; default: a temporary "
        "folder, deleted at the end")})
    quick: bool = field(default=False, metadata={"help": (
        "a smoke run in seconds, the same server, sessions and episodes at tiny sizes: "
        "--sessions 2 --minutes 0.5 (3 s of wall time) --every 1 --episodes 2 (options given "
        "as well win); the RSS and latency drift are printed, not judged (windows of a second "
        "hold a few requests); tests/test_benchmarks.py runs it")})


QUICK = {"sessions": 2, "minutes": 0.5, "every": 1.0, "episodes": 2}


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        if isinstance(f.default, bool):
            parser.add_argument("--" + f.name, action="store_true", help=f.metadata["help"])
            continue
        shown = "" if f.name == "out" else f" (default: {f.default})"
        parser.add_argument("--" + f.name.replace("_", "-"), type=type(f.default),
                            default=f.default, help=f.metadata["help"] + shown,
                            **{k: v for k, v in f.metadata.items() if k != "help"})
    if parser.parse_args(argv).quick:
        parser.set_defaults(**QUICK)
    args = Args(**vars(parser.parse_args(argv)))
    if min(args.sessions, args.episodes) < 1 or min(args.minutes, args.time_scale,
                                                    args.every) <= 0:
        parser.error("--sessions and --episodes must be >= 1; --minutes, --time-scale and "
                     "--every > 0")
    return args


# ---- what the sessions measure -------------------------------------------------------------


class Request(NamedTuple):
    t: float  # wall clock (monotonic) when the call returned
    rtt: float  # the call's round trip, reconnects included
    model: float  # the simulated model time the server slept (its infer_s; 0 when failed)
    queue: float  # the server's queue: received until a worker took it (0 when failed)
    ok: bool  # a readable reply came


@dataclass(slots=True)
class Ledger:
    """Requests and episodes of every session, stamped with the wall clock (thread-safe)."""

    requests: list[Request] = field(default_factory=list)
    episodes: list[tuple[float, str, int, int, int, str]] = field(default_factory=list)
    failed_rounds: Counter[str] = field(default_factory=Counter)  # why, over all episodes
    session_errors: list[tuple[float, str]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def request(self, rtt: float, timing: dict[str, float], ok: bool) -> None:
        with self.lock:
            self.requests.append(Request(time.monotonic(), rtt, float(timing.get("infer_s", 0)),
                                         float(timing.get("queue_s", 0)), ok))

    def episode(self, entry: dict[str, Any], reconnects: int) -> None:
        m = entry["metrics"]
        with self.lock:
            self.episodes.append((time.monotonic(), entry["outcome"], int(m["n_miss"]),
                                  int(m["n_failed"]), reconnects, entry["reason"]))
            self.failed_rounds.update(re.sub(r"\d+", "N", r["failed"])
                                      for r in entry["rounds"] if r["failed"])

    def window(self, start: float, end: float) -> tuple[list[Any], list[Any], list[Any]]:
        with self.lock:
            return ([r for r in self.requests if start < r[0] <= end],
                    [e for e in self.episodes if start < e[0] <= end],
                    [e for e in self.session_errors if start < e[0] <= end])


class MeasuredRemote(RemoteNavigator):
    """``RemoteNavigator`` that writes each call's round trip into the ledger."""

    def __init__(self, config: RemoteConfig, ledger: Ledger) -> None:
        super().__init__(config)
        self.ledger = ledger

    def infer(self, request: NavRequest) -> NavReply:
        started = time.monotonic()
        reply = super().infer(request)
        self.ledger.request(time.monotonic() - started, reply.timing, reply.readable)
        return reply


def session(k: int, args: Args, url: str, out: Path, deadline: float, ledger: Ledger) -> None:
    """One robot: episodes back to back until the deadline; a failed episode is counted and
    the next one started (the navigator reconnects by itself)."""
    profile = load_profile(args.profile)
    episodes = tuple(load_episodes("val_unseen")[:args.episodes])
    config = RunConfig(server=url, runtimes=(args.runtime,), profile=profile, episodes=episodes,
                       seed=args.seed, time_scale=args.time_scale, out=out / f"session{k}",
                       request_timeout_s=args.request_timeout)
    navigator = MeasuredRemote(RemoteConfig(url, request_timeout_s=args.request_timeout), ledger)
    cache = WorldCache(WorldConfig())
    done, reconnects = 0, 0
    try:
        while time.monotonic() < deadline:
            # Sessions start apart in the pool, then cycle through it; an episode always has
            # the same index (its seed, its log file: the last run of it is kept).
            index = (k * len(episodes) // args.sessions + done) % len(episodes)
            try:
                entry = run_realtime_episode(config, args.runtime, index, episodes[index],
                                             navigator, cache)
            except Exception as exc:  # the server refused the episode, or was unreachable
                with ledger.lock:
                    ledger.session_errors.append((time.monotonic(),
                                                  f"{type(exc).__name__}: {exc}"))
                time.sleep(0.5)
            else:
                ledger.episode(entry, entry["reconnects"] - reconnects)
                reconnects = entry["reconnects"]
            done += 1
    finally:
        navigator.close()
        cache.close()


# ---- the server, from outside ---------------------------------------------------------------


class LogDrain:
    """Reads the server's stderr (a pipe nobody else reads would fill and block it) and counts
    the errors it sent to clients and the tracebacks it logged."""

    def __init__(self, stream: Any) -> None:
        self.lines = 0
        self.errors_sent = 0
        self.tracebacks = 0
        self.last: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: Any) -> None:
        for raw in stream:
            line = raw.decode(errors="replace").rstrip()
            self.lines += 1
            self.errors_sent += " error " in line and " sent" in line
            self.tracebacks += line.startswith("Traceback")
            self.last = [*self.last[-4:], line]


# ---- reporting -----------------------------------------------------------------------------


def drift(first: float, last: float) -> float:
    return (last - first) / first if first > 0 else float("nan")


HEADER = (f"{'wall s':>7} {'profile':>8} {'srv RSS MB':>10} {'fds':>4} {'thr':>4} "
          f"{'cli RSS MB':>10} {'req':>5} {'rtt p50/p99 ms':>15} {'over p50/p99 ms':>16} "
          f"{'queue p99':>9} "
          f"{'ep':>4} {'miss':>5} {'fail':>5} {'recon':>5} {'err':>4}")


def window_line(t: float, steady: bool, args: Args, server: dict[str, int],
                client: dict[str, int], requests: list[Any], episodes: list[Any],
                errors: list[Any]) -> dict[str, Any]:
    rtt = [r.rtt for r in requests if r.ok]
    over = [r.rtt - r.model for r in requests if r.ok]
    queue = [r.queue for r in requests if r.ok]
    row = {
        "wall_s": t, "profile_s": t / args.time_scale, "steady": steady,
        "server": server, "client": client,
        "requests": len(requests), "failed_requests": sum(not r.ok for r in requests),
        "queue_p50": pct(queue, 50), "queue_p99": pct(queue, 99),
        "rtt_p50": pct(rtt, 50), "rtt_p99": pct(rtt, 99),
        "over_p50": pct(over, 50), "over_p99": pct(over, 99),
        "episodes": len(episodes), "misses": sum(e[2] for e in episodes),
        "failed_rounds": sum(e[3] for e in episodes), "reconnects": sum(e[4] for e in episodes),
        "errors": sum(e[1] == "error" for e in episodes) + len(errors),
    }
    print(f"{t:7.1f} {row['profile_s']:8.0f} {server['rss_kb'] / 1024:10.1f} {server['fds']:4d} "
          f"{server['threads']:4d} {client['rss_kb'] / 1024:10.1f} {len(requests):5d} "
          f"{1e3 * row['rtt_p50']:7.1f}/{1e3 * row['rtt_p99']:<7.1f} "
          f"{1e3 * row['over_p50']:8.2f}/{1e3 * row['over_p99']:<7.2f} "
          f"{1e3 * row['queue_p99']:9.2f} {row['episodes']:4d} "
          f"{row['misses']:5d} {row['failed_rounds']:5d} {row['reconnects']:5d} "
          f"{row['errors']:4d}" + ("" if steady else "  (after the deadline: winding down)"),
          flush=True)
    return row


def summarize(args: Args, idle: dict[str, int], rows: list[dict[str, Any]], ledger: Ledger,
              drain: LogDrain) -> bool:
    """The end of the run: start against end, and the verdict. The windows compared are the
    steady ones (every session running: not those after the deadline, when the sessions finish
    their last episodes one by one); the first of them is left out when there are three or
    more, since it holds the warm-up (every session's first reset builds its scene)."""
    steady = [r for r in rows if r["steady"] and r["requests"]] or [r for r in rows
                                                                    if r["requests"]]
    first, last = steady[1 if len(steady) >= 3 else 0], steady[-1]
    which = (f"windows {rows.index(first) + 1} and {rows.index(last) + 1} of {len(rows)}: "
             f"{first['wall_s']:.0f} s and {last['wall_s']:.0f} s")
    rss = [r["server"]["rss_kb"] / 1024 for r in rows]
    fds = [r["server"]["fds"] for r in rows]
    growth = drift(first["server"]["rss_kb"], last["server"]["rss_kb"])
    print(f"\ncompared: {which}")
    print(f"server RSS: {idle['rss_kb'] / 1024:.1f} MB idle, {rss[0]:.1f} MB after the first "
          f"window, {first['server']['rss_kb'] / 1024:.1f} MB compared first, "
          f"{last['server']['rss_kb'] / 1024:.1f} MB compared last ({growth:+.1%}), "
          f"{rss[-1]:.1f} MB at the end, peak {max(rss):.1f} MB")
    print(f"server fds: {idle['fds']} idle, {first['server']['fds']} first, "
          f"{last['server']['fds']} last, peak {max(fds)}, {fds[-1]} at the end; threads "
          f"{idle['threads']} idle, {first['server']['threads']} first, "
          f"{last['server']['threads']} last; client RSS {first['client']['rss_kb'] / 1024:.1f}"
          f" -> {last['client']['rss_kb'] / 1024:.1f} MB")
    for key, label in (("rtt", "round trip"), ("over", "beyond the model time")):
        print(f"latency {label}: first p50 {1e3 * first[key + '_p50']:.2f} ms, p99 "
              f"{1e3 * first[key + '_p99']:.2f} ms; last p50 {1e3 * last[key + '_p50']:.2f} ms, "
              f"p99 {1e3 * last[key + '_p99']:.2f} ms (drift p50 "
              f"{drift(first[key + '_p50'], last[key + '_p50']):+.1%}, p99 "
              f"{drift(first[key + '_p99'], last[key + '_p99']):+.1%})")
    with ledger.lock:
        episodes, requests = list(ledger.episodes), list(ledger.requests)
        session_errors = list(ledger.session_errors)
        failed_rounds = ledger.failed_rounds.most_common(4)
    outcomes = {o: sum(e[1] == o for e in episodes) for o in sorted({e[1] for e in episodes})}
    all_rtt = [r.rtt for r in requests if r.ok]
    all_queue = [r.queue for r in requests if r.ok]
    print(f"episodes: {len(episodes)} {outcomes}, {sum(e[2] for e in episodes)} misses, "
          f"{sum(e[3] for e in episodes)} failed rounds, {sum(e[4] for e in episodes)} "
          f"reconnects, {len(session_errors)} episodes that could not start; "
          f"{len(requests)} requests, round trip p50 {1e3 * pct(all_rtt, 50):.1f} ms, p99 "
          f"{1e3 * pct(all_rtt, 99):.1f} ms over all")
    print(f"server queue (a request waiting for a free worker): "
          f"p50 {1e3 * pct(all_queue, 50):.2f} ms, p99 {1e3 * pct(all_queue, 99):.2f} ms")
    for reason, n in failed_rounds:
        print(f"  failed rounds: {n} x {reason}")
    print(f"server log: {drain.lines} lines, {drain.errors_sent} errors sent to clients, "
          f"{drain.tracebacks} tracebacks")
    for reason in sorted({e[5] for e in episodes if e[1] == "error"} |
                         {e[1] for e in session_errors})[:5]:
        print(f"  error: {reason}")
    latency = drift(first["rtt_p50"], last["rtt_p50"])
    errors = sum(e[1] == "error" for e in episodes) + len(session_errors) + drain.tracebacks
    fd_first, fd_last = first["server"]["fds"], last["server"]["fds"]
    drift_judged = not args.quick  # windows of a second: a few requests, no drift to judge
    checks = [
        (growth <= args.max_rss_growth, f"server RSS {growth:+.1%} "
                                        f"(limit {args.max_rss_growth:+.0%})", drift_judged),
        (fd_last <= fd_first, f"server fds {fd_first} -> {fd_last}", True),
        (latency <= args.max_latency_drift, f"round trip p50 {latency:+.1%} "
                                            f"(limit {args.max_latency_drift:+.0%})",
         drift_judged),
        (errors == 0, f"{errors} episodes in error or tracebacks", True),
    ]
    ok = all(passed for passed, _, judged in checks if judged)
    print(f"verdict: {'PASS' if ok else 'FAIL'}: " + "; ".join(
        text + ("" if passed else " <- FAIL") if judged else f"{text}: not judged with --quick"
        for passed, text, judged in checks))
    return ok


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    profile = load_profile(args.profile)
    proc, port = start_server_process(args.profile, args.time_scale, preset=profile.navigator,
                                      navigator=args.navigator)
    drain = LogDrain(proc.stderr)
    url, proxy = f"ws://127.0.0.1:{port}", None
    if args.jitter > 0:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
        from faultproxy import FaultProxy

        proxy = FaultProxy(port, seed=args.seed)
        proxy.start()
        proxy.set(jitter_s=args.jitter * args.time_scale)
        url = proxy.url
    tmp = None if args.out else tempfile.TemporaryDirectory(prefix="livevln-soak-")
    out = Path(args.out or (tmp.name if tmp else "."))
    wall = args.minutes * 60 * args.time_scale
    print(f"soak: {args.sessions} sessions x {args.runtime} on {args.episodes} episodes "
          f"against `livevln serve --navigator {args.navigator} --profile {args.profile}` "
          f"(pid {proc.pid}) at "
          f"x{args.time_scale}, {args.minutes:g} profile minutes = {wall:.0f} s of wall time"
          + (f", through the fault proxy (jitter up to {args.jitter:g} profile s each way)"
             if proxy else "") + f"; a line every {args.every:g} s", flush=True)
    ledger = Ledger()
    idle = proc_status(proc.pid)
    started = time.monotonic()
    deadline = started + wall
    threads = [threading.Thread(target=session, args=(k, args, url, out, deadline, ledger),
                                name=f"soak-session{k}", daemon=True)
               for k in range(args.sessions)]
    rows: list[dict[str, Any]] = []
    print(HEADER, flush=True)
    try:
        for thread in threads:
            thread.start()
        mark = started
        while any(t.is_alive() for t in threads):
            for thread in threads:
                thread.join(timeout=max(0.0, mark + args.every - time.monotonic()))
            now = time.monotonic()
            if now - mark < args.every and any(t.is_alive() for t in threads):
                continue
            rows.append(window_line(now - started, now <= deadline + 0.05 * args.every, args,
                                    proc_status(proc.pid),
                                    proc_status("self"), *ledger.window(mark, now)))
            mark = now
    finally:
        proc.terminate()
        proc.wait(timeout=15)
        if proxy is not None:
            proxy.close()
    ok = summarize(args, idle, rows, ledger, drain) if any(r["requests"] for r in rows) \
        else False
    if args.out:
        (out / "soak.json").write_text(json.dumps({"args": dataclasses.asdict(args),
                                                   "idle": idle, "windows": rows}, indent=1))
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
