"""``livevln serve``: host a navigator behind a WebSocket server (the work: ``cli.deploy``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from livevln.cli.options import (
    _batch_window_ms,
    _host,
    _port,
    _positive,
    _scale,
    _time_scale,
    _token,
    _token_options,
)
from livevln.core.errors import ConfigError

LOG_LEVELS = ("debug", "info", "warning", "error")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``serve``'s options."""
    srv = sub.add_parser(
        "serve",
        help="host a navigator behind a WebSocket server (msgpack frames)",
        description=(
            "Serve a navigator to robot clients: versioned handshake, one navigator state per "
            "session, inference in worker threads, server timing in every reply, GET /healthz "
            "(JSON), GET /metrics (Prometheus; the [metrics] extra), "
            "graceful shutdown on SIGINT/SIGTERM. Binds 127.0.0.1 unless told otherwise."
        ),
    )
    srv.add_argument("--navigator", default="oracle",
                     help="oracle (the embedded world's), hf-qwen-vl (a Qwen2.5-VL checkpoint, "
                          "needs --model and the [hf] extra) or null (for overhead "
                          "measurements) (default: oracle)")
    srv.add_argument("--model", default=None,
                     help="hf-qwen-vl: a save_pretrained folder with model, tokenizer and "
                          "processor")
    srv.add_argument("--preset", default="navida", choices=("navida", "streamvln"),
                     help="unit grammar and horizon the navigator answers in (default: navida)")
    srv.add_argument("--host", type=_host, default="127.0.0.1",
                     help="address to listen on; 0.0.0.0 for robots on other machines (then "
                          "set --token) (default: 127.0.0.1)")
    srv.add_argument("--port", type=_port, default=8765,
                     help="TCP port, 0 picks a free one (default: 8765)")
    _token_options(srv, "require this token in every client's hello")
    tls = srv.add_argument_group("TLS (wss://)", "both or neither; clients then use wss:// "
                                 "and --ca when the certificate is not in their trust store")
    tls.add_argument("--cert", type=Path, default=None, metavar="PEM",
                     help="the server's certificate chain (PEM)")
    tls.add_argument("--key", type=Path, default=None, metavar="PEM",
                     help="the certificate's private key (PEM; keep it mode 600)")
    srv.add_argument("--profile", default=None,
                     help="simulate the model time of this profile (network + inference); "
                          "without it the oracle and null navigators answer at once, which no "
                          "robot's server does (a warning says so)")
    srv.add_argument("--time-scale", type=_time_scale, default=1.0,
                     help="multiply simulated times by this, > 0 and at most 100 (default: 1)")
    srv.add_argument("--max-frame-bytes", type=_positive, default=4 * 1024 * 1024,
                     metavar="BYTES",
                     help="largest message a client may send (default: 4194304, 4 MiB)")
    srv.add_argument("--workers", type=_positive, default=4,
                     help="inference worker threads (default: 4)")
    srv.add_argument("--max-batch", type=_positive, default=1, metavar="K",
                     help="answer up to K requests of different sessions in one forward pass "
                          "(hf-qwen-vl; 1: no batching) (default: 1)")
    srv.add_argument("--batch-window-ms", type=_batch_window_ms, default=0.0, metavar="N",
                     help="with --max-batch > 1: a request waits at most N ms (0..1000) for "
                          "others to share its pass; requests that arrive while a pass runs "
                          "join the next one anyway (default: 0)")
    srv.add_argument("--log-level", choices=LOG_LEVELS, default="info",
                     help="the lowest level logged on stderr, each line '<time> <LEVEL> "
                          "livevln.server <message>': debug adds every request's timing "
                          "(round, queue, inference, total ms, batch, units); info sessions "
                          "opened and closed, episodes, a summary of busy sessions a minute; "
                          "warning errors sent to clients; error server bugs (default: info)")
    scale = srv.add_argument_group(
        "scale-out on Ray Serve (needs the [serve] extra)",
        "N replicas of the navigator behind one WebSocket endpoint on --host/--port (Serve's "
        "proxy); each robot's connection stays on the replica that took it; "
        "docs/deployment.md, \"Scale-out on Ray Serve\"")
    scale.add_argument("--ray-serve", action="store_true",
                       help="serve through Ray Serve instead of one process")
    scale.add_argument("--replicas", type=_positive, default=None, metavar="N",
                       help="navigator replicas (default: 2)")
    scale.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="join this running Ray cluster (auto, or its head's host:6379) "
                            "as its driver; default: a Ray instance started here")
    scale.add_argument("--sessions-per-replica", type=_positive, default=None, metavar="K",
                       help="robot connections one replica holds at once (Serve's "
                            "max_ongoing_requests; at least --max-batch) (default: 32)")
    scale.add_argument("--replica-cpus", type=_scale, default=None, metavar="C",
                       help="CPUs Ray reserves for each replica (default: 1)")
    scale.add_argument("--replica-gpus", type=_scale, default=None, metavar="G",
                       help="GPUs Ray reserves for each replica, fractions allowed "
                            "(default: 0)")


def dispatch(args: argparse.Namespace, command: str) -> int:
    from livevln.cli import deploy

    return deploy.serve(args.navigator, args.preset, args.host, args.port, _token(args),
                        args.profile, args.time_scale, args.max_frame_bytes, args.workers,
                        args.model, cert=args.cert, key=args.key,
                        batch_window_s=args.batch_window_ms / 1000,
                        max_batch=args.max_batch, scale_out=_scale_out(args),
                        log_level=args.log_level)


def _scale_out(args: argparse.Namespace) -> Any:
    """``serve --ray-serve``'s ``ray_serve.ScaleOut`` (None without --ray-serve, whose other
    options then make no sense)."""
    given = {"replicas": args.replicas, "address": args.ray,
             "sessions_per_replica": args.sessions_per_replica,
             "replica_cpus": args.replica_cpus, "replica_gpus": args.replica_gpus}
    given = {name: value for name, value in given.items() if value is not None}
    if not args.ray_serve:
        if given:
            flags = ("--ray" if n == "address" else "--" + n.replace("_", "-") for n in given)
            raise ConfigError(f"{', '.join(flags)}: only with --ray-serve")
        return None
    from livevln.adapters.transport.ray_serve import ScaleOut

    return ScaleOut(host=args.host, port=args.port, cert=args.cert, key=args.key, **given)
