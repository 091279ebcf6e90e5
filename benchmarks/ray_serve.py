"""The round trip through Ray Serve against one ``livevln serve``, and Serve's start-up.

Starts ``livevln serve --navigator null`` (one process) and ``livevln serve --ray-serve
--replicas 2 --navigator null`` (a local Ray instance: Serve's controller and proxy, two
replicas of half a CPU each), each on a free loopback port, and times the second from its
start to its first ``GET /healthz`` answer and to its "ready" line. Then each server in turn
(so that both sample the same moments of a shared machine) gets ``--requests`` requests from
one session in a closed loop, and from two sessions at once (through Serve: one per replica),
with a pose-only frame (a few dozen bytes) and a 640x480 camera frame (a JPEG encoded once
and sent as it is). The null navigator decodes the frame and answers at once: the round trip
is the transport and that decode. Prints p50 and p99 of the client's round trip, the server's
own time, and what Serve adds (its proxy relays each message to the replica through Ray: the
extra hop).

    python benchmarks/ray_serve.py              # about a minute on 2 cores
    python benchmarks/ray_serve.py --requests 400
    python benchmarks/ray_serve.py --quick      # 5 requests per session, 1 repeat
"""

from __future__ import annotations

import argparse
import os
import re
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from procstat import pct

from livevln.adapters.navigators.remote import RemoteConfig, RemoteNavigator
from livevln.adapters.transport.codec import jpeg_encode
from livevln.adapters.transport.protocol import Reset
from livevln.cli.deploy import wait_healthy
from livevln.ports.navigator import NavRequest, Observation

FRAMES = ("pose", "rgb 640x480")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(flags: list[str], log: Path, env: dict[str, str]
          ) -> tuple[subprocess.Popen[bytes], str, float]:
    """A ``livevln serve`` process once healthy: (process, URL, seconds to healthy)."""
    port = free_port()
    cmd = [sys.executable, "-m", "livevln.cli.main", "serve", "--navigator", "null",
           "--port", str(port), *flags]
    started = time.perf_counter()
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=out, env=env)
    try:
        wait_healthy(port, timeout_s=120)
    except Exception:
        proc.kill()
        raise
    return proc, f"ws://127.0.0.1:{port}", time.perf_counter() - started


def request(frame: str, i: int, jpeg: bytes) -> NavRequest:
    content: dict[str, object] = ({"pose": [0.0, 0.0, 0.0]} if frame == "pose"
                                  else {"rgb_jpeg": jpeg})  # sent as it is
    return NavRequest(i, Observation(i, 0.1 * i, content, 1), (), 0.0, "go")


def camera_jpeg() -> bytes:
    """A 640x480 frame as deploy_overhead.py makes it (gradients and noise), as JPEG."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    rgb = np.stack([xx % 256, yy % 256, (xx + yy) % 256], axis=-1).astype(np.uint8)
    rgb = np.clip(rgb.astype(int) + rng.integers(-8, 8, rgb.shape), 0, 255).astype(np.uint8)
    return jpeg_encode(rgb)


def run(url: str, sessions: int, frame: str, requests: int, rgb: bytes,
        out: dict[str, list[float]]) -> None:
    """``sessions`` fresh sessions, ``requests`` each in a closed loop, all at once."""
    navs = [RemoteNavigator(RemoteConfig(url, request_timeout_s=30)) for _ in range(sessions)]
    for nav in navs:
        nav.start_episode(Reset(instruction="go"))
        nav.infer(request(frame, 0, rgb))  # warm-up
    lock = threading.Lock()
    barrier = threading.Barrier(sessions)

    def session(nav: RemoteNavigator) -> None:
        barrier.wait()
        for i in range(1, requests + 1):
            reply = nav.infer(request(frame, i, rgb))
            with lock:
                if "server_s" not in reply.timing:
                    out["errors"].append(1.0)
                    continue
                out["client"].append(reply.timing["client_s"])
                out["server"].append(reply.timing["server_s"])

    threads = [threading.Thread(target=session, args=(nav,)) for nav in navs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for nav in navs:
        nav.close()


QUICK = {"requests": 5, "repeats": 1}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=200,
                        help="requests per session and repeat (default: 200)")
    parser.add_argument("--repeats", type=int, default=2,
                        help="sweeps over both servers (default: 2)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run (about 15 s, mostly Ray Serve's start): "
                             + ", ".join(f"--{k} {v}" for k, v in QUICK.items())
                             + " (options given as well win); tests/test_benchmarks.py runs it")
    args = parser.parse_args()
    if args.quick:
        parser.set_defaults(**QUICK)
        args = parser.parse_args()
    rgb = camera_jpeg()

    with tempfile.TemporaryDirectory(prefix="livevln-ray-serve-") as tmp:
        token = Path(tmp) / "ray_auth_token"  # not ~/.ray/auth_token
        token.write_text(secrets.token_hex(32))
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "RAY_USAGE_STATS_ENABLED": "0",
               "RAY_AUTH_TOKEN_PATH": str(token)}
        direct = start([], Path(tmp) / "direct.log", env)
        served = start(["--ray-serve", "--replicas", "2", "--replica-cpus", "0.5"],
                       Path(tmp) / "serve.log", env)
        servers = {"direct": direct[1], "Ray Serve": served[1]}
        results = {(name, n, f): {"client": [], "server": [], "errors": []}
                   for name in servers for n in (1, 2) for f in FRAMES}
        try:
            for _ in range(args.repeats):
                for n in (1, 2):
                    for frame in FRAMES:
                        for name, url in servers.items():
                            run(url, n, frame, args.requests, rgb, results[(name, n, frame)])
        finally:
            for proc, _, _ in (direct, served):
                proc.terminate()
            for proc, _, _ in (direct, served):
                proc.wait(30)
        ready = re.search(r"ready in ([0-9.]+) s", (Path(tmp) / "serve.log").read_text())

    print(f"null navigator, loopback, this machine ({os.cpu_count()} cores); "
          f"{args.requests} requests per session x {args.repeats} repeats, closed loop; the "
          f"640x480 frame is a JPEG of {len(rgb) / 1024:.0f} KiB, encoded once")
    print(f"Ray Serve start-up (a local Ray instance, 2 replicas): {served[2]:.1f} s from the "
          f"command to the first /healthz answer (serve's own count, Ray started to every "
          f"replica ready: {ready.group(1) if ready else '?'} s); one process: "
          f"{direct[2]:.1f} s")
    print("| sessions | frame | server | round trip p50 ms | p99 ms | server p50 ms | "
          "Serve adds p50 ms |")
    print("|---|---|---|---|---|---|---|")
    failed = 0
    for n in (1, 2):
        for frame in FRAMES:
            base = pct(results[("direct", n, frame)]["client"], 50)
            for name in servers:
                r = results[(name, n, frame)]
                failed += len(r["errors"])
                extra = pct(r["client"], 50) - base
                print(f"| {n} | {frame} | {name} | {1e3 * pct(r['client'], 50):.2f} | "
                      f"{1e3 * pct(r['client'], 99):.2f} | {1e3 * pct(r['server'], 50):.2f} | "
                      f"{'' if name == 'direct' else f'{1e3 * extra:+.2f}'} |")
    print(f"{'PASS' if failed == 0 else 'FAIL'}  no request failed ({failed} did)")
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
