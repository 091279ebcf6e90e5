"""A long wire fuzz: the frames and invariants of tests/test_wire_fuzz.py, for minutes.

With atheris installed it is coverage-guided: libFuzzer mutates raw frames, starting from a
corpus of valid messages, and the codec and protocol modules are instrumented. atheris is not
a dependency of the project; install it where you run this:

    .venv/bin/pip install atheris          # 3.0.0 has wheels for CPython 3.11 on Linux

Without atheris, a loop of hypothesis runs draws the test's strategies (random msgpack values,
mutations of valid messages, huge container headers, random bytes) until the time is up.

Every frame goes through the server's decode path under the server's, the hello's and the
client's limits: it must decode to a message that encodes and decodes again, or raise
RemoteProtocolError, nothing else. With ``--socket`` every ``--socket-every``-th frame also
goes to a live server on loopback (the null navigator): its answer must be an ``error`` of a
documented code other than ``internal``, or ``ready`` or ``reply``, and the server must log no
ERROR. A failure stops the run with the frame (hex) and exit status 1.

    .venv/bin/python benchmarks/fuzz_wire.py --minutes 5
    .venv/bin/python benchmarks/fuzz_wire.py --minutes 30 --socket --engine hypothesis
    .venv/bin/python benchmarks/fuzz_wire.py --quick     # 3 s, through the server too
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import logging
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the strategies and invariants of test_wire_fuzz


@dataclass
class Args:
    minutes: float = 5.0  # how long to fuzz
    engine: str = "auto"  # atheris, hypothesis, or auto (atheris when installed)
    socket: bool = False  # also send frames to a live server on loopback
    socket_every: int = 4  # with --socket: every n-th frame goes to the server too
    seed_corpus: str = ""  # atheris: a folder of frames to start from (default: valid messages)
    examples: int = 2_000  # hypothesis: frames per run (the deadline is checked between runs)
    quick: bool = False  # a smoke run: QUICK's values where no option is given


QUICK = {"minutes": 0.05, "socket": True, "examples": 200}


class _Errors(logging.Handler):
    """Counts ERROR records of the server and of websockets."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record.getMessage())


@dataclass
class Fuzz:
    socket_every: int
    link: Any = None  # (ServerThread, connection) when --socket
    cases: int = 0
    socket_cases: int = 0
    outcomes: collections.Counter[str] = field(default_factory=collections.Counter)
    errors: _Errors = field(default_factory=_Errors)

    def one(self, data: bytes) -> None:
        import test_wire_fuzz as wire

        from livevln.adapters.transport.protocol import HELLO_LIMITS, Limits

        self.cases += 1
        for limits in (wire.SERVER_LIMITS, HELLO_LIMITS, Limits()):
            message = wire.check_decoded(data, limits)
            if limits is wire.SERVER_LIMITS:
                self.outcomes[type(message).__name__ if message is not None else "refused"] += 1
        if self.link is not None and self.cases % self.socket_every == 0:
            self._send(data)

    def _send(self, data: bytes) -> None:
        import test_wire_fuzz as wire

        from livevln.adapters.transport.protocol import Error, Ready, Reply, decode

        server, ws = self.link
        if ws is None:
            ws = wire._open(server.url)
            self.link = (server, ws)
        ws.send(data)
        answer = decode(ws.recv(timeout=10))
        self.socket_cases += 1
        if isinstance(answer, Error):
            assert answer.code in wire.CODES, answer
        else:
            assert isinstance(answer, Ready | Reply), answer
        assert not self.errors.records, self.errors.records

    def report(self, started: float) -> None:
        spent = time.monotonic() - started
        print(f"{self.cases} frames in {spent:.0f} s ({self.cases / max(spent, 1e-9):.0f}/s), "
              f"{self.socket_cases} through the server; decoded (server limits): "
              + ", ".join(f"{k} {v}" for k, v in self.outcomes.most_common()))


def _corpus(folder: Path) -> None:
    import test_wire_fuzz as wire

    from livevln.adapters.transport.protocol import encode

    for i, message in enumerate(wire.VALID):
        (folder / f"valid{i}").write_bytes(encode(message))


def run_atheris(args: Args, fuzz: Fuzz) -> int:
    import atheris

    corpus = Path(args.seed_corpus) if args.seed_corpus else Path(tempfile.mkdtemp())
    if not args.seed_corpus:
        _corpus(corpus)
    started = time.monotonic()

    def one_input(data: bytes) -> None:
        fuzz.one(data)
        if fuzz.cases % 20_000 == 0:
            fuzz.report(started)

    atheris.Setup([sys.argv[0], f"-max_total_time={int(args.minutes * 60)}",
                   "-max_len=4096", str(corpus)], one_input)
    try:
        atheris.Fuzz()
    except SystemExit as done:  # libFuzzer exits when the time is up
        fuzz.report(started)
        return int(done.code or 0)
    return 0


def run_hypothesis(args: Args, fuzz: Fuzz) -> int:
    import test_wire_fuzz as wire
    from hypothesis import HealthCheck, given, settings

    @settings(max_examples=args.examples, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(wire.frames)
    def batch(data: bytes) -> None:
        fuzz.one(data)  # hypothesis prints the smallest failing frame

    started = time.monotonic()
    deadline = started + args.minutes * 60
    last = started
    while time.monotonic() < deadline:
        batch()  # a fresh random run each time: no database, no derandomizing
        if time.monotonic() - last > 30:
            fuzz.report(started)
            last = time.monotonic()
    fuzz.report(started)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=Args.minutes,
                        help=f"how long to fuzz (default: {Args.minutes:g})")
    parser.add_argument("--engine", choices=["auto", "atheris", "hypothesis"],
                        default=Args.engine, help="atheris when installed (auto), or not")
    parser.add_argument("--socket", action="store_true", help="also send frames to a live server")
    parser.add_argument("--socket-every", type=int, default=Args.socket_every,
                        help="with --socket: every n-th frame goes to the server too")
    parser.add_argument("--seed-corpus", default="", help="atheris: a folder of frames")
    parser.add_argument("--examples", type=int, default=Args.examples,
                        help="hypothesis: frames per run; the time is checked between runs")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run in seconds: --minutes 0.05 (3 s), --socket, "
                             "--examples 200 (options given as well win); "
                             "tests/test_benchmarks.py runs it")
    if parser.parse_args(argv).quick:
        parser.set_defaults(**QUICK)
    args = Args(**vars(parser.parse_args(argv)))
    engine = args.engine
    if engine == "auto":
        engine = "atheris" if importlib.util.find_spec("atheris") else "hypothesis"
        if engine == "hypothesis":
            print("atheris is not installed (.venv/bin/pip install atheris for a coverage-"
                  "guided run): fuzzing with hypothesis", file=sys.stderr)
    if engine == "atheris":  # instrumented before anything imports them
        import atheris

        with atheris.instrument_imports(include=["livevln.adapters.transport"]):
            import livevln.adapters.transport.server  # noqa: F401 (codec, protocol, limits)
    fuzz = Fuzz(max(1, args.socket_every))
    for name in ("livevln.server", "websockets"):
        logging.getLogger(name).addHandler(fuzz.errors)
    server = None
    if args.socket:
        from livevln.adapters.navigators.served import null_factory
        from livevln.adapters.transport.server import NavigatorServer, ServerConfig, ServerThread
        from livevln.core.variants import PRESETS

        preset = PRESETS["navida"]
        logging.getLogger("livevln.server").setLevel(logging.ERROR)  # errors only, no flood
        server = ServerThread(NavigatorServer(ServerConfig(
            "null", preset, null_factory(preset, {}), port=0, token="fz",
            max_frame_bytes=64 * 1024, rate_per_s=1e6, rate_burst=10**6, auth_backoff_s=0.0)))
        server.__enter__()
        fuzz.link = (server, None)
    try:
        return run_atheris(args, fuzz) if engine == "atheris" else run_hypothesis(args, fuzz)
    except AssertionError as exc:
        print(f"invariant broken after {fuzz.cases} frames: {exc}", file=sys.stderr)
        return 1
    finally:
        if server is not None:
            server.__exit__(None, None, None)


if __name__ == "__main__":
    sys.exit(main())
