"""Batching in the real navigator server: throughput and latency, batched against unbatched.

Builds the tiny random Qwen2.5-VL (``save_tiny_model``: about 200k parameters, untrained) and
starts two ``livevln serve --navigator hf-qwen-vl`` processes on loopback, on the CPU: one
without batching, one with ``--max-batch 8 --batch-window-ms 10``. For 1, 2, 4 and 8
concurrent sessions (threads of this process, one connection each, each sending its next
request as soon as its reply is in: a closed loop), each server in turn gets the same
requests (a seeded 320x240 frame per request, so that both see the same episodes), and the
whole sweep is repeated ``--repeats`` times, so that both servers sample the same moments of a
shared machine: throughput (requests/s from the first send to the last reply, summed over the
repeats), the client's round trip p50 and p99, and the mean batch size (the replies'
``timing["batch"]``). Each server runs torch on one thread (``--torch-threads``): with two
threads on two loaded cores a descheduled OpenMP thread made single passes 30x slower.

Verdicts (exit 1 when one fails): the batched server's answers are the unbatched one's,
request for request (greedy decoding); with 8 sessions it serves at least 1.5x the requests
per second (not judged with ``--quick``: too few requests); the server's only session does not
wait out the window (its queue p50 under half the window).

The tiny model on a CPU is no GPU: its forward pass is mostly Python and launch overhead, so
batching pays here for other reasons than on a GPU (where a pass reads the weights once for
every row); read the table as what the server's batching costs and saves, not as a model's.

    python benchmarks/batching.py                 # about a minute and a half on 2 cores
    python benchmarks/batching.py --requests 48 --window-ms 5
    python benchmarks/batching.py --quick         # 2 requests per session, 1 repeat
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from procstat import pct

from livevln.adapters.navigators.hf_qwen import save_tiny_model
from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.transport.protocol import Reset
from livevln.cli.deploy import wait_healthy
from livevln.core.units import FORWARD
from livevln.ports.navigator import NavReply, NavRequest, Observation

SESSIONS = (1, 2, 4, 8)


@dataclass(slots=True)
class Run:
    """One server, one number of sessions: what the clients saw."""

    wall_s: float = 0.0
    latency_s: list[float] = field(default_factory=list)
    batch: list[float] = field(default_factory=list)
    queue_s: list[float] = field(default_factory=list)  # the server's: receipt to pass start
    answers: dict[tuple[int, int, int], tuple[object, ...]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return len(self.latency_s) / self.wall_s if self.wall_s else 0.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_servers(model: Path, folder: Path, modes: dict[str, list[str]], threads: int
                  ) -> dict[str, tuple[subprocess.Popen[bytes], str]]:
    """One ``serve`` process per mode, all started before the first is waited for (each
    loads torch and the model), once every one is healthy: {mode: (process, URL)}."""
    servers: dict[str, tuple[subprocess.Popen[bytes], str]] = {}
    ports = {}
    try:
        for name, batching in modes.items():
            ports[name] = port = free_port()
            cmd = [sys.executable, "-m", "livevln.cli.main", "serve", "--navigator",
                   "hf-qwen-vl", "--model", str(model), "--port", str(port), *batching]
            with open(folder / f"{name}.log", "wb") as out:
                proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=out,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1",
                                             "OMP_NUM_THREADS": str(threads)})
            servers[name] = (proc, f"ws://127.0.0.1:{port}")
        for port in ports.values():
            wait_healthy(port, timeout_s=60)
    except Exception:
        for proc, _ in servers.values():
            proc.kill()
        raise
    return servers


def nav_request(session: int, i: int) -> NavRequest:
    rng = np.random.default_rng(1000 * session + i)
    rgb = (rng.random((240, 320, 3)) * 255).astype(np.uint8)
    return NavRequest(i, Observation(i, 0.1 * i, {"rgb": rgb}, 1),
                      pending=(FORWARD,) if i % 2 else (),
                      instruction="Leave the bedroom, turn left at the blue sofa and stop.")


def run(url: str, sessions: int, requests: int, out: Run, repeat: int = 0) -> None:
    """``sessions`` fresh sessions send ``requests`` each; what they saw is added to ``out``."""
    navs = []
    for _ in range(sessions):
        nav = RemoteNavigator(RemoteConfig(url, request_timeout_s=120))
        nav.connect()
        nav.start_episode(Reset(instruction="go"))
        navs.append(nav)
    lock = threading.Lock()
    barrier = threading.Barrier(sessions + 1)

    def session(s: int) -> None:
        barrier.wait()
        for i in range(requests):
            reply: NavReply = navs[s].infer(nav_request(s, i))
            with lock:
                if "server_s" not in reply.timing:
                    out.errors.append(reply.text)
                    continue
                out.latency_s.append(reply.timing["client_s"])
                out.batch.append(reply.timing["batch"])
                out.queue_s.append(reply.timing["queue_s"])
                out.answers[(repeat, s, i)] = (reply.units, reply.readable, reply.text)

    threads = [threading.Thread(target=session, args=(s,)) for s in range(sessions)]
    for t in threads:
        t.start()
    barrier.wait()
    started = time.perf_counter()
    for t in threads:
        t.join()
    out.wall_s += time.perf_counter() - started
    for nav in navs:
        nav.close()


QUICK = {"requests": 2, "repeats": 1}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=16,
                        help="requests per session and repeat (default: 16)")
    parser.add_argument("--repeats", type=int, default=2,
                        help="sweeps over both servers and every session count (default: 2)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="OMP_NUM_THREADS of each server (default: 1)")
    parser.add_argument("--window-ms", type=float, default=10.0,
                        help="the batched server's --batch-window-ms (default: 10)")
    parser.add_argument("--max-batch", type=int, default=8,
                        help="the batched server's --max-batch (default: 8)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run (about 20 s, mostly the two servers' start): "
                             + ", ".join(f"--{k} {v}" for k, v in QUICK.items())
                             + " (options given as well win): the same servers and session "
                             "counts, every verdict judged but the 8-session throughput ratio, "
                             "which is printed only; tests/test_benchmarks.py runs it")
    args = parser.parse_args()
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="livevln-batching-") as tmp:
        model = save_tiny_model(Path(tmp) / "tiny")
        modes = {"unbatched": [], "batched": ["--max-batch", str(args.max_batch),
                                              "--batch-window-ms", str(args.window_ms)]}
        servers = start_servers(model, Path(tmp), modes, args.torch_threads)
        results = {(name, n): Run() for name in modes for n in SESSIONS}
        try:
            for _, url in servers.values():
                run(url, 1, 2, Run())  # warm-up: the first generate pays for lazy set-up
            for repeat in range(args.repeats):
                for n in SESSIONS:  # the two servers in turn: both see the same machine
                    for name, (_, url) in servers.items():
                        run(url, n, args.requests, results[(name, n)], repeat)
        finally:
            for proc, _ in servers.values():
                proc.terminate()
            for proc, _ in servers.values():
                proc.wait(10)

    print(f"tiny random Qwen2.5-VL on this machine's CPU ({os.cpu_count()} cores), "
          f"{args.requests} requests per session x {args.repeats} repeats, closed loop, "
          f"torch on {args.torch_threads} thread(s) per server; batched: --max-batch "
          f"{args.max_batch} --batch-window-ms {args.window_ms:g}")
    print("| sessions | server | requests/s | p50 ms | p99 ms | mean batch | server queue p50 ms |")
    print("|---|---|---|---|---|---|---|")
    for n in SESSIONS:
        for name in modes:
            r = results[(name, n)]
            print(f"| {n} | {name} | {r.rate:.1f} | {1e3 * pct(r.latency_s, 50):.1f} | "
                  f"{1e3 * pct(r.latency_s, 99):.1f} | {np.mean(r.batch):.2f} | "
                  f"{1e3 * pct(r.queue_s, 50):.1f} |")

    verdicts: list[tuple[str, bool | None]] = []  # None: printed, not judged
    same = all(results[("batched", n)].answers == results[("unbatched", n)].answers
               for n in SESSIONS)
    verdicts.append(("the batched answers are the unbatched ones, request for request", same))
    errors = sum(len(r.errors) for r in results.values())
    verdicts.append((f"no request failed ({errors} did)", errors == 0))
    gain = results[("batched", 8)].rate / max(results[("unbatched", 8)].rate, 1e-9)
    text = f"8 sessions: batched serves >= 1.5x the requests/s ({gain:.2f}x)"
    if args.quick:  # a few requests per session: a throughput ratio, not a verdict
        verdicts.append((f"{text}: not judged with --quick ({args.requests} requests per "
                         f"session)", None))
    else:
        verdicts.append((text, gain >= 1.5))
    lone = results[("batched", 1)].queue_s
    verdicts.append((f"1 session: the server's only session never waits for company (its "
                     f"queue p50 {1e3 * pct(lone, 50):.1f} ms, max {1e3 * max(lone):.1f} ms; "
                     f"window {args.window_ms:g} ms)", 1e3 * pct(lone, 50) < args.window_ms / 2))
    for text, ok in verdicts:
        print(f"{'----' if ok is None else 'PASS' if ok else 'FAIL'}  {text}")
    return 0 if all(ok is not False for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
